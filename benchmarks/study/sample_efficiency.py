"""Sample efficiency: ``vmbrl3`` (pre-trained) against ``scratch`` and ``naive_finetune``, per task and seed.

The study compares arms: by default the variants (``--variants``), each an arm of its name; ``--arms
NAME=VARIANT[:key=value,...]`` names arms of its own, each a variant with ``-p`` hyperparameters of ``vmbrl3
train`` (``--arms vmbrl3_fixed=vmbrl3:finetune_encoder=false scratch=scratch``); ``--arm-tasks ARM=TASK,...`` runs
an arm on some of the tasks only (not the target arm). Every planned (seed, task, arm) is one
``vmbrl3 train --resume`` subprocess writing into ``RUNS_DIR/<task>_<arm>_s<seed>/``, evaluated every
``--eval-freq`` agent steps, with a checkpoint at the same frequency. Runs go seed-major (for seed: for task: for
arm), so a partial study has every arm of the first seeds. A finished run is skipped; an unfinished one goes on
from its newest checkpoint, so a long study can stop (``--time-limit``, Ctrl-C, SIGTERM) and go on later by
running the same command again.

``--workers N`` trains up to N runs at the same time, each with ``OMP_NUM_THREADS=--threads``, starting the next
unfinished run of the plan whenever one ends. With ``--workers 2 --threads 1`` two runs share a 2-core machine;
each run's wall time then includes the contention, and the ledger's session records workers and threads. The runs are
trained by :mod:`benchmarks.study.runner`: how a stop reaches them (each trains on to its next episode boundary
to write an exact checkpoint), the ledger, the logs, and the runs-dir lock that keeps two studies apart.

After every run and at the end, all run folders under ``RUNS_DIR`` are aggregated into ``--out`` (JSON) and a
PNG beside it: per task and arm the mean curve over seeds on a common frame grid (frames = agent steps x
action repeat) with a 95% bootstrap band, per-seed and mean final scores, the target arm's (``--target``, default
``scratch``) final mean score as the target, the frames at which each arm's mean curve first reaches it, and the
sample-efficiency ratio (the target's frames to target / the arm's). The report keeps its keys: ``variants``
holds the arms; its ``status.remaining`` is what the planned runs have left, in steps and in hours at the pace
measured so far (also in the summary line). ``RUNS_DIR/ledger.json`` keeps each subprocess' wall time,
exit code and why it stopped; ``RUNS_DIR/logs/<run>.log`` its output.

Default budget, for a 2-core CPU: 10,000 agent steps (20,000 frames at action repeat 2) per run, evaluated every
2,000 steps with 5 episodes, ``small`` preset. With 1,000 random prefill steps, 100 updates at the start and
one per 5 steps after, that is ~1,900 updates of ~1.0 s with 2 threads, ~1.8 s with one
(benchmarks/results/train_throughput.json) plus the evaluations: about 1 h a run on one core, about 18 core-hours
for 2 tasks x 3 variants x 3 seeds (``--workers 2 --threads 1`` runs two at a time on 2 cores). The paper's budget (e.g.
``drawer-open`` at 100% success by 30k steps, ``paper`` preset, a GPU) is far beyond that; the JSON reports what
this budget gave. Run from the repository root::

    python -m benchmarks.study.sample_efficiency --tasks DMC-cheetah-run MW-drawer-open --seeds 0 1 2 --time-limit 600
    python -m benchmarks.study.sample_efficiency --aggregate-only    # rebuild the JSON and PNG from the runs
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.common import ENV_VARS, command_line, git_commit, machine_info, write_json
from benchmarks.study import arguments
from benchmarks.study.arguments import Arm
from benchmarks.study.ranking import rank_arms, ranking_line
from benchmarks.study.runner import (
    LOGS,
    UNKNOWN_COMMIT,
    PlannedRun,
    Study,
    StudyLock,
    StudyLocked,
    failed_exit,
    read_ledger,
    run_commits,
    run_finished,
    steps_done,
)
from benchmarks.study.summary import TARGET_VARIANT, summarize_tasks, summary_line
from vmbrl3_sb3.app.plotting import Curve, figure, load_curve, save_figure
from vmbrl3_sb3.app.portable import CARRIED
from vmbrl3_sb3.app.run import Run
from vmbrl3_sb3.app.run_folder import run_name

PACKAGES = ("torch", "numpy", "mujoco", "dm-control", "metaworld", "gymnasium", "stable-baselines3")
BUDGET_WHY = (
    "the default budget (10,000 steps a run) is one a 2-core CPU finishes: the small preset takes ~1.0 s per "
    "update at batch 16x50 with 2 threads, ~1.8 s with one (benchmarks/results/train_throughput.json); with the "
    "zoo's 1,000 prefill steps, 100 updates at the start and one per 5 steps after, a 10,000-step run is ~1,900 "
    "updates, about 1 h on one core with its evaluations, so 18 runs (2 tasks x 3 variants x 3 seeds) take about "
    "18 core-hours; this study's cost as measured: each run's pace and status.remaining; checkpoints at every "
    "evaluation so that a stopped run loses at most one evaluation interval"
)
BUDGET_NOTE = (
    "results at this budget on this CPU, as measured; not the paper's budget (the paper preset on a GPU, longer "
    "runs; e.g. it reports drawer-open at 100% success by 30k steps), so they neither confirm nor refute its claims"
)


# ------------------------------------------------------------------------------------------ the plan


def planned_runs(tasks: list[str], arms: list[str], seeds: list[int],
                 arm_tasks: dict[str, list[str]] | None = None) -> list[tuple[str, str, int]]:
    """(task, arm, seed) of every run, seed-major: every arm of a seed before the next seed; an arm named in
    ``arm_tasks`` runs on its tasks only (``--arm-tasks``)."""
    only = arm_tasks or {}
    return [(task, arm, seed) for seed in seeds for task in tasks for arm in arms if task in only.get(arm, tasks)]


def train_command(task: str, arm: str, seed: int, args: argparse.Namespace) -> list[str]:
    """The ``vmbrl3 train --resume`` command of one run of the arm named ``arm`` (of ``args.arm_table``).

    An arm named as its variant trains in ``vmbrl3 train``'s own folder name (``<task>_<variant>_s<seed>``, as
    before arms existed, so such runs resume as they were); another arm names its folder (``--run-name``).
    """
    spec = args.arm_table[arm]
    cmd = [sys.executable, "-m", "vmbrl3_sb3.app.cli", "train", "--env", task, "--variant", spec.variant,
           "--seed", str(seed),
           "--size", args.size, "--steps", str(args.steps), "--log-dir", str(Path(args.runs_dir).resolve()),
           "--eval-freq", str(args.eval_freq), "--eval-episodes", str(args.eval_episodes),
           "--checkpoint-freq", str(args.eval_freq), "--device", "cpu", "--no-progress"]
    if args.pretrained is not None:
        cmd += ["--pretrained", args.pretrained]
    for item in (*args.hyperparams, *spec.hyperparams):
        cmd += ["-p", item]
    if spec.name != spec.variant:
        cmd += ["--run-name", run_name(task, spec.name, seed)]
    return [*cmd, "--resume"]


def study_plan(args: argparse.Namespace) -> list[PlannedRun]:
    """The runs of the study, in :func:`planned_runs` order, each with its folder and :func:`train_command`."""
    runs_dir = Path(args.runs_dir)
    return [PlannedRun(task, args.arm_table[arm].variant, seed, runs_dir / run_name(task, arm, seed),
                       train_command(task, arm, seed, args), arm=arm)
            for task, arm, seed in planned_runs(args.tasks, list(args.arm_table), args.seeds, args.arm_tasks)]


def arm_of(folder: Path, config: dict[str, Any]) -> str:
    """The arm of a run folder: the ``<arm>`` of its name ``<task>_<arm>_s<seed>``, else its config's variant."""
    suffix = f"_s{int(config['seed'])}"
    prefix = run_name(str(config["env"]), "", int(config["seed"]))[:-len(suffix)]  # "<task>_"
    name = folder.name
    if name.startswith(prefix) and name.endswith(suffix) and len(name) > len(prefix) + len(suffix):
        return name[len(prefix):-len(suffix)]
    return str(config["variant"])


