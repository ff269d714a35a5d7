"""What the diagnostics of a finished run's final policy share (:mod:`~benchmarks.study.posture`,
:mod:`~benchmarks.study.reach`): whether a run folder's task is one they measure, has a final model and a file not
yet up to date with it; the fields that name the model a file measured, so a rerun skips it until the model
changes; and the measurement of one run folder, written and told in a line."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from benchmarks.common import git_commit, write_json
from vmbrl3_sb3.app.resume import FINAL_MODEL
from vmbrl3_sb3.common.zoo import sha256_of


def nothing_to_do(run_dir: Path, file: str, episodes: int) -> str | None:
    """Why ``run_dir`` needs no new ``file`` of ``episodes`` episodes, as the line to print (its final model is
    not here: it finished on another machine or not yet; the file holds that many episodes of the final model as
    it is now), or None: measure it."""
    model_path = run_dir / FINAL_MODEL
    if not model_path.is_file():
        return f"{run_dir.name}: not finished here (no {FINAL_MODEL}), nothing to measure"
    try:
        previous = json.loads((run_dir / file).read_text())
        if len(previous["episodes"]) == episodes and previous["model_sha256"] == sha256_of(model_path):
            return f"{run_dir.name}: up to date"
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


def measured_model(run_dir: Path, model: Any, started: float) -> dict[str, Any]:
    """The fields that name what a diagnostic measured: the final model's steps, file and sha256, the commit of
    the code that measured it and the seconds since ``started`` (a ``time.perf_counter()``)."""
    return {
        "num_timesteps": int(model.num_timesteps),
        "model": FINAL_MODEL,
        "model_sha256": sha256_of(run_dir / FINAL_MODEL),
        "commit": git_commit(),
        "seconds": round(time.perf_counter() - started, 1),
    }


def measure_final_policy(run_dir: Path, episodes: int, file: str, unmeasurable: Callable[[str], str | None],
                         record_of: Callable[[Path, int], dict[str, Any]],
                         described: Callable[[dict[str, Any]], str]) -> str:
    """Measure one run folder's final policy over ``episodes`` episodes into its ``file`` with ``record_of``, unless
    ``unmeasurable`` says why its task (the env id of its ``config.yml``) is not one to measure, or
    :func:`nothing_to_do`: the line that says which, or what ``described`` tells of the record."""
    env_id = str(yaml.safe_load((run_dir / "config.yml").read_text()).get("env"))
    if (why := unmeasurable(env_id)) is not None:
        return f"{run_dir.name}: {env_id} {why}, nothing to measure"
    if (skipped := nothing_to_do(run_dir, file, episodes)) is not None:
        return skipped
    record = record_of(run_dir, episodes)
    write_json(run_dir / file, record)
    return f"{run_dir.name} at step {record['num_timesteps']}: {described(record)} ({record['seconds']} s)"
