"""How far a study run's final policy gets on a Meta-world task: whether the hand comes near the task's object, and
how much of the object's way to its goal it moves it, where its success rate alone says only "not there".

A diagnostic the study reports where a goal is missed, for each finished run on a Meta-world task: the run's
final model acts (its policy's mode, as in the study's evaluations) for ``--episodes`` episodes, episode ``k``
reset with seed ``k`` as ``vmbrl3 eval`` does, and after every step Meta-world's own ``info`` is read: its
``near_object`` (the hand within the task's radius of the object) and ``obj_to_target`` (the object's distance
to its goal, in metres; success is this within the task's tolerance). Per episode, ``object_progress`` is the part
of the object's distance to its goal at the first step that it closed at its closest (0: never moved toward it,
1: at the goal). ``reach.json`` in the run folder holds each episode's return, success, fraction of steps near the
object, distances and progress; ``near_object_episodes`` (the fraction of episodes that came near the object at
any step) and ``object_progress`` (mean over episodes) reach each arm's ``final_train`` in the study's report, and
:mod:`benchmarks.study.save_runs` keeps the file.

Like :mod:`benchmarks.study.posture` it needs the final model, which is not carried to another machine, so run it
on the machine that finished the run, before ``save_runs``; a run whose file names its final model's sha256 is
skipped::

    OMP_NUM_THREADS=1 python -m benchmarks.study.reach --runs-dir runs/study100k
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.study.each_run import measure_each_run
from benchmarks.study.final_policy import measure_final_policy, measured_model
from benchmarks.study.summary import REACH_FILE
from vmbrl3_sb3.app.evaluation import evaluate, load_for_env
from vmbrl3_sb3.app.resume import FINAL_MODEL

EPISODES = 10  # as the study's evaluations
INFO_KEYS = ("near_object", "obj_to_target")  # what every Meta-world v3 task's step info reports


def episode_reach(infos: list[dict[str, Any]]) -> dict[str, float]:
    """One episode's reach from the ``info`` of each of its steps (Meta-world's :data:`INFO_KEYS`): the fraction
    of steps near the object, the object's distance to its goal at the first step and at its closest, and the
    part of the first that was closed (``object_progress``, in [0, 1])."""
    if not infos:
        raise ValueError("an episode of no steps has no reach")
    missing = [k for k in INFO_KEYS if k not in infos[0]]
    if missing:
        raise ValueError(f"the step info has no {', '.join(missing)}: not a Meta-world task's")
    near = np.array([float(info["near_object"]) for info in infos])
    to_goal = np.array([float(info["obj_to_target"]) for info in infos])
    start, closest = float(to_goal[0]), float(to_goal.min())
    progress = 1.0 if start <= 0.0 else float(np.clip((start - closest) / start, 0.0, 1.0))
    return {"near_object_steps": float(near.mean()), "object_to_goal_start": start,
            "object_to_goal_min": closest, "object_progress": progress}


def reach_episodes(model: Any, env: Any, episodes: int) -> list[dict[str, Any]]:
    """The study's deterministic evaluation (:func:`~vmbrl3_sb3.app.evaluation.evaluate`, episode ``k`` from
    ``env.reset(seed=k)``) with every step's info kept: per episode its return, success and :func:`episode_reach`."""
    infos: list[list[dict[str, Any]]] = [[] for _ in range(episodes)]

    def keep(episode: int, stepped: Any, info: dict[str, Any]) -> None:
        infos[episode].append({k: info[k] for k in INFO_KEYS if k in info})

    with torch.random.fork_rng():  # evaluate seeds the global generator; the caller's stream stays as it was
        result = evaluate(model, env, episodes, deterministic=True, seed=0, on_step=keep)
    successes = result["successes"] or [False] * episodes
    return [{"return": r, "success": bool(s), **episode_reach(i)}
            for r, s, i in zip(result["returns"], successes, infos, strict=True)]


def is_metaworld(env_id: str) -> bool:
    """Whether ``env_id`` is a Meta-world task (``MW-<task>``)."""
    return env_id.startswith("MW-")


def reach_record(run_dir: Path, episodes: int) -> dict[str, Any]:
    """``reach.json``'s content for a finished run of a Meta-world task."""
    start = time.perf_counter()
    model_path = run_dir / FINAL_MODEL
    model, env, env_id = load_for_env(model_path, device="cpu")
    try:
        per_episode = reach_episodes(model, env, episodes)
    finally:
        env.close()
    return {
        "run": run_dir.name,
        "env": env_id,
        "near_object_episodes": float(np.mean([e["near_object_steps"] > 0 for e in per_episode])),
        "object_progress": float(np.mean([e["object_progress"] for e in per_episode])),
        "success_rate": float(np.mean([e["success"] for e in per_episode])),
        "return_mean": float(np.mean([e["return"] for e in per_episode])),
        "episodes": per_episode,
        **measured_model(run_dir, model, start),
    }


def measure(run_dir: Path, episodes: int) -> str:
    """Measure one run folder's final policy over ``episodes`` episodes into its ``reach.json``, unless its task is
    not Meta-world's, it is not finished here or its file is up to date: the line that says which."""
    return measure_final_policy(
        run_dir, episodes, REACH_FILE, lambda env_id: None if is_metaworld(env_id) else "is not a Meta-world task",
        reach_record, lambda record: (f"near the object in {record['near_object_episodes']:.0%} of "
                                      f"{len(record['episodes'])} episodes, object's progress to its goal "
                                      f"{record['object_progress']:.0%}, success {record['success_rate']:.0%}"))


def main(argv: list[str] | None = None) -> int:
    return measure_each_run(argv, __doc__.splitlines()[0], "episodes", EPISODES, "episodes per run", measure)


if __name__ == "__main__":
    sys.exit(main())