# ------------------------------------------------------------------------------------------ aggregation


def pace(invocations: list[dict[str, Any]], steps: int) -> list[dict[str, Any]]:
    """A run's wall time per agent step for each ``OMP_NUM_THREADS`` its invocations ran with (from their commands),
    and what the whole run of ``steps`` would take at that pace. Work redone after a stop (from the checkpoint on)
    counts in the wall time but not in the steps, so a stopped-and-resumed pace is a little slow."""
    groups: dict[int | None, list[float]] = {}
    for invocation in invocations:
        match = re.match(r"OMP_NUM_THREADS=(\d+) ", invocation.get("command") or "")
        threads = int(match.group(1)) if match else None
        done = int(invocation.get("steps_after") or 0) - int(invocation.get("steps_before") or 0)
        total = groups.setdefault(threads, [0.0, 0.0, 0.0])  # steps, wall seconds, invocations
        total[0] += max(done, 0)
        total[1] += float(invocation["wall_seconds"])
        total[2] += 1
    rows = []
    for threads, (done, wall, count) in sorted(groups.items(), key=lambda item: (item[0] is None, item[0] or 0)):
        per_step = wall / done if done > 0 else None
        rows.append({"threads": threads, "invocations": int(count), "steps": int(done), "wall_seconds": round(wall, 1),
                     "seconds_per_1000_steps": None if per_step is None else round(1000 * per_step, 1),
                     "run_seconds_at_this_pace": None if per_step is None else round(per_step * steps)})
    return rows


