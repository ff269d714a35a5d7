"""What a study's curves say, per task: each arm's mean curve over seeds with its 95% bootstrap band and final
scores, the target arm's final mean score as the target, the frames at which each arm first reaches it, the
sample-efficiency ratio (the target arm's frames to target / the arm's; None where either reaches it at frame 0,
a ratio of nothing learned), where the bands separate, the training diagnostics at the end and over the run,
and the one-line summary. The study (:mod:`benchmarks.study.sample_efficiency`) loads the curves and writes the
report."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vmbrl3_sb3.app.aggregate import interquartile_mean
from vmbrl3_sb3.app.plotting import Curve, bootstrap_band, group_curves, on_common_grid
from vmbrl3_sb3.app.run import Run

#: The arm whose final mean score is the target of the ratios, unless the study names another (--target).
TARGET_VARIANT = "scratch"

# What the world model and the actor-critic had learned at the end of a run (the last value of progress.csv, mean
# over seeds, in the JSON's ``final_train``): the reward loss is comparable between variants; ``rep_loss`` is not
# (each variant predicts its own encoder's tokens), so it is left out.
TRAIN_KEYS = ("train/reward_loss", "train/kl", "train/actor_entropy", "train/value_mean", "train/imagined_reward_mean",
              "train/n_updates")
#: How the training went, not only where it ended (the JSON's ``train_windows``): each of these logged values,
#: mean over each of ``TRAIN_WINDOWS`` equal spans of the frames budget, then over seeds, e.g. whether one arm's
#: actor entropy falls earlier than another's.
TRAIN_WINDOW_KEYS = ("train/actor_entropy", "train/kl", "train/reward_loss")
TRAIN_WINDOWS = 5
#: Seeds each of two curves needs before their bands are compared: one seed's band is its own score, no spread.
MIN_SEEDS_TO_SEPARATE = 2
#: What became of a run's pre-trained representation (:mod:`benchmarks.study.representation` writes it into the
#: run folder): these of its values are read into ``final_train`` beside the logged metrics.
REPRESENTATION_FILE = "representation.json"
REPRESENTATION_KEYS = ("token_drift", "task_agnostic_r2_pretrained", "task_agnostic_r2", "task_agnostic_reliance")
#: Whether a finished DMC run's policy keeps its body upright (:mod:`benchmarks.study.posture`), the same way:
#: the fraction of its episodes spent upside down, and its mean return over the others (what the arm scores where
#: it does not flip; left out for a run whose every episode flipped).
POSTURE_FILE = "posture.json"
POSTURE_KEYS = ("upside_down_episodes", "return_upright_mean")
#: How far a finished Meta-world run's policy gets (:mod:`benchmarks.study.reach`), the same way: the fraction of
#: its episodes in which the hand came near the object, and the mean part of the object's way to its goal it moved.
REACH_FILE = "reach.json"
REACH_KEYS = ("near_object_episodes", "object_progress")
#: The diagnostics files a run folder may hold, with the values ``final_train`` reads from each.
DIAGNOSTICS_FILES = ((REPRESENTATION_FILE, REPRESENTATION_KEYS), (POSTURE_FILE, POSTURE_KEYS),
                     (REACH_FILE, REACH_KEYS))


def frames_to_target(frames: np.ndarray, mean: np.ndarray, target: float) -> float | None:
    """The first frames at which ``mean`` reaches ``target`` (None if it never does)."""
    reached = np.nonzero(mean >= target - 1e-9 * max(1.0, abs(target)))[0]
    return float(frames[reached[0]]) if len(reached) else None


def last_logged(run_dir: Path, keys: Sequence[str] = TRAIN_KEYS) -> dict[str, float]:
    """The last value ``progress.csv`` of a run holds for each of ``keys`` (those it never logged are left out)."""
    path = Path(run_dir) / "progress.csv"
    last: dict[str, float] = {}
    try:
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                last.update({k: float(row[k]) for k in keys if row.get(k) not in (None, "")})
    except (OSError, ValueError):
        return {}
    return last


def window_means(run_dir: Path, edges: Sequence[float], frames_per_step: int,
                 keys: Sequence[str] = TRAIN_WINDOW_KEYS) -> dict[str, list[float | None]]:
    """Each of ``keys``' values in a run's ``progress.csv``, mean over the rows logged within each window of
    frames (``edges``: W+1 increasing frames; window i holds ``edges[i] < frames <= edges[i+1]``, the first its
    start too; a row's frames are its ``time/total_timesteps`` x ``frames_per_step``): {key: W means, None for a
    window without a value}; {} without a readable ``progress.csv``."""
    sums = {k: np.zeros(len(edges) - 1) for k in keys}
    counts = {k: np.zeros(len(edges) - 1) for k in keys}
    try:
        with open(Path(run_dir) / "progress.csv", newline="") as f:
            for row in csv.DictReader(f):
                frames = float(row["time/total_timesteps"]) * frames_per_step
                if frames > edges[-1]:
                    continue
                window = max(int(np.searchsorted(edges, frames, side="left")) - 1, 0)
                for k in keys:
                    if row.get(k) not in (None, ""):
                        sums[k][window] += float(row[k])
                        counts[k][window] += 1
    except (OSError, ValueError, KeyError):
        return {}
    return {k: [float(t / n) if n else None for t, n in zip(sums[k], counts[k], strict=True)] for k in keys}


def _train_windows(runs: list[Curve], frames_budget: int, frames_per_step: int) -> dict[str, Any] | None:
    """:data:`TRAIN_WINDOW_KEYS` over :data:`TRAIN_WINDOWS` equal spans of the frames budget, mean over the runs
    that logged each in each span: {"frames": the W+1 edges, key without ``train/``: W means or None}; None
    without a budget or a run's ``progress.csv``."""
    if frames_budget <= 0:
        return None
    edges = np.linspace(0.0, float(frames_budget), TRAIN_WINDOWS + 1)
    per_run = [window_means(c.run_dir, edges, frames_per_step) for c in runs]
    if not any(per_run):
        return None
    out: dict[str, Any] = {"frames": edges.tolist()}
    for key in TRAIN_WINDOW_KEYS:
        logged = [m[key] for m in per_run if key in m]
        means: list[float | None] = []
        for window in range(TRAIN_WINDOWS):
            values = [means_of_run[window] for means_of_run in logged if means_of_run[window] is not None]
            means.append(float(np.mean(values)) if values else None)
        out[key.removeprefix("train/")] = means
    return out


