"""The command the per-run diagnostics share (:mod:`~benchmarks.study.representation`,
:mod:`~benchmarks.study.posture`, :mod:`~benchmarks.study.reach`): ``--runs-dir`` and one count option, then one
measurement per run folder, each printed as a line; a run whose measurement fails is named on stderr with why, the
others are still measured, and the exit status is 1."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import yaml

from benchmarks.study.runner import run_folders

#: What a diagnostic does to one run folder with the count asked for: measures it (writing its file there), or
#: says why not; the line it returns is printed. An OSError, ValueError, KeyError or YAMLError it raises is the
#: run's failure.
Measure = Callable[[Path, int], str]


def measure_each_run(argv: list[str] | None, description: str, count: str, default: int, what: str,
                     measure: Measure) -> int:
    """Parse ``--runs-dir`` and ``--COUNT`` (at least 1; ``what`` says what it counts) from ``argv`` and
    ``measure`` every run folder of the runs dir, by name: 0, or 1 when a run's measurement failed."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--runs-dir", type=Path, required=True, help="the study's --runs-dir")
    parser.add_argument(f"--{count}", type=int, default=default, help=f"{what} (default {default})")
    args = parser.parse_args(argv)
    n = getattr(args, count)
    if n < 1:
        parser.error(f"--{count} {n}: give at least 1")
    try:
        folders = run_folders(args.runs_dir)
    except FileNotFoundError as err:
        parser.error(str(err))
    failed = 0
    for run_dir in folders:
        try:
            line = measure(run_dir, n)
        except (OSError, ValueError, KeyError, yaml.YAMLError) as err:
            print(f"{run_dir.name}: {err}", file=sys.stderr)
            failed += 1
            continue
        print(line, flush=True)
    return 1 if failed else 0