def _run_statuses(runs_dir: Path, plan: list[tuple[str, str, int]], steps: int, ledger: dict[str, Any],
                  arm_table: dict[str, Arm]) -> tuple[list[dict[str, Any]], dict[str, tuple[Path, str]]]:
    """Per-run status of the plan (task, arm, seed) and of every other run folder found; also the folders that
    have a config, each with its arm (:func:`arm_of`)."""
    found: dict[str, tuple[Path, str]] = {}
    configs: dict[str, dict[str, Any]] = {}
    if runs_dir.is_dir():
        for folder in sorted(runs_dir.iterdir()):
            if folder.is_dir() and (folder / "config.yml").is_file():
                try:
                    configs[folder.name] = Run(folder).config()
                except (OSError, ValueError):
                    continue
                found[folder.name] = (folder, arm_of(folder, configs[folder.name]))
    rows = [(t, a, arm_table[a].variant, s, steps) for t, a, s in plan]
    names = {run_name(t, a, s) for t, a, s in plan}
    for name, config in configs.items():
        if name not in names:
            rows.append((str(config["env"]), found[name][1], str(config["variant"]), int(config["seed"]),
                         int(config.get("settings", {}).get("steps", 0))))
    statuses = []
    for task, arm, variant, seed, target in rows:
        name = run_name(task, arm, seed)
        run_dir = runs_dir / name
        entry = ledger["runs"].get(name, {})
        invocations = entry.get("invocations", [])
        last = invocations[-1] if invocations else {}
        complete = run_finished(run_dir, target)
        code = last.get("exit_code")
        failed = bool(last) and not complete and failed_exit(code, last.get("stopped_by"))
        if complete:
            status = "complete"
        elif failed:
            status = "failed"
        elif name in found or invocations:
            status = "partial"
        else:
            status = "not started"
        statuses.append({
            "run": name, "task": task, "arm": arm, "variant": variant, "seed": seed, "run_dir": str(run_dir),
            "log": str(runs_dir / LOGS / f"{name}.log") if invocations else None,
            "status": status, "complete": complete, "steps_done": steps_done(run_dir), "steps_target": target,
            "wall_seconds": round(sum(i["wall_seconds"] for i in invocations), 1) if invocations else None,
            "pace": pace(invocations, target),
            "invocations": len(invocations), "commits": run_commits(entry), "last_exit_code": code,
            "stopped_by": last.get("stopped_by"),
            "error_tail": last.get("error_tail") if failed else None, "train_command": last.get("command"),
            "carried": carried(run_dir),
        })
    return statuses, found


def carried(run_dir: Path) -> list[dict[str, Any]]:
    """Each time the run was carried to another machine (its ``carried.json``: ``vmbrl3 unpack``): at which step,
    from and to which CPU, how many of the replay's frames came back identical and how many episodes diverged."""
    try:
        records = json.loads((run_dir / CARRIED).read_text())
    except (OSError, ValueError):
        return []
    return [{"num_timesteps": r["num_timesteps"], "from": r["packed"]["machine"].get("cpu_model"),
             "to": r["unpacked"]["machine"].get("cpu_model"),
             "frames_identical_fraction": r["frames_identical_fraction"],
             "episodes_diverged": r.get("episodes_diverged", 0)} for r in records if isinstance(r, dict)]