def measured(run_dir: Path, file: str, keys: Sequence[str]) -> dict[str, float]:
    """The ``keys`` values a run's diagnostics ``file`` holds (none: not measured, or not measurable for the run,
    as the representation of a run without a pre-trained checkpoint; a key it holds as null is left out)."""
    try:
        record = json.loads((Path(run_dir) / file).read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(record, dict):
        return {}
    return {k: float(record[k]) for k in keys if isinstance(record.get(k), (int, float))}


def _train_means(runs: list[Curve]) -> dict[str, float]:
    """The mean over seeds of each :data:`TRAIN_KEYS` value at the end of the runs that logged it, and of each
    value of :data:`DIAGNOSTICS_FILES` of the runs it was measured for."""
    values: dict[str, list[float]] = {}
    for curve in runs:
        found = last_logged(curve.run_dir)
        for file, keys in DIAGNOSTICS_FILES:
            found.update(measured(curve.run_dir, file, keys))
        for key, value in found.items():
            values.setdefault(key, []).append(value)
    return {key.removeprefix("train/"): float(np.mean(v)) for key, v in values.items()}


def curve_runs(runs: list[Curve], complete: dict[tuple[str, int], bool]) -> list[Curve]:
    """The runs an arm's mean curve is over: its complete seeds while it has any, else all its seeds. A seed
    just started would otherwise cut every seed's curve to its first evaluations (the common grid), and the
    target with it; an unfinished seed stays in ``per_seed`` with its latest evaluation."""
    return [c for c in runs if complete.get((c.variant, c.seed), False)] or runs


def _variant_summary(runs: list[Curve], complete: dict[tuple[str, int], bool], frames_budget: int,
                     frames_per_step: int) -> dict[str, Any]:
    in_curve = curve_runs(runs, complete)
    grid, values = on_common_grid(in_curve)
    low, high = bootstrap_band(values)
    mean = values.mean(0)
    curve = {"frames": grid.tolist(), "mean": mean.tolist(), "ci95_low": low.tolist(), "ci95_high": high.tolist()}
    per_seed = [{"seed": c.seed, "frames": float(c.frames[-1]), "final_score": c.final,
                 "complete": complete.get((c.variant, c.seed), False)} for c in runs]
    return {
        "metric": runs[0].metric,
        "seeds": [c.seed for c in runs],
        "seeds_complete": sum(complete.get((c.variant, c.seed), False) for c in runs),
        "seeds_in_curve": [c.seed for c in in_curve],
        "frames_common": float(grid[-1]),
        "frames_budget": frames_budget,
        "curve": curve,
        "per_seed": per_seed,
        "final_frames": float(grid[-1]),
        "final_score_mean": float(mean[-1]),
        "final_score_iqm": interquartile_mean(values[:, -1]),
        "frames_to_target": None,
        "sample_efficiency_ratio": None,
        "frames_to_level": None,
        "separate_from_target_at": None,
        "final_train": _train_means(in_curve),
        "train_windows": _train_windows(in_curve, frames_budget, frames_per_step),
    }


def separate_from(curve: dict[str, list[float]], other: dict[str, list[float]]) -> list[float]:
    """The frames, of those both curves were evaluated at, where their 95% bands do not overlap: where the
    difference of the means is more than the spread over seeds (empty: indistinguishable at this many seeds)."""
    theirs = {f: (lo, hi) for f, lo, hi in zip(other["frames"], other["ci95_low"], other["ci95_high"], strict=True)}
    apart = []
    for frames, low, high in zip(curve["frames"], curve["ci95_low"], curve["ci95_high"], strict=True):
        if frames in theirs and (low > theirs[frames][1] or high < theirs[frames][0]):
            apart.append(frames)
    return apart


def _reach(curve: dict[str, list[float]], level: float) -> float | None:
    return frames_to_target(np.asarray(curve["frames"]), np.asarray(curve["mean"]), level)


def _task_summary(variants: dict[str, list[Curve]], complete: dict[tuple[str, int], bool], steps: dict[str, int],
                  variant_order: list[str], action_repeat: int, target_arm: str = TARGET_VARIANT,
                  level: float | None = None) -> dict[str, Any]:
    """One task's curves of one metric: each arm's summary (``variants``: by arm), the target arm's final score
    as the target, frames to it (of the mean curve and of each seed's), the ratios (of the mean curves, and of
    the target arm's mean-curve frames over each seed's: the spread over seeds), and the frames to a fixed
    ``level`` of the metric (for when the target arm ends near a random policy)."""
    order = {v: i for i, v in enumerate(variant_order)}
    ordered = sorted(variants.items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0]))
    summaries = {v: _variant_summary(sorted(runs, key=lambda c: c.seed), complete, steps.get(v, 0) * action_repeat,
                                     action_repeat) for v, runs in ordered}
    scratch = summaries.get(target_arm)
    target = None
    if scratch is not None:
        seeds = len(scratch["seeds_in_curve"])
        target = {"variant": target_arm, "score": scratch["final_score_mean"], "frames": scratch["final_frames"],
                  "seeds": seeds, "complete": scratch["seeds_complete"] == len(scratch["seeds"])}
        for arm, summary in summaries.items():
            summary["frames_to_target"] = _reach(summary["curve"], target["score"])
            for seed, curve in zip(summary["per_seed"], sorted(variants[arm], key=lambda c: c.seed), strict=True):
                seed["frames_to_target"] = frames_to_target(curve.frames, curve.scores, target["score"])
        base = scratch["frames_to_target"]
        for summary in summaries.values():
            own = summary["frames_to_target"]
            summary["sample_efficiency_ratio"] = _ratio(base, own)
            summary["sample_efficiency_ratio_per_seed"] = [_ratio(base, seed["frames_to_target"])
                                                           for seed in summary["per_seed"]]
            if min(len(summary["seeds_in_curve"]), seeds) >= MIN_SEEDS_TO_SEPARATE:
                summary["separate_from_target_at"] = separate_from(summary["curve"], scratch["curve"])
    if level is not None:
        for summary in summaries.values():
            summary["frames_to_level"] = _reach(summary["curve"], level)
    first = [s["frames_to_target"] == s["curve"]["frames"][0] for s in summaries.values()]
    return {
        "metric": next(iter(variants.values()))[0].metric,
        "target": target,
        "level": level,
        "target_trivial": bool(all(first)) if target is not None and len(summaries) > 1 else None,
        "variants": summaries,
    }


