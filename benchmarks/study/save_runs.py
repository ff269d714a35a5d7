"""Keep a study's curves where git keeps them: each run's config, evaluations, progress, representation, posture
and reach diagnostics, its subprocess log and the ledger, copied from a runs dir (which holds gigabytes of
checkpoints and replay) into a small folder; with ``--carry``, also each unfinished run's newest checkpoint
without its replay's frames (``vmbrl3 pack``), so that :mod:`benchmarks.study.restore_runs` can go on with it on
another machine.

A study runs for days on a machine that may be replaced; this is what its report is rebuilt from, what a reader
checks it against and, carried, what the next machine resumes. Copies are atomic, a run at a time; rerun it as the
runs go on (it overwrites). A finished run (its final model written) gets ``finished.json`` (its step and the final
model's sha256) instead of a carry; a run that is training (its folder locked) keeps the carry it had.

    python -m benchmarks.study.save_runs --runs-dir runs/study100k --to benchmarks/results/sample_efficiency_100k_runs
    python -m benchmarks.study.save_runs --runs-dir runs/study100k --to ... --carry --since LANDED

``--since LANDED`` (the commit the session began from, the last one that landed) adds up the binary diffs of every
commit since it and of the uncommitted change (:mod:`benchmarks.study.diff_size`) and exits 3 when they pass
``--max-diff-mib``: carries are rewritten at every save, so commit them once per submission.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from benchmarks.study.diff_size import SUBMISSION_LIMIT_MIB, diff_size
from benchmarks.study.runner import FINISHED, LEDGER, LOGS, run_folders, steps_done
from benchmarks.study.summary import POSTURE_FILE, REACH_FILE, REPRESENTATION_FILE
from vmbrl3_sb3.app.portable import CARRIED, pack, read_manifest
from vmbrl3_sb3.app.run import Run
from vmbrl3_sb3.app.run_folder import RunFolderBusy
from vmbrl3_sb3.common.io import atomic_write_bytes
from vmbrl3_sb3.common.zoo import sha256_of

#: What the curves and the diagnostics are read from.
RUN_FILES = ("config.yml", "evaluations.npz", "progress.csv", REPRESENTATION_FILE, POSTURE_FILE, REACH_FILE,
             CARRIED)
RUN_LOG = "train.log"  # the run's subprocess log (RUNS_DIR/logs/<run>.log), beside its files
CARRY = "carry"  # a saved run's vmbrl3 pack bundle
#: What a carry leaves out: files a resumed run does not need (it writes its own events and strip again).
CARRY_WITHOUT = ("best_model.zip", "final_model.zip", "imagination.png", "events.out.tfevents.*")


def _carry(folder: Path, saved: Path) -> str:
    """Pack ``folder``'s newest checkpoint into ``saved/carry`` (unless it holds that step already); what was done."""
    target = saved / CARRY
    step = steps_done(folder)
    if target.is_dir():
        try:
            if read_manifest(target)["num_timesteps"] == step:
                return f"carry at step {step} already"
        except ValueError:
            pass
    fresh = saved / f".{CARRY}.new"
    shutil.rmtree(fresh, ignore_errors=True)
    try:
        pack(folder, fresh, CARRY_WITHOUT)
    except RunFolderBusy:
        return "training now: its carry is left as it was"
    shutil.rmtree(target, ignore_errors=True)
    fresh.rename(target)
    checkpoint = Run(folder).latest_checkpoint()
    size = sum(p.stat().st_size for p in checkpoint.iterdir()) if checkpoint is not None else 0
    return f"carried at step {step} ({_megabytes(target)} MB; its checkpoint {size / 1e6:.0f} MB)"


def _megabytes(folder: Path) -> str:
    return f"{sum(p.stat().st_size for p in folder.rglob('*') if p.is_file()) / 1e6:.1f}"


def save_runs(runs_dir: Path, to: Path, carry: bool = False) -> dict[str, str]:
    """Copy the curve files of every run folder of ``runs_dir`` (those with a ``config.yml``) and its ledger into
    ``to``, with ``carry`` each unfinished run's newest checkpoint too; returns {run: what was kept}."""
    saved: dict[str, str] = {}
    for folder in run_folders(runs_dir):
        target = to / folder.name
        for name in RUN_FILES:
            if (folder / name).is_file():
                atomic_write_bytes(target / name, (folder / name).read_bytes())
        log = runs_dir / LOGS / f"{folder.name}.log"
        if log.is_file():
            atomic_write_bytes(target / RUN_LOG, log.read_bytes())
        run = Run(folder)
        if run.final_model.is_file():
            record = {"num_timesteps": steps_done(folder), "final_model_sha256": sha256_of(run.final_model)}
            atomic_write_bytes(target / FINISHED, json.dumps(record, indent=1).encode())
            shutil.rmtree(target / CARRY, ignore_errors=True)
            saved[folder.name] = "finished"
        elif (folder / FINISHED).is_file():
            atomic_write_bytes(target / FINISHED, (folder / FINISHED).read_bytes())
            saved[folder.name] = "finished (restored)"
        elif carry and run.latest_checkpoint() is not None:
            saved[folder.name] = _carry(folder, target)
        else:
            saved[folder.name] = "curves"
    if (runs_dir / LEDGER).is_file():
        atomic_write_bytes(to / LEDGER, (runs_dir / LEDGER).read_bytes())
    return saved


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs-dir", type=Path, required=True, help="the study's --runs-dir")
    parser.add_argument("--to", type=Path, required=True, help="the folder to copy into (made if missing)")
    parser.add_argument("--carry", action="store_true",
                        help="also each unfinished run's newest checkpoint, without its replay's frames (vmbrl3 pack)")
    parser.add_argument("--since", metavar="REV",
                        help="the commit the submission starts from: add up the diffs since it, uncommitted included")
    parser.add_argument("--max-diff-mib", type=float, default=SUBMISSION_LIMIT_MIB - 16,
                        help="with --since: exit 3 when the diffs pass this (default %(default)s MiB)")
    args = parser.parse_args(argv)
    try:
        saved = save_runs(args.runs_dir, args.to, args.carry)
        size = diff_size(args.to, args.since) if args.since else None
    except (FileNotFoundError, OSError, ValueError) as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 2
    kept = "; ".join(f"{name}: {what}" for name, what in saved.items())
    print(f"{len(saved)} runs' curves and the ledger copied to {args.to}: {kept or 'no runs'}")
    if size is None:
        return 0
    print(size.describe())
    if size.total > args.max_diff_mib * 2**20:
        print(f"{parser.prog}: error: the {size.describe()} pass --max-diff-mib {args.max_diff_mib:g}: carry once "
              f"per submission (squash what came since: git reset --soft {args.since}, then one commit)",
              file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