def _load_curves(found: dict[str, tuple[Path, str]]) -> tuple[list[Curve], list[Curve]]:
    """Each run's curve of its main metric, and, for the runs whose main metric is not the return, of the return;
    each labelled by its arm (in ``Curve.variant``, which the grouping and the figure's legend read)."""
    curves, returns = [], []
    for folder, arm in found.values():
        try:
            curve = dataclasses.replace(load_curve(folder), variant=arm)
            if curve.metric != "return":
                returns.append(dataclasses.replace(load_curve(folder, metric="return"), variant=arm))
        except (OSError, ValueError, KeyError):
            continue  # no evaluation yet
        curves.append(curve)
    return curves, returns


def _return_panels(returns: list[Curve]) -> list[Curve]:
    """The return curves as panels of their own, titled ``<task> (return)``."""
    return [dataclasses.replace(c, env=f"{c.env} (return)") for c in returns]


def in_curves(curves: Sequence[Curve], tasks: dict[str, dict[str, Any]]) -> list[Curve]:
    """The runs each arm's summary in ``tasks`` (a task's summaries of one metric) has its mean curve over
    (``seeds_in_curve``: its complete seeds while it has any), so that the figure shows the report's curves."""
    def kept(curve: Curve) -> bool:
        arm = tasks.get(curve.env, {}).get("variants", {}).get(curve.variant)
        return arm is None or curve.seed in arm["seeds_in_curve"]
    return [c for c in curves if kept(c)]


def write_png(curves: list[Curve], tasks: dict[str, dict[str, Any]], path: Path,
              returns: Sequence[Curve] = (), target: str = TARGET_VARIANT) -> Path | None:
    """The curves (plotting.figure) of the runs the summaries' mean curves are over, then the ``returns`` in
    panels of their own, with each panel's target as a dashed line; None without curves."""
    if not curves:
        return None
    by_return = {name: t["return"] for name, t in tasks.items() if "return" in t}
    fig = figure([*in_curves(curves, tasks), *_return_panels(in_curves(returns, by_return))])
    targets = {**tasks, **{f"{name} (return)": section for name, section in by_return.items()}}
    for ax in fig.axes:
        task = targets.get(ax.get_title())
        if task is None or task["target"] is None:
            continue
        ax.axhline(task["target"]["score"], color="0.4", linestyle="--", linewidth=1, label=f"target: {target} final")
        ax.legend(loc="best", fontsize="small")
    return save_figure(fig, path)


def aggregate(args: argparse.Namespace,
              ledger: dict[str, Any]) -> tuple[dict[str, Any], list[Curve], list[Curve]]:
    """Status of every run, the per-task summaries of the run folders' evaluations, and their curves (the main
    metric's, and the return's where that is another)."""
    runs_dir = Path(args.runs_dir)
    plan = planned_runs(args.tasks, list(args.arm_table), args.seeds, args.arm_tasks)
    statuses, found = _run_statuses(runs_dir, plan, args.steps, ledger, args.arm_table)
    curves, returns = _load_curves(found)
    tasks = summarize_tasks(curves, statuses, list(args.arm_table), returns, args.target, args.level_table)
    counts = {key: sum(s["status"] == key for s in statuses) for key in ("complete", "partial", "failed")}
    counts["not_started"] = sum(s["status"] == "not started" for s in statuses)
    walls = [s["wall_seconds"] for s in statuses if s["wall_seconds"] is not None]
    status = {"total": len(statuses), **counts, "study_complete": counts["complete"] == len(statuses),
              "wall_hours_measured": round(sum(walls) / 3600, 3),
              "remaining": remaining_cost(statuses, {run_name(t, a, s) for t, a, s in plan}, args.threads,
                                          args.workers)}
    commits = task_commits(statuses)
    status["mixed_commits"] = sorted(task for task, found in commits.items() if len(found) > 1)
    return {"status": status, "commits": commits, "tasks": tasks, "runs": statuses}, curves, returns


