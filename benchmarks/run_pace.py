"""The wall time of a real training run per 1,000 agent steps, and the 100k-frame run it extrapolates to.

Each code (this checkout, and with ``--compare REV`` the code at git revision ``REV`` in a detached worktree)
runs ``python -m vmbrl3_sb3.cli train`` for ``--steps`` agent steps on the real env, one after the other with
the same threads. The pace is taken from its ``progress.csv`` over the steps after ``--from-step`` (past the
random prefill and the first block of updates), evaluations and checkpoints included at the run's
``--eval-freq``; the 100k-frame figure is the measured time to ``--from-step`` plus the rest of the
``--target-frames`` at that pace.

    OMP_NUM_THREADS=2 python -m benchmarks.run_pace --env DMC-cheetah-run --compare 53002e1
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import command_line, machine_info, write_json
from benchmarks.train_throughput import _worktree

ROOT = Path(__file__).resolve().parent.parent


def progress(run_dir: Path) -> list[tuple[int, float]]:
    """(total agent steps, seconds elapsed) of every ``progress.csv`` row that has both."""
    rows = []
    with open(run_dir / "progress.csv", newline="") as handle:
        for row in csv.DictReader(handle):
            steps, seconds = row.get("time/total_timesteps"), row.get("time/time_elapsed")
            if steps and seconds:
                rows.append((int(float(steps)), float(seconds)))
    return rows


def pace(rows: list[tuple[int, float]], from_step: int) -> dict[str, float]:
    """Seconds per 1,000 steps from the first row at or after ``from_step`` to the last row."""
    later = [row for row in rows if row[0] >= from_step]
    if len(later) < 2 or later[-1][0] == later[0][0]:
        raise RuntimeError(f"progress.csv has too few rows after step {from_step}: {rows}")
    (step0, sec0), (step1, sec1) = later[0], later[-1]
    return {"from_step": step0, "to_step": step1, "seconds_at_from_step": sec0,
            "seconds_per_1000_steps": 1000 * (sec1 - sec0) / (step1 - step0)}


def measure(tree: Path, args: argparse.Namespace, work: Path, name: str) -> dict:
    """One training run of the code in ``tree``; its pace and the extrapolated ``--target-frames`` wall time."""
    command = [sys.executable, "-m", "vmbrl3_sb3.cli", "train", "--env", args.env, "--seed", "0", "--size",
               args.size, "--steps", str(args.steps), "--log-dir", str(work), "--run-name", name,
               "--eval-freq", str(args.eval_freq), "--eval-episodes", str(args.eval_episodes),
               "--checkpoint-freq", str(args.eval_freq), "--device", "cpu", "--no-progress"]
    start = time.perf_counter()
    child = subprocess.run(command, cwd=tree, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if child.returncode:
        raise RuntimeError(f"training in {tree} failed:\n{child.stderr[-3000:]}")
    run_dir = next(p for p in work.iterdir() if p.is_dir() and p.name.startswith(name))
    result = pace(progress(run_dir), args.from_step)
    steps_total = args.target_frames // args.action_repeat
    result.update(wall_seconds=wall, target_frames=args.target_frames,
                  target_run_seconds=result["seconds_at_from_step"]
                  + (steps_total - result["from_step"]) * result["seconds_per_1000_steps"] / 1000)
    result["target_run_hours"] = result["target_run_seconds"] / 3600
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="DMC-cheetah-run")
    parser.add_argument("--size", default="small")
    parser.add_argument("--steps", type=int, default=3000, help="agent steps of each run")
    parser.add_argument("--from-step", type=int, default=1500, help="the pace counts from here")
    parser.add_argument("--eval-freq", type=int, default=1500)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--target-frames", type=int, default=100_000)
    parser.add_argument("--action-repeat", type=int, default=2, help="frames per agent step of --env")
    parser.add_argument("--compare", metavar="REV", help="also run the code at git revision REV first")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "run_pace.json"))
    args = parser.parse_args()
    trees = {}
    if args.compare:
        base, commit = _worktree(args.compare, ROOT)
        trees[f"baseline {commit[:12]}"] = base
    trees["current"] = ROOT
    report: dict = {"command": command_line(), "machine": machine_info(), "settings": vars(args), "runs": {}}
    with tempfile.TemporaryDirectory() as work:
        for index, (label, tree) in enumerate(trees.items()):
            result = measure(tree, args, Path(work), f"pace{index}")
            report["runs"][label] = result
            print(f"{label}: {result['seconds_per_1000_steps']:.1f} s per 1000 steps, a {args.target_frames}-frame "
                  f"run {result['target_run_hours']:.2f} h", flush=True)
    if args.compare:
        first, last = (report["runs"][label]["target_run_seconds"] for label in trees)
        report["speedup"] = first / last
    write_json(Path(args.out), report)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    main()
