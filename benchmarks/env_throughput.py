"""Agent steps/s of the pixel envs against a bare MuJoCo loop on the same model.

The bare loop does only what an agent step must: ``action_repeat`` x ``mj_step`` and one 64x64
``mujoco.Renderer`` render with the same fast settings (no shadows, reflections or anti-aliasing),
on a copy of the same model started from the same state. The two are timed in alternating rounds,
since the host is noisy; steal time and other processes' CPU use are recorded.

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

import wrappers  # first: picks the headless GL backend before MuJoCo loads  # isort: skip

import mujoco
import numpy as np

from benchmarks.common import StealMeter, command_line, machine_info, write_json

RESULTS = Path(__file__).resolve().parent / "results"


class BareLoop:
    """The bare reference: ``repeat`` x (apply action, ``mj_step``) and one fast render, nothing else.

    It runs on its own copy of the toolkit env's MuJoCo model (same cameras, same fast render
    settings) and starts each round from the toolkit env's state, so both render the same scenes.

    Args:
        env: the toolkit env (unwrapped) whose model to copy.
    """

    _MODEL_FIELDS = ("body_pos", "body_quat", "geom_pos", "geom_quat", "site_pos", "site_quat", "cam_pos", "cam_quat")

    def __init__(self, env: wrappers.PixelEnv) -> None:
        self.model = copy.deepcopy(env.model)
        self.data = mujoco.MjData(self.model)
        self.camera, self.repeat = env.camera, env.action_repeat
        samples, self.model.vis.quality.offsamples = self.model.vis.quality.offsamples, 0
        self.renderer = mujoco.Renderer(self.model, env.size, env.size)
        self.model.vis.quality.offsamples = samples
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        if isinstance(env, wrappers.DMCPixelEnv):
            self.sub_steps, self.mocap = env.sub_steps, None
        else:  # Meta-world: xyz moves the mocap (as SawyerXYZEnv.set_xyz_action), the 4th number the gripper
            sim = env.sim
            self.sub_steps, self.mocap = sim.frame_skip, (sim.action_scale, sim.mocap_low, sim.mocap_high)

    def sync(self, env: wrappers.PixelEnv) -> None:
        """Take over the env's state (and the model fields its reset moves, e.g. Meta-world's goal)."""
        for field in self._MODEL_FIELDS:
            getattr(self.model, field)[:] = getattr(env.model, field)
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(env.model, spec))
        mujoco.mj_getState(env.model, env.data, state, spec)
        mujoco.mj_setState(self.model, self.data, state, spec)
        mujoco.mj_forward(self.model, self.data)

    def step(self, action: np.ndarray) -> np.ndarray:
        """One agent step: the physics of ``repeat`` frames, then one render."""
        for _ in range(self.repeat):
            if self.mocap is None:
                self.data.ctrl[:] = action
            else:
                scale, low, high = self.mocap
                self.data.mocap_pos[0] = np.clip(self.data.mocap_pos[0] + action[:3] * scale, low, high)
                self.data.ctrl[:] = (action[3], -action[3])
            mujoco.mj_step(self.model, self.data, nstep=self.sub_steps)
        self.renderer.update_scene(self.data, camera=self.camera)
        return self.renderer.render()

    def close(self) -> None:
        """Free the GL context."""
        self.renderer.close()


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
    bare = BareLoop(base)
    loops = {"toolkit": lambda action: env.step(action)[0], "bare": bare.step}
    rng = np.random.default_rng(0)
    results = {name: [] for name in loops}
    steal, others = [], []
    for i in range(-1, rounds):  # round -1 warms up (first renders, caches) and is not kept
        actions = rng.uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
        env.reset(seed=i + 1)
        bare.sync(base)
        with StealMeter() as meter:
            speeds = {name: steps_per_second(step, actions) for name, step in loops.items()}
        if i >= 0:
            for name, speed in speeds.items():
                results[name].append(speed)
            steal.append(meter.fraction)
            others.append(meter.others_fraction)
    bare.close()
    env.close()
    ratios = [t / b for t, b in zip(results["toolkit"], results["bare"], strict=True)]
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
        "rounds": {
            "toolkit_steps_per_s": [round(x, 1) for x in results["toolkit"]],
            "bare_steps_per_s": [round(x, 1) for x in results["bare"]],
            "ratio": [round(x, 3) for x in ratios],
            "steal_fraction": [None if s is None else round(s, 4) for s in steal],
            "others_cpu_fraction": [None if s is None else round(s, 3) for s in others],
        },
    }


def plot(results: dict, path: Path) -> None:
    """A bar chart of toolkit vs bare steps/s per env, the ratio written above each pair."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ids = list(results)
    x = np.arange(len(ids))
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    for offset, name, color in ((-0.2, "toolkit", "tab:blue"), (0.2, "bare", "tab:gray")):
        rounds = [results[i]["rounds"][f"{name}_steps_per_s"] for i in ids]
        medians = [results[i][f"{name}_steps_per_s"] for i in ids]
        errors = [[m - min(r) for m, r in zip(medians, rounds, strict=True)],
                  [max(r) - m for m, r in zip(medians, rounds, strict=True)]]  # fmt: skip
        ax.bar(x + offset, medians, 0.4, yerr=errors, label=name, color=color, capsize=3)
    for i, env_id in enumerate(ids):
        top = max(max(results[env_id]["rounds"][f"{n}_steps_per_s"]) for n in ("toolkit", "bare"))
        ax.text(i, top * 1.03, f"ratio {results[env_id]['ratio']:.2f}", ha="center", fontsize=9)
    ax.set_xticks(x, ids)
    ax.set_ylabel("agent steps / s (64x64, repeat 2)")
    ax.set_ylim(0, ax.get_ylim()[1] * 1.1)
    ax.legend(frameon=False, fontsize=8)
    ax.set_title("Pixel env throughput: toolkit vs bare MuJoCo loop", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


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
        "mujoco.Renderer render, same model and render settings); medians over alternating rounds; "
        "ratio = median of per-round toolkit/bare (goal >= 0.9)",
        "gl_backend": wrappers.GL_BACKEND,
        "machine": machine_info(packages=("torch", "numpy", "mujoco", "dm-control", "metaworld", "gymnasium")),
        **steal.as_dict(),
        "seconds": round(seconds, 1),
        "results": results,
    }
    write_json(args.out / "env_throughput.json", report)
    plot(results, args.out / "env_throughput.png")
    for env_id, r in results.items():
        print(f"{env_id}: toolkit {r['toolkit_steps_per_s']} steps/s, bare {r['bare_steps_per_s']}, ratio {r['ratio']}")


if __name__ == "__main__":
    main()
