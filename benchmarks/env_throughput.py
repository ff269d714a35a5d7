"""Agent steps/s of the pixel envs against a bare MuJoCo loop on the same model.

The bare loop does only what an agent step must: ``action_repeat`` physics steps and one 64x64
``mujoco.Renderer`` render with the same fast settings (no shadows, reflections or anti-aliasing).
The two are timed in alternating rounds, since the host is noisy; steal time is recorded.

Run from the repository root::

    OMP_NUM_THREADS=1 python -m benchmarks.env_throughput
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import wrappers  # first: picks the headless GL backend before MuJoCo loads  # isort: skip

import gymnasium as gym
import mujoco
import numpy as np
from dm_control import suite

from benchmarks.common import StealMeter, command_line, machine_info, write_json

RESULTS = Path(__file__).resolve().parent / "results"


def fast_renderer(model: mujoco.MjModel, size: int) -> mujoco.Renderer:
    """A plain ``mujoco.Renderer`` with shadows, reflections and multi-sampling off."""
    samples, model.vis.quality.offsamples = model.vis.quality.offsamples, 0
    renderer = mujoco.Renderer(model, size, size)
    model.vis.quality.offsamples = samples
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return renderer


def bare_dmc(domain: str, task: str, camera: int, repeat: int, size: int) -> Callable[[np.ndarray], np.ndarray]:
    """One bare agent step on the suite task's model: set controls, ``mj_step`` the sub-steps, render."""
    env = suite.load(domain, task)
    env.reset()
    model, data = env.physics.model.ptr, env.physics.data.ptr
    sub_steps = round(env.control_timestep() / model.opt.timestep)
    renderer = fast_renderer(model, size)

    def step(action: np.ndarray) -> np.ndarray:
        for _ in range(repeat):
            data.ctrl[:] = action
            mujoco.mj_step(model, data, nstep=sub_steps)
        renderer.update_scene(data, camera=camera)
        return renderer.render()

    return step


def bare_metaworld(task: str, camera: str, repeat: int, size: int) -> Callable[[np.ndarray], np.ndarray]:
    """One bare agent step on Meta-world's model: move the mocap, set the gripper, ``mj_step``, render."""
    mt1 = gym.make("Meta-World/MT1", env_name=f"{task}-v3", seed=0, disable_env_checker=True)
    mt1.reset(seed=0)  # sets one of MT1's tasks
    sim = mt1.unwrapped
    model, data = sim.model, sim.data
    renderer = fast_renderer(model, size)
    low, high = sim.mocap_low, sim.mocap_high

    def step(action: np.ndarray) -> np.ndarray:
        for _ in range(repeat):
            data.mocap_pos[0] = np.clip(data.mocap_pos[0] + action[:3] * sim.action_scale, low, high)
            data.ctrl[:] = (action[3], -action[3])
            mujoco.mj_step(model, data, nstep=sim.frame_skip)
        renderer.update_scene(data, camera=camera)
        return renderer.render()

    return step


def toolkit_loop(env: gym.Env) -> Callable[[np.ndarray], np.ndarray]:
    """One agent step through the toolkit (``wrappers.make``'s env), resetting at episode ends."""
    env.reset(seed=0)

    def step(action: np.ndarray) -> np.ndarray:
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
        return obs

    return step


def steps_per_second(step: Callable[[np.ndarray], np.ndarray], actions: np.ndarray) -> float:
    """Agent steps per second of ``step`` over ``actions``."""
    start = time.perf_counter()
    for action in actions:
        step(action)
    return len(actions) / (time.perf_counter() - start)


def measure(env_id: str, rounds: int, steps: int) -> dict:
    """Alternate toolkit and bare rounds of ``steps`` agent steps on ``env_id``; return the figures."""
    env = wrappers.make(env_id)
    base = env.unwrapped
    if isinstance(base, wrappers.DMCPixelEnv):
        bare = bare_dmc(base.domain, base.task, base.camera, base.action_repeat, base.size)
    else:
        bare = bare_metaworld(base.task, base.camera, base.action_repeat, base.size)
    loops = {"toolkit": toolkit_loop(env), "bare": bare}
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
    for step in loops.values():  # warm up: first renders, caches
        steps_per_second(step, actions[:20])
    results = {name: [] for name in loops}
    steal, others = [], []
    for _ in range(rounds):
        with StealMeter() as meter:
            for name, step in loops.items():
                results[name].append(steps_per_second(step, actions))
        steal.append(meter.fraction)
        others.append(meter.others_fraction)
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
