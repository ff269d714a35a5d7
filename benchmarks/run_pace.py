"""The wall time of a real training run per 1,000 agent steps, and the 100k-frame run it extrapolates to.

Each code (this checkout, and with ``--compare REV`` the code at git revision ``REV`` in a detached worktree)
runs ``python -m vmbrl3_sb3.cli train`` for ``--steps`` agent steps on the real env, one after the other with
the same threads. The pace is the time between the run's checkpoints (one per ``--eval-freq`` steps, after that
step's evaluation), from the first at or after ``--from-step`` (past the random prefill and the first block of
updates) to the run's end, evaluations and checkpoints included; the 100k-frame figure is the measured time to
that checkpoint plus the rest of the ``--target-frames`` at that pace. ``--layout-compare`` answers how a study
should use 2 cores: one run at a time at 2 threads, or two at once at 1 thread each (alternating; the study's
wall time for ``--study-runs`` runs from each layout's median run).

    OMP_NUM_THREADS=2 python -m benchmarks.run_pace --env DMC-cheetah-run --compare 53002e1
    python -m benchmarks.run_pace --env DMC-cheetah-run --layout-compare --out benchmarks/results/run_layouts.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import command_line, git_commit, machine_info, write_json
from benchmarks.train_throughput import _worktree

ROOT = Path(__file__).resolve().parent.parent


def _latest_step(run_dir: Path) -> int | None:
    """The step of the run's newest complete checkpoint (``checkpoints/latest.json``), or None yet."""
    try:
        pointer = json.loads((run_dir / "checkpoints" / "latest.json").read_text())
    except (OSError, ValueError):
        return None
    name = str(pointer.get("dir") or "")
    digits = "".join(ch for ch in Path(name).name if ch.isdigit())
    return int(digits) if digits else None


def measure(tree: Path, args: argparse.Namespace, work: Path, names: list[str],
            threads: int | None = None) -> list[dict]:
    """Training runs of the code in ``tree``, one per name, all at once (``threads`` threads each; default this
    process's ``OMP_NUM_THREADS``), watched: the time each checkpoint (one per ``--eval-freq`` steps, after its
    evaluation) appears; each run's pace between its first at or after ``--from-step`` and its end.
    Each run's stderr goes to ``work/<name>.stderr.log``, not to a pipe that a long log could fill."""
    env = dict(os.environ) if threads is None else {**os.environ, "OMP_NUM_THREADS": str(threads)}
    start = time.perf_counter()
    children, logs = {}, {}
    for name in names:
        command = [sys.executable, "-m", "vmbrl3_sb3.cli", "train", "--env", args.env, "--seed", "0", "--size",
                   args.size, "--steps", str(args.steps), "--log-dir", str(work), "--run-name", name,
                   "--eval-freq", str(args.eval_freq), "--eval-episodes", str(args.eval_episodes),
                   "--checkpoint-freq", str(args.eval_freq), "--device", "cpu", "--no-progress"]
        logs[name] = work / f"{name}.stderr.log"
        with logs[name].open("w") as log:
            children[name] = subprocess.Popen(command, cwd=tree, stdout=subprocess.DEVNULL, stderr=log, env=env)
    seen: dict[str, dict[int, float]] = {name: {} for name in names}
    walls: dict[str, float] = {}
    while len(walls) < len(names):
        for name, child in children.items():
            if name in walls:
                continue
            run_dir = next((p for p in work.glob(f"{name}*") if p.is_dir()), None)
            step = None if run_dir is None else _latest_step(run_dir)
            if step is not None and step not in seen[name]:
                seen[name][step] = time.perf_counter() - start
            if child.poll() is not None:
                walls[name] = time.perf_counter() - start
        time.sleep(0.5)
    failed = [name for name, child in children.items() if child.returncode]
    if failed:
        raise RuntimeError(f"training in {tree} failed:\n{logs[failed[0]].read_text()[-3000:]}")
    return [_pace({**seen[name], args.steps: walls[name]}, walls[name], args) for name in names]


