"""Keep a study's curves where git keeps them: each run's config, evaluations, progress and representation
diagnostics, its subprocess log and the ledger, copied from a runs dir (which holds gigabytes of checkpoints and
replay) into a small folder.

A study runs for days on a machine that may be replaced; this is what its report is rebuilt from and what a
reader checks it against. Copies are atomic, a run at a time; rerun it as the runs go on (it overwrites).

    python -m benchmarks.study.save_runs --runs-dir runs/study100k --to benchmarks/results/sample_efficiency_100k_runs
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks.study.runner import LEDGER, LOGS
from benchmarks.study.summary import REPRESENTATION_FILE
from vmbrl3_sb3.common.io import atomic_write_bytes

#: What the curves and the diagnostics are read from.
RUN_FILES = ("config.yml", "evaluations.npz", "progress.csv", REPRESENTATION_FILE)
RUN_LOG = "train.log"  # the run's subprocess log (RUNS_DIR/logs/<run>.log), beside its files


def save_runs(runs_dir: Path, to: Path) -> list[str]:
    """Copy the curve files of every run folder of ``runs_dir`` (those with a ``config.yml``) and its ledger into
    ``to``; returns the runs copied."""
    if not runs_dir.is_dir():
        raise FileNotFoundError(f"--runs-dir {runs_dir} is not a folder: pass the study's --runs-dir")
    saved = []
    for folder in sorted(p for p in runs_dir.iterdir() if (p / "config.yml").is_file()):
        for name in RUN_FILES:
            if (folder / name).is_file():
                atomic_write_bytes(to / folder.name / name, (folder / name).read_bytes())
        log = runs_dir / LOGS / f"{folder.name}.log"
        if log.is_file():
            atomic_write_bytes(to / folder.name / RUN_LOG, log.read_bytes())
        saved.append(folder.name)
    if (runs_dir / LEDGER).is_file():
        atomic_write_bytes(to / LEDGER, (runs_dir / LEDGER).read_bytes())
    return saved


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs-dir", type=Path, required=True, help="the study's --runs-dir")
    parser.add_argument("--to", type=Path, required=True, help="the folder to copy into (made if missing)")
    args = parser.parse_args(argv)
    try:
        saved = save_runs(args.runs_dir, args.to)
    except (FileNotFoundError, OSError) as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 2
    print(f"{len(saved)} runs' curves and the ledger copied to {args.to}: {', '.join(saved) or 'no runs'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
