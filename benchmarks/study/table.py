"""A study report as Markdown tables, for the README: per task and metric, each arm's seeds, final score with
its 95% band and interquartile mean, frames to the target and to the fixed level, the ratios (of the mean curves
and per seed), the training and representation diagnostics at the end, the mean curves with their bands, and the
logged training diagnostics over each fifth of the run.

Every figure comes from the report (:mod:`benchmarks.study.sample_efficiency` writes it), so none is typed by
hand. ``--into FILE`` writes the tables between the two marker lines of FILE that name the report (the README's
study section has them), atomically; without it they are printed::

    python -m benchmarks.study.table benchmarks/results/sample_efficiency_100k.json --into README.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from benchmarks.study.summary import left_line
from vmbrl3_sb3.common.io import atomic_write_bytes

#: Diagnostics shown (keys of each arm's ``final_train``) and their column heads.
DIAGNOSTICS = (("reward_loss", "reward loss"), ("kl", "KL"), ("actor_entropy", "actor entropy"),
               ("token_drift", "token drift"), ("task_agnostic_r2_pretrained", "task-agnostic R^2 start"),
               ("task_agnostic_r2", "task-agnostic R^2 end"), ("task_agnostic_reliance", "task-agnostic reliance"),
               ("upside_down_episodes", "episodes upside down"), ("return_upright_mean", "return upright"),
               ("near_object_episodes", "episodes near the object"), ("object_progress", "object's progress to goal"))


def _number(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


def _frames(value: float | None) -> str:
    return "never" if value is None else f"{value / 1000:g}k"


def _band(mean: float, low: float, high: float) -> str:
    return f"{_number(mean)} [{_number(low)}, {_number(high)}]"


def _ratio(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def arms_table(summary: dict[str, Any]) -> list[str]:
    """One row per arm of one task's summary of one metric; a diagnostic no arm of the task has (posture on
    Meta-world, reach on DMC, drift before any run was measured) gets no column."""
    level = summary.get("level")
    shown = [(key, head) for key, head in DIAGNOSTICS
             if any(v["final_train"].get(key) is not None for v in summary["variants"].values())]
    heads = ["arm", "seeds (complete)", "frames", "final mean [95% band]", "final IQM", "frames to target",
             "ratio (per seed)", *([f"frames to {level:g}"] if level is not None else []),
             *(head for _, head in shown)]
    rows = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for arm, v in summary["variants"].items():
        curve = v["curve"]
        per_seed = ", ".join(_ratio(r) for r in v["sample_efficiency_ratio_per_seed"] or [])
        cells = [f"`{arm}`", f"{len(v['seeds'])} ({v['seeds_complete']})", _frames(v["final_frames"]),
                 _band(v["final_score_mean"], curve["ci95_low"][-1], curve["ci95_high"][-1]),
                 _number(v["final_score_iqm"]), _frames(v["frames_to_target"]),
                 f"{_ratio(v['sample_efficiency_ratio'])} ({per_seed or '-'})",
                 *([_frames(v["frames_to_level"])] if level is not None else []),
                 *(_number(v["final_train"].get(key)) for key, _ in shown)]
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def curves_table(summary: dict[str, Any]) -> list[str]:
    """The mean curves: a row per evaluation frame, a column per arm (mean [95% band]; blank where unreached)."""
    arms = list(summary["variants"])
    by_arm = {arm: {f: (m, lo, hi) for f, m, lo, hi in zip(v["curve"]["frames"], v["curve"]["mean"],
                                                             v["curve"]["ci95_low"], v["curve"]["ci95_high"],
                                                             strict=True)}
              for arm, v in summary["variants"].items()}
    frames = sorted({f for points in by_arm.values() for f in points})
    rows = ["| frames | " + " | ".join(f"`{arm}`" for arm in arms) + " |", "|" + "---|" * (len(arms) + 1)]
    for f in frames:
        cells = [_band(*by_arm[a][f]) if f in by_arm[a] else "" for a in arms]
        rows.append(f"| {_frames(f)} | " + " | ".join(cells) + " |")
    return rows


#: Diagnostics over the run (keys of each arm's ``train_windows``) and their row heads.
WINDOW_DIAGNOSTICS = (("actor_entropy", "actor entropy"), ("kl", "KL"), ("reward_loss", "reward loss"))


def windows_table(summary: dict[str, Any]) -> list[str]:
    """How training went: a row per diagnostic and arm, a column per span of the frames budget (the mean of
    the values logged in it, over seeds); no rows when no arm has ``train_windows``."""
    windows = {arm: v["train_windows"] for arm, v in summary["variants"].items() if v.get("train_windows")}
    if not windows:
        return []
    edges = next(iter(windows.values()))["frames"]
    spans = [f"{_frames(a) if a else 0}-{_frames(b)}" for a, b in zip(edges[:-1], edges[1:], strict=True)]
    rows = ["| logged, mean over frames | arm | " + " | ".join(spans) + " |", "|" + "---|" * (len(spans) + 2)]
    for key, head in WINDOW_DIAGNOSTICS:
        for arm, w in windows.items():
            rows.append(f"| {head} | `{arm}` | " + " | ".join(_number(v) for v in w.get(key, [None] * len(spans)))
                        + " |")
    return rows


def report_tables(report: dict[str, Any]) -> str:
    """Every task's tables of a report, with a heading per task and metric."""
    status = report["status"]
    commits = "; ".join(f"{task} {', '.join(c[:7] for c in commits) or '-'}"
                        for task, commits in report.get("commits", {}).items())
    out = [f"{status['complete']} of {status['total']} runs complete ({report['budget']['steps']} agent steps each, "
           f"`{report['budget']['size']}`)" + (f"; commits: {commits}" if commits else "")
           + (f"; {left}" if (left := left_line(status)) else "")]
    moves = [f"`{run['run']}` at step {c['num_timesteps']} ({c['from']} to {c['to']}, "
             f"{c['frames_identical_fraction']:.1%} of the replay's frames identical, {c['episodes_diverged']} "
             "episodes re-simulated)" for run in report.get("runs", []) for c in run.get("carried") or []]
    if moves:
        out.append("")
        out.append("Carried to another machine (`vmbrl3 unpack`): " + "; ".join(moves))
    for task, summary in report["tasks"].items():
        parts = [(summary["metric"], summary)] + ([("return", summary["return"])] if "return" in summary else [])
        for i, (metric, part) in enumerate(parts):
            target = part["target"]
            told = "no target run" if target is None else (
                f"target: `{target['variant']}`'s final mean {_number(target['score'])} at "
                f"{_frames(target['frames'])} frames, {target['seeds']} seed{'s' * (target['seeds'] != 1)}"
                f"{'' if target['complete'] else ', unfinished'}")
            line = left_out(part)
            out += ["", f"**{task}, {metric}** ({told})", "", *arms_table(part), *(["", line] if line else []), "",
                    *curves_table(part)]
            windows = windows_table(part) if i == 0 else []  # the same runs' training under both metrics
            out += ["", *windows] if windows else []
    return "\n".join(out) + "\n"


