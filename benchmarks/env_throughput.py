"""Agent steps/s of the pixel envs against a bare MuJoCo loop on the same model.

The bare loop does only what an agent step must: ``action_repeat`` x ``mj_step`` and one 64x64
``mujoco.Renderer`` render with the same fast settings (no shadows, reflections or anti-aliasing),
on a copy of the same model started from the same state. The loops are timed in alternating rounds
whose order rotates (no loop always runs first), since the host is noisy; steal time and other
processes' CPU use are recorded.

Run from the repository root::

    OMP_NUM_THREADS=1 python -m benchmarks.env_throughput
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import wrappers.dmc  # first: importing it picks triton and MUJOCO_GL before MuJoCo loads  # isort: skip

import gymnasium as gym
import mujoco
import numpy as np
from dm_control import suite

from benchmarks.common import StealMeter, command_line, machine_info, subplots, write_json

RESULTS = Path(__file__).resolve().parent / "results"


class BareLoop:
    """The bare reference: ``repeat`` x (apply action, ``mj_step``) and one fast render, nothing else.

    It runs on its own copy of the toolkit env's MuJoCo model (same cameras, same fast render
    settings) and starts each round from the toolkit env's state, so both render the same scenes.

    :param env: the toolkit env (unwrapped) whose model to copy.
    """

    _MODEL_FIELDS = ("body_pos", "body_quat", "geom_pos", "geom_quat", "site_pos", "site_quat", "cam_pos", "cam_quat")

    def __init__(self, env: wrappers.PixelEnv) -> None:
        self._setup(env, copy.deepcopy(env.model))
        self.data = mujoco.MjData(self.model)
        if isinstance(env, wrappers.DMCPixelEnv):
            self.sub_steps, self.mocap = env.sub_steps, None
        else:  # Meta-world: xyz moves the mocap (as SawyerXYZEnv.set_xyz_action), the 4th number the gripper
            sim = env.sim
            self.sub_steps, self.mocap = sim.frame_skip, (sim.action_scale, sim.mocap_low, sim.mocap_high)

    def _setup(self, env: wrappers.PixelEnv, model: mujoco.MjModel) -> None:
        self.model, self.camera, self.repeat = model, env.camera, env.action_repeat
        samples, model.vis.quality.offsamples = model.vis.quality.offsamples, 0
        self.renderer = mujoco.Renderer(model, env.size, env.size)
        model.vis.quality.offsamples = samples
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def sync(self, env: wrappers.PixelEnv) -> None:
        """Take over the env's state (and the model fields its reset moves, e.g. Meta-world's goal)."""
        for field in self._MODEL_FIELDS:
            getattr(self.model, field)[:] = getattr(env.model, field)
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(env.model, spec))
        mujoco.mj_getState(env.model, env.data, state, spec)
        mujoco.mj_setState(self.model, self.data, state, spec)
        mujoco.mj_forward(self.model, self.data)

    def frame(self, action: np.ndarray) -> None:
        """One simulator frame."""
        if self.mocap is None:
            self.data.ctrl[:] = action
        else:
            scale, low, high = self.mocap
            self.data.mocap_pos[0] = np.clip(self.data.mocap_pos[0] + action[:3] * scale, low, high)
            self.data.ctrl[:] = (action[3], -action[3])
        mujoco.mj_step(self.model, self.data, nstep=self.sub_steps)

    def step(self, action: np.ndarray) -> np.ndarray:
        """One agent step: ``repeat`` frames, then one render."""
        for _ in range(self.repeat):
            self.frame(action)
        self.renderer.update_scene(self.data, camera=self.camera)
        return self.renderer.render()

    def close(self) -> None:
        """Free the GL context."""
        self.renderer.close()


class LibraryLoop(BareLoop):
    """Like :class:`BareLoop`, but each frame is the simulator library's own step, reward included.

    dm_control's ``control.Environment.step`` or Meta-world's ``SawyerXYZEnv.step``, on a second
    instance of the task: the toolkit minus the toolkit, to tell its own overhead from theirs.

    :param env: the toolkit env (unwrapped) whose task to load again.
    """

    def __init__(self, env: wrappers.PixelEnv) -> None:
        if isinstance(env, wrappers.DMCPixelEnv):
            self.library = suite.load(env.domain, env.task, task_kwargs={"time_limit": float("inf")})
            self.library.reset()
            self.frame = self.library.step
            self.close_library = self.library.close
            physics = self.library.physics
            self._setup(env, physics.model.ptr)
            self.data = physics.data.ptr
        else:
            mt1 = gym.make("Meta-World/MT1", env_name=f"{env.task}-v3", seed=0, disable_env_checker=True)
            mt1.reset(seed=0)  # sets one of MT1's tasks
            sim = mt1.unwrapped
            sim.max_path_length = 2**62  # rounds are not episodes
            self.frame, self.close_library = sim.step, mt1.close
            self._setup(env, sim.model)
            self.data = sim.data

    def close(self) -> None:
        """Free the GL context and the library env."""
        super().close()
        self.close_library()


def steps_per_second(step: Callable[[np.ndarray], np.ndarray], actions: np.ndarray) -> float:
    """Agent steps per second of ``step`` over ``actions``."""
    start = time.perf_counter()
    for action in actions:
        step(action)
    return len(actions) / (time.perf_counter() - start)


def measure(env_id: str, rounds: int, steps: int) -> dict:
    """Alternate toolkit and bare rounds of ``steps`` agent steps on ``env_id``; return the figures.

    Each round resets the toolkit env (seed = round), gives the bare loop the same state, and times
    both over the same random actions: the same scenes are rendered, and resets are not timed.
    """
    env = wrappers.make(env_id)
    base = env.unwrapped
    bare, library = BareLoop(base), LibraryLoop(base)
    loops = {"toolkit": lambda action: env.step(action)[0], "bare": bare.step, "library": library.step}
    rng = np.random.default_rng(0)
    results = {name: [] for name in loops}
    steal, others = [], []
    for i in range(-1, rounds):  # round -1 warms up (first renders, caches) and is not kept
        actions = rng.uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
        env.reset(seed=i + 1)
        bare.sync(base)
        library.sync(base)
        names = list(loops)
        order = names[i % len(names) :] + names[: i % len(names)]  # rotated: no loop always runs first
        with StealMeter() as meter:
            speeds = {name: steps_per_second(loops[name], actions) for name in order}
        if i >= 0:
            for name, speed in speeds.items():
                results[name].append(speed)
            steal.append(meter.fraction)
            others.append(meter.others_fraction)
    bare.close()
    library.close()
    env.close()
    ratios = [t / b for t, b in zip(results["toolkit"], results["bare"], strict=True)]
    library_ratios = [t / b for t, b in zip(results["toolkit"], results["library"], strict=True)]
    toolkit, bare_median = statistics.median(results["toolkit"]), statistics.median(results["bare"])
    return {
        "action_repeat": base.action_repeat,
        "size": base.size,
        "camera": base.camera,
        "toolkit_steps_per_s": round(toolkit, 1),
        "bare_steps_per_s": round(bare_median, 1),
        "toolkit_frames_per_s": round(toolkit * base.action_repeat, 1),
        "ratio": round(statistics.median(ratios), 3),
        "ratio_of_medians": round(toolkit / bare_median, 3),
        "library_steps_per_s": round(statistics.median(results["library"]), 1),
        "ratio_to_library": round(statistics.median(library_ratios), 3),
        "rounds": {
            "toolkit_steps_per_s": [round(x, 1) for x in results["toolkit"]],
            "bare_steps_per_s": [round(x, 1) for x in results["bare"]],
            "library_steps_per_s": [round(x, 1) for x in results["library"]],
            "ratio": [round(x, 3) for x in ratios],
            "ratio_to_library": [round(x, 3) for x in library_ratios],
            "steal_fraction": [None if s is None else round(s, 4) for s in steal],
            "others_cpu_fraction": [None if s is None else round(s, 3) for s in others],
        },
    }


def plot(results: dict, path: Path) -> None:
    """A bar chart of toolkit vs bare steps/s per env, the ratio written above each pair."""
    from vmbrl3_sb3.app.plotting import save_figure

    ids = list(results)
    x = np.arange(len(ids))
    label = {"toolkit": "toolkit (wrappers.make)", "library": "library step + render", "bare": "mj_step + render"}
    fig, ax = subplots(figsize=(5, 3.2), dpi=120)
    bars = ((-0.27, "toolkit", "tab:blue"), (0, "library", "tab:olive"), (0.27, "bare", "tab:gray"))
    for offset, name, color in bars:
        rounds = [results[i]["rounds"][f"{name}_steps_per_s"] for i in ids]
        medians = [results[i][f"{name}_steps_per_s"] for i in ids]
        errors = [[m - min(r) for m, r in zip(medians, rounds, strict=True)],
                  [max(r) - m for m, r in zip(medians, rounds, strict=True)]]
        ax.bar(x + offset, medians, 0.27, yerr=errors, label=label[name], color=color, capsize=3)
    for i, env_id in enumerate(ids):
        top = max(max(results[env_id]["rounds"][f"{n}_steps_per_s"]) for n in ("toolkit", "library", "bare"))
        r = results[env_id]
        ax.text(i, top * 1.03, f"toolkit/bare {r['ratio']:.2f}\ntoolkit/library {r['ratio_to_library']:.2f}",
                ha="center", fontsize=8)
    ax.set_xticks(x, ids)
    ax.set_ylabel("agent steps / s (64x64, repeat 2)")
    ax.set_ylim(0, ax.get_ylim()[1] * 1.15)
    ax.legend(frameon=False, fontsize=8)
    ax.set_title("Pixel env throughput: toolkit vs bare MuJoCo loop", fontsize=9)
    save_figure(fig, path)


def main() -> None:
    """Measure, then write ``env_throughput.json`` and ``.png`` into ``--out``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ids", nargs="+", default=["DMC-cheetah-run", "MW-drawer-open"], help="env ids")
    parser.add_argument("--rounds", type=int, default=20, help="alternating toolkit/bare rounds per env")
    parser.add_argument("--steps", type=int, default=100, help="agent steps per loop and round")
    parser.add_argument("--out", type=Path, default=RESULTS, help="output folder")
    args = parser.parse_args()
    with StealMeter() as steal:
        start = time.perf_counter()
        results = {env_id: measure(env_id, args.rounds, args.steps) for env_id in args.ids}
        seconds = time.perf_counter() - start
    report = {
        "benchmark": "env_throughput",
        "command": command_line(),
        "description": "agent steps/s through wrappers.make(env_id) vs a bare loop (action_repeat x mj_step + one "
        "mujoco.Renderer render, same model, state and render settings) and vs a library loop (action_repeat x "
        "dm_control's / Meta-world's own step, rewards included, + the same render); medians over alternating "
        "rounds; ratio = median of per-round toolkit/bare (goal >= 0.9), ratio_to_library = toolkit/library",
        "gl_backend": wrappers.GL_BACKEND,
        "machine": machine_info(packages=("torch", "numpy", "mujoco", "dm-control", "metaworld", "gymnasium")),
        **steal.as_dict(),
        "seconds": round(seconds, 1),
        "results": results,
    }
    write_json(args.out / "env_throughput.json", report)
    plot(results, args.out / "env_throughput.png")
    for env_id, r in results.items():
        print(
            f"{env_id}: toolkit {r['toolkit_steps_per_s']} steps/s, library {r['library_steps_per_s']}, "
            f"bare {r['bare_steps_per_s']}; toolkit/bare {r['ratio']}, toolkit/library {r['ratio_to_library']}"
        )


if __name__ == "__main__":
    main()
