"""What the diagnostics of a finished run's final policy share (:mod:`~benchmarks.study.posture`,
:mod:`~benchmarks.study.reach`): whether a run folder has a final model to measure and a file not yet up to date
with it, and the fields that name the model a file measured, so a rerun skips it until the model changes."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from benchmarks.common import git_commit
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
