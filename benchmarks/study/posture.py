"""Whether a study run's final policy keeps its body upright: DMC's planar runners (cheetah, walker, hopper) have a
local optimum, often seen, in which the agent flips onto its back and moves on it for a fraction of the upright
return.

A diagnostic the study reports where a goal is missed, for each finished run on a DMC task of those domains (their
planar root has the pitch joint ``rooty``): the run's final model acts (its policy's mode, as in the study's
evaluations) for ``--episodes`` episodes, episode ``k`` reset with seed ``k`` as ``vmbrl3 eval`` does, and after
every step the torso's pitch is read from the physics. An episode is **upside down** when the pitch (wrapped to
(-pi, pi]) is beyond +-pi/2 for more than half its steps. ``upside_down_episodes`` is the fraction of episodes
that are; ``posture.json`` in the run folder also holds each episode's return, fraction of steps upside down and
mean forward speed, and the mean return of the upright and of the upside-down episodes. The study's report reads
``upside_down_episodes`` into each arm's ``final_train`` and :mod:`benchmarks.study.save_runs` keeps the file.

It needs the final model, which is not carried to another machine (``finished.json`` keeps its sha256 only), so
run it on the machine that finished the run, before ``save_runs``; a run whose file names its final model's
sha256 is skipped::

    OMP_NUM_THREADS=1 python -m benchmarks.study.posture --runs-dir runs/study100k
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.study.each_run import measure_each_run
from benchmarks.study.final_policy import measure_final_policy, measured_model
from benchmarks.study.summary import POSTURE_FILE
from vmbrl3_sb3.app.evaluation import evaluate, load_for_env
from vmbrl3_sb3.app.resume import FINAL_MODEL

PITCH_JOINT = "rooty"  # the planar root's rotation about y: the torso's pitch in cheetah, walker and hopper
PLANAR_DOMAINS = ("cheetah", "walker", "hopper")  # the DMC domains whose body has it
EPISODES = 10  # as the study's evaluations


def wrapped(angle: float) -> float:
    """``angle`` (radians) wrapped to (-pi, pi]: the joint accumulates whole turns."""
    return math.pi - (math.pi - angle) % (2 * math.pi)


def is_upside_down(pitch: float) -> bool:
    """Whether a torso at ``pitch`` (radians, any number of turns) has its back to the floor: beyond +-pi/2."""
    return abs(wrapped(pitch)) > math.pi / 2


def pitch_of(physics: Any) -> float | None:
    """The torso's pitch from dm_control ``physics`` (None: the body has no :data:`PITCH_JOINT`)."""
    try:
        return float(physics.named.data.qpos[PITCH_JOINT][0])
    except (KeyError, ValueError):
        return None


def physics_of(env: Any) -> Any | None:
    """The dm_control physics under ``env``'s wrappers (None for envs without one, such as Meta-world's)."""
    return getattr(env.unwrapped, "physics", None)


def posture_episodes(model: Any, env: Any, episodes: int) -> list[dict[str, float]]:
    """The study's deterministic evaluation (:func:`~vmbrl3_sb3.app.evaluation.evaluate`, episode ``k`` from
    ``env.reset(seed=k)``) with the body read after every step: per episode its return, the fraction of its steps
    upside down and the torso's mean forward speed (the x velocity of the root's ``rootx`` joint)."""
    upside_down: list[list[bool]] = [[] for _ in range(episodes)]
    speeds: list[list[float]] = [[] for _ in range(episodes)]

    def read_body(episode: int, stepped: Any, info: dict[str, Any]) -> None:
        physics = physics_of(stepped)
        upside_down[episode].append(is_upside_down(pitch_of(physics)))
        speeds[episode].append(float(physics.named.data.qvel["rootx"][0]))

    with torch.random.fork_rng():  # evaluate seeds the global generator; the caller's stream stays as it was
        returns = evaluate(model, env, episodes, deterministic=True, seed=0, on_step=read_body)["returns"]
    return [{"return": r, "upside_down_steps": float(np.mean(u)), "speed": float(np.mean(v))}
            for r, u, v in zip(returns, upside_down, speeds, strict=True)]


def has_pitch(env_id: str) -> bool:
    """Whether ``env_id`` is a DMC task of one of the :data:`PLANAR_DOMAINS` (``DMC-<domain>-<task>``)."""
    return env_id.startswith("DMC-") and env_id.removeprefix("DMC-").rsplit("-", 1)[0] in PLANAR_DOMAINS


def posture_record(run_dir: Path, episodes: int) -> dict[str, Any]:
    """``posture.json``'s content for a finished run of a DMC task whose body has a pitch."""
    start = time.perf_counter()
    model_path = run_dir / FINAL_MODEL
    model, env, env_id = load_for_env(model_path, device="cpu")
    try:
        physics = physics_of(env)
        if physics is None or pitch_of(physics) is None:
            raise ValueError(f"{env_id}'s env has no dm_control body with a {PITCH_JOINT!r} joint")
        per_episode = posture_episodes(model, env, episodes)
    finally:
        env.close()
    returns = np.array([e["return"] for e in per_episode])
    mask = np.array([e["upside_down_steps"] > 0.5 for e in per_episode])
    return {
        "run": run_dir.name,
        "env": env_id,
        "upside_down_episodes": float(mask.mean()),
        "return_mean": float(returns.mean()),
        "return_upright_mean": float(returns[~mask].mean()) if (~mask).any() else None,
        "return_upside_down_mean": float(returns[mask].mean()) if mask.any() else None,
        "episodes": per_episode,
        **measured_model(run_dir, model, start),
    }


def measure(run_dir: Path, episodes: int) -> str:
    """Measure one run folder's final policy over ``episodes`` episodes into its ``posture.json``, unless its task
    has no planar body, it is not finished here or its file is up to date: the line that says which."""
    return measure_final_policy(
        run_dir, episodes, POSTURE_FILE,
        lambda env_id: None if has_pitch(env_id) else f"has no planar body ({', '.join(PLANAR_DOMAINS)})",
        posture_record, lambda record: (f"{record['upside_down_episodes']:.0%} of {len(record['episodes'])} "
                                        f"episodes upside down, return {record['return_mean']:.1f}"))


def main(argv: list[str] | None = None) -> int:
    return measure_each_run(argv, __doc__.splitlines()[0], "episodes", EPISODES, "episodes per run", measure)


if __name__ == "__main__":
    sys.exit(main())