def _ratio(base: float | None, own: float | None) -> float | None:
    """The target arm's frames to target over an arm's; undefined where either is None or 0 (at frame 0)."""
    return base / own if base and own else None


def summarize_tasks(curves: list[Curve], statuses: list[dict[str, Any]], variant_order: list[str],
                    return_curves: Sequence[Curve] = (), target: str = TARGET_VARIANT,
                    levels: dict[str, float] | None = None) -> dict[str, dict[str, Any]]:
    """Per task: each variant's mean curve and final scores, the scratch target, frames to it and the ratios, of
    ``curves``' metric; where that is the success rate, the same of the return (``return_curves``) under
    ``"return"``, since a success rate that stays 0 for every variant says nothing about which learns faster.

    The curves are grouped by their ``variant`` field, which holds the arm (:func:`_load_curves`); ``target`` is the
    arm whose final mean score is the target; ``levels`` gives tasks a fixed level of their main metric.
    """
    levels = levels or {}
    returns = group_curves(return_curves)
    tasks: dict[str, dict[str, Any]] = {}
    for task, variants in group_curves(curves).items():
        complete = {(s.get("arm", s["variant"]), s["seed"]): s["complete"] for s in statuses if s["task"] == task}
        steps = {s.get("arm", s["variant"]): s["steps_target"] for s in statuses if s["task"] == task}
        any_run = next(iter(variants.values()))[0]
        action_repeat = int(Run(any_run.run_dir).config().get("action_repeat", 1))
        tasks[task] = {"action_repeat": action_repeat,
                       **_task_summary(variants, complete, steps, variant_order, action_repeat, target,
                                       levels.get(task))}
        if any_run.metric != "return" and task in returns:
            tasks[task]["return"] = _task_summary(returns[task], complete, steps, variant_order, action_repeat,
                                                  target)
    return tasks