def remaining_cost(statuses: list[dict[str, Any]], planned: set[str], threads: int,
                   workers: int) -> dict[str, Any]:
    """What the planned runs have left: agent steps per task and in all, and the hours they take at the pace
    measured so far with ``threads`` (:func:`pace`: a task's runs' wall seconds over their steps; a task with no
    measured run takes the other tasks' pace, its ``pace_from`` says so; None where nothing was measured).
    ``run_hours`` is one run after another; ``wall_hours`` is that over ``workers``, since runs that share the
    machine were measured sharing it."""
    done: dict[str, list[float]] = {}  # task -> [steps, seconds] measured at `threads`
    left: dict[str, int] = {}
    for status in statuses:
        if status["run"] not in planned:
            continue
        task = status["task"]
        left[task] = left.get(task, 0) + max(int(status["steps_target"]) - int(status["steps_done"]), 0)
        measured = done.setdefault(task, [0.0, 0.0])
        for row in status["pace"]:
            if row["threads"] == threads:
                measured[0] += row["steps"]
                measured[1] += row["wall_seconds"]
    overall = [sum(m[0] for m in done.values()), sum(m[1] for m in done.values())]
    per_task: dict[str, dict[str, Any]] = {}
    hours: float | None = 0.0
    for task, steps in left.items():
        own = done[task][0] > 0
        steps_measured, seconds = done[task] if own else overall
        per_step = seconds / steps_measured if steps_measured > 0 else None
        per_task[task] = {"steps": steps,
                          "seconds_per_1000_steps": None if per_step is None else round(1000 * per_step, 1),
                          "pace_from": "this task's runs" if own else "other tasks' runs" if per_step else None}
        if steps and hours is not None:
            hours = None if per_step is None else hours + steps * per_step / 3600
    return {"steps": sum(left.values()), "threads": threads, "workers": workers, "tasks": per_task,
            "run_hours": None if hours is None else round(hours, 2),
            "wall_hours": None if hours is None else round(hours / workers, 2)}


def task_commits(statuses: list[dict[str, Any]]) -> dict[str, list[str]]:
    """Per task, the distinct commits whose code trained its runs (a task must come from one)."""
    commits: dict[str, list[str]] = {}
    for status in statuses:
        found = commits.setdefault(status["task"], [])
        found.extend(c for c in status["commits"] if c not in found)
    return commits


def mixed_commit_error(ledger: dict[str, Any], plan: list[PlannedRun], commit: str | None) -> str | None:
    """Why training the plan's runs with the code at ``commit`` would mix code versions within a task (a run of
    that task was trained by another commit), or None."""
    by_task: dict[str, set[str]] = {}
    for planned in plan:
        entry = ledger["runs"].get(planned.run_dir.name, {})
        by_task.setdefault(planned.task, set()).update(run_commits(entry))
    for task, found in by_task.items():
        other = sorted(found - {commit, UNKNOWN_COMMIT})
        if other:
            return (f"runs of {task} in this runs dir were trained by commit {', '.join(other)}, and this checkout is "
                    f"{commit}: every run of a task must come from one commit. Run the study from a worktree of that "
                    f"commit (git worktree add ../study {other[0].removesuffix('+dirty')}), use another --runs-dir, "
                    "or pass --allow-mixed-commits")
        if UNKNOWN_COMMIT in found:
            return (f"runs of {task} in this runs dir were trained before the ledger recorded commits, so this "
                    f"checkout ({commit}) cannot tell whether they came from its code: pass --allow-mixed-commits if "
                    "they did, or use another --runs-dir")
    return None


