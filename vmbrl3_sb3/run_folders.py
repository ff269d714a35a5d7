"""Run folder names, as rl-zoo numbers its runs: a new run never refuses, nor overwrites, an existing one.

The first run of ``(env, variant, seed)`` is ``LOG_DIR/<env>_<variant>_s<seed>/`` (the name that
``--resume`` and the benchmarks' study runner look for); another one with the same flags goes to
``<name>_2``, then ``<name>_3``: one more than the highest number there (rl-zoo's ``<env>_<n>``).
"""

from __future__ import annotations

import re
from pathlib import Path


def run_name(env_id: str, variant: str, seed: int) -> str:
    """``<env>_<variant>_s<seed>``, the env made file-name safe (``tests.envs:DotEnv`` -> ``tests.envs-DotEnv``)."""
    return f"{re.sub(r'[^A-Za-z0-9._-]+', '-', env_id)}_{variant}_s{seed}"


def run_number(folder: Path, name: str) -> int | None:
    """``n`` of a folder called ``<name>_<n>`` (1 for ``<name>`` itself), None for any other folder."""
    if folder.name == name:
        return 1
    match = re.fullmatch(re.escape(name) + r"_(\d+)", folder.name)
    return int(match.group(1)) if match else None


def next_run_dir(log_dir: str | Path, name: str) -> Path:
    """The folder of a new run called ``name`` in ``log_dir``: ``name``, else ``name_<highest number + 1>``."""
    log_dir = Path(log_dir)
    folders = [p for p in log_dir.iterdir() if p.is_dir()] if log_dir.is_dir() else []
    numbers = [n for n in (run_number(p, name) for p in folders) if n is not None]
    return log_dir / (name if not numbers else f"{name}_{max(numbers) + 1}")


__all__ = ["next_run_dir", "run_name", "run_number"]
