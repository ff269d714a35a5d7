"""The arms ranked across tasks by a rule fixed before the results are in: a screen's decision, computed by the
report rather than by hand.

The rule (``--rank-last K``, default 2), among the arms that ran on every task: per task, an arm's score is its mean
curve (mean over the seeds in it: its complete seeds while it has any, as the report's) averaged over the last K
evaluations that every arm's curve reached, of the task's main metric; where every arm scores 0 on it (a success
rate no arm reached), of the return instead. Within a task the arms are ranked by score, 1 the best, tied arms
sharing the mean of their places. The rank sums over the tasks order the arms, the lowest first; a tie goes to the
arm ranked better on the first task of ``--tasks``, then the next. The ranking is final (``complete``) only when
every planned run is complete; before that it is provisional and says so.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

DEFAULT_LAST = 2
RULE = ("among the arms that ran on every task: per task, each arm's mean curve over seeds averaged over the "
        "last {last} evaluations that every arm's curve reached, of the task's main metric (of the return "
        "where every arm scores 0 on it); ranks within a task (1 best, ties share the mean place); arms ordered by "
        "the sum of their ranks, lowest first, a tie going to the better rank on the first task, then the next")


def late_score(curve: dict[str, list[float]], frames: Sequence[float]) -> float:
    """The mean of a curve's ``mean`` over the evaluations at ``frames``."""
    at = dict(zip(curve["frames"], curve["mean"], strict=True))
    return float(np.mean([at[f] for f in frames]))


def last_common_frames(curves: Sequence[dict[str, list[float]]], last: int) -> list[float]:
    """The last ``last`` evaluation frames that every curve has (all arms are scored at the same frames, so a
    provisional ranking does not set one arm's late evaluations against another's early ones)."""
    common = set.intersection(*(set(c["frames"]) for c in curves))
    return [float(f) for f in sorted(common)[-last:]]


def places(scores: dict[str, float]) -> dict[str, float]:
    """Ranks of ``scores``, 1 the highest; tied scores share the mean of the places they take."""
    ordered = sorted(scores.values(), reverse=True)
    return {arm: float(np.mean([i + 1 for i, s in enumerate(ordered) if s == score])) for arm, score in scores.items()}


def _scores(section: dict[str, Any], arms: set[str], last: int) -> tuple[list[float], dict[str, float]]:
    curves = {arm: v["curve"] for arm, v in section["variants"].items() if arm in arms}
    frames = last_common_frames(list(curves.values()), last)
    return frames, {arm: late_score(curve, frames) for arm, curve in curves.items()}


def _task_ranking(summary: dict[str, Any], arms: set[str], last: int) -> dict[str, Any]:
    section, metric = summary, summary["metric"]
    frames, scores = _scores(section, arms, last)
    if all(s == 0 for s in scores.values()) and "return" in summary:
        section, metric = summary["return"], "return"
        frames, scores = _scores(section, arms, last)
    ranked = [v for arm, v in section["variants"].items() if arm in arms]
    complete = all(v["seeds_complete"] == len(v["seeds"]) and v["frames_common"] >= v["frames_budget"] for v in ranked)
    seeds = {arm: len(v["seeds_in_curve"]) for arm, v in section["variants"].items() if arm in arms}  # scored
    return {"metric": metric, "frames": frames, "seeds": seeds, "scores": scores, "ranks": places(scores),
            "complete": complete}


def rank_arms(tasks: dict[str, dict[str, Any]], task_order: Sequence[str], planned_complete: bool,
              last: int = DEFAULT_LAST, target: str | None = None) -> dict[str, Any] | None:
    """The arms ranked over ``tasks`` (the report's per-task summaries) by :data:`RULE`.

    Only the arms that ran on every task are ranked (an arm of ``--arm-tasks`` is listed in ``not_ranked`` with
    the tasks it ran on), so that each task's ranks are among the same arms.

    :param task_order: the study's ``--tasks``: the order of the tie-break.
    :param planned_complete: whether every planned run is complete (else the ranking is provisional).
    :param target: the target arm, named beside the winner.
    :return: None when fewer than two arms ran on every task, else the rule, each task's frames, scores and
        ranks, the rank sums, the order (best first), the winner and whether the ranking is final.
    """
    order = [t for t in task_order if t in tasks] + sorted(t for t in tasks if t not in task_order)
    arms = set.intersection(*(set(tasks[t]["variants"]) for t in order)) if order else set()
    if len(arms) < 2:
        return None
    per_task = {t: _task_ranking(tasks[t], arms, last) for t in order}
    sums = {arm: float(sum(r["ranks"][arm] for r in per_task.values())) for arm in sorted(arms)}
    best_first = sorted(sums, key=lambda arm: (sums[arm], *(r["ranks"][arm] for r in per_task.values()), arm))
    others = sorted({arm for t in order for arm in tasks[t]["variants"]} - arms)
    return {
        "rule": RULE.format(last=last),
        "last_evaluations": last,
        "complete": planned_complete and all(r["complete"] for r in per_task.values()),
        "tasks": per_task,
        "rank_sum": sums,
        "order": best_first,
        "winner": best_first[0],
        "target": target,
        "not_ranked": {arm: [t for t in order if arm in tasks[t]["variants"]] for arm in others},
    }


def ranking_line(ranking: dict[str, Any]) -> str:
    """One line: the order with each arm's rank sum, and whether it is final."""
    state = "final" if ranking["complete"] else "provisional: runs incomplete"
    arms = ", ".join(f"{arm} {ranking['rank_sum'][arm]:g}" for arm in ranking["order"])
    return f"ranking by rank sum over the last {ranking['last_evaluations']} evaluations ({state}): {arms}"