def left_out(summary: dict[str, Any]) -> str | None:
    """The line naming the unfinished seeds outside their arm's figures (None: every seed is in them)."""
    seeds = [f"`{arm}` seed {s['seed']} at {_frames(s['frames'])} frames (latest {_number(s['final_score'])})"
             for arm, v in summary["variants"].items() for s in v["per_seed"]
             if s["seed"] not in v.get("seeds_in_curve", v["seeds"])]
    if not seeds:
        return None
    return ("An arm's figures are over its complete seeds while it has any; not yet in them: " + ", ".join(seeds)
            + ".")


def markers(report: str) -> tuple[str, str]:
    """The lines that enclose a report's tables in a Markdown file (HTML comments: not shown)."""
    return f"<!-- benchmarks.study.table {report} begin -->", f"<!-- benchmarks.study.table {report} end -->"


def replace_between(text: str, begin: str, end: str, body: str) -> str:
    """``text`` with the lines between the ``begin`` and ``end`` lines replaced by ``body``; a ValueError naming the
    missing marker lines when ``text`` lacks them."""
    lines = text.splitlines(keepends=True)
    try:
        first = next(i for i, line in enumerate(lines) if line.strip() == begin)
        last = next(i for i, line in enumerate(lines) if i > first and line.strip() == end)
    except StopIteration:
        raise ValueError(f"no lines {begin!r} and {end!r} (in that order) to write between: add them where the "
                         "tables go") from None
    return "".join([*lines[:first + 1], body, *lines[last:]])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report", type=Path, help="a study's JSON report")
    parser.add_argument("--into", type=Path, default=None, metavar="FILE",
                        help="write the tables between FILE's marker lines for this report (printed otherwise)")
    args = parser.parse_args(argv)
    try:
        report = json.loads(args.report.read_text())
        text = report_tables(report)
    except (OSError, ValueError, KeyError, TypeError) as err:
        print(f"{parser.prog}: error: {args.report} is not a readable study report ({type(err).__name__}: {err}); "
              "give the --out JSON of benchmarks.study.sample_efficiency", file=sys.stderr)
        return 2
    if args.into is None:
        sys.stdout.write(text)
        return 0
    begin, end = markers(args.report.as_posix())
    try:
        updated = replace_between(args.into.read_text(), begin, end, text)
    except (OSError, ValueError) as err:
        print(f"{parser.prog}: error: --into {args.into}: {err}", file=sys.stderr)
        return 2
    atomic_write_bytes(args.into, updated.encode())
    print(f"wrote {args.report}'s tables into {args.into}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