def summary_line(report: dict[str, Any]) -> str:
    """One line: runs complete, what is left (steps, hours), and per task the target and each arm's frames to it
    (ratio)."""
    status = report["status"]
    parts = [f"sample_efficiency: {status['complete']}/{status['total']} runs complete "
             f"({report['budget']['steps']} steps, {report['budget']['size']})"]
    if status["mixed_commits"]:
        parts.append(f"mixed commits within {', '.join(status['mixed_commits'])} (report's commits)")
    left = left_line(status)
    if left:
        parts.append(left)
    for task, summary in report["tasks"].items():
        parts.append(_metric_line(task, summary))
        if "return" in summary:
            parts.append(_metric_line(task, summary["return"]))
    return " | ".join(parts)


def left_line(status: dict[str, Any]) -> str:
    """"left: N agent steps, ~H h at W at a time ..." of an unfinished study's ``status.remaining``; "" when
    nothing is left (or the report predates it)."""
    left = status.get("remaining")
    if not left or not left["steps"]:
        return ""
    hours = "pace not measured yet" if left["wall_hours"] is None else (
        f"~{left['wall_hours']:.3g} h at {left['workers']} at a time and the pace measured so far")
    return f"left: {left['steps']:,} agent steps, {hours}"


def _metric_line(task: str, summary: dict[str, Any]) -> str:
    target = summary["target"]
    if target is None:
        return f"{task}: no target run"
    items = []
    target_arm = target["variant"]
    for variant, v in summary["variants"].items():
        reach = "never" if v["frames_to_target"] is None else f"{v['frames_to_target']:.0f} frames"
        ratio = "" if v["sample_efficiency_ratio"] is None else f" (ratio {v['sample_efficiency_ratio']:.2f})"
        if variant != target_arm and v["separate_from_target_at"] == []:
            ratio += f", 95% bands overlap {target_arm}'s everywhere"
        if summary.get("level") is not None:
            at = v["frames_to_level"]
            ratio += f", {summary['level']:g} at {'never' if at is None else f'{at:.0f} frames'}"
        items.append(f"{variant} final {v['final_score_mean']:.3g}, target at {reach}{ratio}")
    trivial = " [trivial target]" if summary["target_trivial"] else ""
    return f"{task} {summary['metric']}: target {target['score']:.3g}{trivial}; " + "; ".join(items)