def _pace(seen: dict[int, float], wall: float, args: argparse.Namespace) -> dict:
    """One run's pace from the times its checkpoints appeared, and the ``--target-frames`` run it gives."""
    marks = sorted((step, sec) for step, sec in seen.items() if step >= args.from_step)
    if len(marks) < 2:
        raise RuntimeError(f"no checkpoint at or after step {args.from_step} before the end: {seen}")
    (step0, sec0), (step1, sec1) = marks[0], marks[-1]
    per_1000 = 1000 * (sec1 - sec0) / (step1 - step0)
    steps_total = args.target_frames // args.action_repeat
    run_seconds = sec0 + (steps_total - step0) * per_1000 / 1000
    return {"checkpoint_seconds": {str(k): round(v, 1) for k, v in sorted(seen.items())}, "from_step": step0,
            "to_step": step1, "seconds_at_from_step": sec0, "seconds_per_1000_steps": per_1000, "wall_seconds": wall,
            "target_frames": args.target_frames, "target_run_seconds": run_seconds,
            "target_run_hours": run_seconds / 3600}


def layout_compare(args: argparse.Namespace, work: Path) -> dict:
    """Which finishes a study of ``--study-runs`` runs sooner on this machine: one run at a time at 2 threads, or
    two at once at 1 thread each. Alternates the two layouts ``--rounds`` times (the host's speed drifts)."""
    rounds: dict[str, list] = {"one_run_2_threads": [], "two_runs_1_thread": []}
    for index in range(args.rounds):
        rounds["one_run_2_threads"].append(measure(ROOT, args, work, [f"one{index}"], threads=2))
        rounds["two_runs_1_thread"].append(measure(ROOT, args, work, [f"two{index}a", f"two{index}b"], threads=1))
    hours = {layout: float(np.median([r["target_run_hours"] for runs in found for r in runs]))
             for layout, found in rounds.items()}
    study = {"one_run_2_threads": args.study_runs * hours["one_run_2_threads"],
             "two_runs_1_thread": -(-args.study_runs // 2) * hours["two_runs_1_thread"]}
    return {"rounds": rounds, "run_hours_median": hours, "study_runs": args.study_runs, "study_hours": study,
            "sooner": min(study, key=study.get), "ratio": study["one_run_2_threads"] / study["two_runs_1_thread"]}


def main(argv: list[str] | None = None) -> None:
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
    parser.add_argument("--layout-compare", action="store_true",
                        help="one run at 2 threads against two at once at 1 thread each (this code, alternating)")
    parser.add_argument("--rounds", type=int, default=1, help="--layout-compare: rounds of both layouts")
    parser.add_argument("--study-runs", type=int, default=15, help="--layout-compare: runs of the study to finish")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "run_pace.json"))
    args = parser.parse_args(argv)
    if args.layout_compare and args.compare:
        parser.error("--layout-compare times this code only: drop --compare")
    trees = {}
    if args.compare:
        base, commit = _worktree(args.compare, ROOT)
        trees[f"baseline {commit[:12]}"] = base
    trees["current"] = ROOT
    report: dict = {"command": command_line(), "commit": git_commit(), "machine": machine_info(),
                    "settings": vars(args), "runs": {}}
    if args.layout_compare:
        with tempfile.TemporaryDirectory() as work:
            report["layouts"] = layouts = layout_compare(args, Path(work))
        del report["runs"]
        hours = layouts["study_hours"]
        print(f"a {args.study_runs}-run study: {hours['one_run_2_threads']:.2f} h one run at 2 threads, "
              f"{hours['two_runs_1_thread']:.2f} h two runs at 1 thread: {layouts['sooner']} sooner")
        write_json(Path(args.out), report)
        print(f"wrote {args.out}")
        return
    with tempfile.TemporaryDirectory() as work:
        for index, (label, tree) in enumerate(trees.items()):
            result = measure(tree, args, Path(work), [f"pace{index}"])[0]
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