def write_report(args: argparse.Namespace, command: str, machine: dict[str, Any], ledger: dict[str, Any],
                 final: bool = True) -> dict[str, Any]:
    """Aggregate and write ``args.out`` (JSON) and the PNG beside it; returns the report."""
    out = Path(args.out)
    parts, curves, returns = aggregate(args, ledger)
    frames = {task: args.steps * summary["action_repeat"] for task, summary in parts["tasks"].items()}
    report = {
        "benchmark": "sample_efficiency",
        "command": command,
        "description": "vmbrl3 (pre-trained) against scratch and naive_finetune: learning curves (mean over seeds, "
        "95% bootstrap band over seeds, on the frames every seed reached), final scores, the scratch variant's "
        "final mean score as the target, the first evaluation frames at which each variant's mean curve reaches "
        "it, and the sample-efficiency ratio = scratch's frames to target / the variant's (> 1: fewer frames); "
        "separate_from_target_at: the frames where a variant's 95% band and scratch's do not overlap (empty: the "
        "difference is within the spread over seeds; null: either has one seed, so no spread to compare); "
        "each arm's curve, final scores and final_train are over its complete seeds while it has any "
        "(seeds_in_curve), the unfinished ones stay in per_seed; "
        "final_train: the last logged training metrics, mean over seeds, with the token drift and the "
        "task-agnostic model's fit (benchmarks.study.representation) where measured; train_windows: the "
        "actor entropy, KL and reward loss, mean of the values logged in each fifth of the frames budget "
        "(frames: the edges), then over the seeds; final_score_iqm: the "
        "interquartile mean of the seeds' final scores; frames_to_target and the ratio also per seed (per_seed, "
        "sample_efficiency_ratio_per_seed: the spread over seeds); frames_to_level: the frames to the task's "
        "fixed level (settings.levels); with --arms, \"variants\" holds the arms (settings.arms: each arm's "
        "variant and -p items) and the target is settings.target's",
        "machine": machine,
        "budget": {"steps": args.steps, "frames": frames, "eval_freq_steps": args.eval_freq,
                   "eval_every_frames": {t: args.eval_freq * s["action_repeat"] for t, s in parts["tasks"].items()},
                   "eval_episodes": args.eval_episodes, "checkpoint_freq_steps": args.eval_freq, "size": args.size,
                   "device": "cpu", "threads": args.threads, "why": BUDGET_WHY, "note": BUDGET_NOTE},
        "settings": {"tasks": args.tasks, "variants": list(args.arm_table), "seeds": args.seeds,
                     "arms": {a.name: {"variant": a.variant, "hyperparams": list(a.hyperparams),
                                       "tasks": args.arm_tasks.get(a.name, args.tasks)}
                              for a in args.arm_table.values()},
                     "target": args.target, "levels": args.level_table,
                     "pretrained": args.pretrained or "the zoo's default (zoo_configs/vmbrl3.yml)",
                     "hyperparams": args.hyperparams, "runs_dir": str(args.runs_dir),
                     "time_limit_minutes": args.time_limit, "min_left_minutes": args.min_left,
                     "order": "seed-major: for seed, for task, for arm"},
        "final": final,
        **parts,
        "ranking": rank_arms(parts["tasks"], args.tasks, parts["status"]["study_complete"], args.rank_last,
                             args.target),
        "sessions": ledger["sessions"],
    }
    report["summary"] = summary_line(report) + (f" | {ranking_line(report['ranking'])}" if report["ranking"] else "")
    write_json(out, report)
    write_png(curves, parts["tasks"], out.with_suffix(".png"), returns, args.target)
    return report


# ------------------------------------------------------------------------------------------ the command


def build_parser() -> argparse.ArgumentParser:
    """The script's argument parser (:func:`benchmarks.study.arguments.build_parser`, this module's docstring its
    description)."""
    return arguments.build_parser(__doc__)


def _command(argv: list[str] | None) -> str:
    if argv is None:
        return command_line()
    env = " ".join(f"{name}={shlex.quote(os.environ[name])}" for name in ENV_VARS if name in os.environ)
    return " ".join(p for p in (env, "python -m benchmarks.study.sample_efficiency", shlex.join(argv)) if p)


def main(argv: list[str] | None = None) -> int:
    """Run (or with ``--aggregate-only`` only aggregate) the study; 0, 1 if a run failed, 130 / 143 if stopped,
    2 for bad input or a runs dir another study holds."""
    args = arguments.parse_args(argv, __doc__)
    command = _command(argv)
    if args.aggregate_only:
        report = write_report(args, command, machine_info(packages=PACKAGES), read_ledger(Path(args.runs_dir)))
        print(report["summary"])
        return 0
    Path(args.runs_dir).mkdir(parents=True, exist_ok=True)
    try:
        lock = StudyLock(Path(args.runs_dir), command).acquire()
    except StudyLocked as err:
        print(f"{build_parser().prog}: error: {err}", file=sys.stderr)
        return 2
    machine = machine_info(packages=PACKAGES)
    with lock:  # the ledger is read and written under it
        plan = study_plan(args)
        mixed = None if args.allow_mixed_commits else mixed_commit_error(read_ledger(Path(args.runs_dir)), plan,
                                                                          git_commit())
        if mixed is not None:
            print(f"{build_parser().prog}: error: {mixed}", file=sys.stderr)
            return 2
        study = Study(plan, Path(args.runs_dir), args.steps, args.workers, args.threads, args.time_limit,
                      command, machine, lambda ledger, final: write_report(args, command, machine, ledger, final),
                      lock, min_left=args.min_left)
        try:
            study.run()
        finally:
            report = study.write(final=True)
    print(report["summary"] + f"; {args.out}")
    if study.stop_reason == "time limit":
        print(f"time limit reached; run the same command again to go on ({report['status']['complete']}/"
              f"{report['status']['total']} runs complete)")
    if study.signal_code:
        return study.signal_code
    return 1 if study.failed_now else 0


if __name__ == "__main__":
    sys.exit(main())
