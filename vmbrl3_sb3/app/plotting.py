"""``vmbrl3 plot``: learning curves of train runs and a table of final scores.

Each run folder gives its ``evaluations.npz`` (SB3's format) and its ``config.yml`` (env, variant, seed,
action repeat). Curves show the return, or the success rate where the env reports one, against environment
frames (timesteps x action repeat): one panel per task, one line per variant, the mean over seeds with its 95%
bootstrap confidence band (rliable, fixed seed; the legend says so). The table lists each task's final scores
(the last evaluation) and, per variant, rliable's interquartile mean over every task and seed with its 95%
stratified bootstrap interval; ``profile`` adds rliable's performance profile of the final scores. A folder
that is not a run folder itself (``--log-dir``'s) stands for the run folders inside it. The figure's format
follows the suffix of ``--out`` (``.png``, ``.pdf``, ``.svg``, ...).
"""

from __future__ import annotations

import io
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vmbrl3_sb3.app.aggregate import BAND_LABEL, bootstrap_band, interquartile_mean, iqm_with_ci, performance_profile
from vmbrl3_sb3.app.run import Run
from vmbrl3_sb3.app.run_folder import CONFIG
from vmbrl3_sb3.common.io import atomic_write_bytes
from vmbrl3_sb3.common.presets import VARIANTS

if TYPE_CHECKING:
    from matplotlib.figure import Figure

PANEL_INCHES = (6.0, 4.0)
DPI = 100
MAX_COLUMNS = 3


@dataclass
class Curve:
    """One run's evaluations: frames (E,) and the score of each evaluation (E,), mean over its episodes."""

    run_dir: Path
    env: str
    variant: str
    seed: int
    frames: np.ndarray
    scores: np.ndarray
    metric: str

    @property
    def final(self) -> float:
        """The last evaluation's score."""
        return float(self.scores[-1])


def load_curve(run_dir: str | Path, metric: str | None = None) -> Curve:
    """The curve of a ``vmbrl3 train`` run folder: its success rate where the env reports successes (Meta-world),
    else its return; ``metric="return"`` or ``"success rate"`` picks one."""
    run = Run(Path(run_dir))
    config, path, run_dir = run.config(), run.evaluations, run.path
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} has no evaluations.npz yet (it is written at each --eval-freq)")
    if metric not in (None, "return", "success rate"):
        raise ValueError(f"metric must be None, 'return' or 'success rate', got {metric!r}")
    with np.load(path) as data:
        timesteps = np.asarray(data["timesteps"], dtype=np.float64)
        has_successes = "successes" in data.files and len(data["successes"])
        if metric == "success rate" and not has_successes:
            raise KeyError(f"{path} holds no successes (the env reports none); use metric='return'")
        if metric != "return" and has_successes:
            scores, metric = np.asarray(data["successes"], dtype=np.float64).mean(1), "success rate"
        else:
            scores, metric = np.asarray(data["results"], dtype=np.float64).mean(1), "return"
    if not len(timesteps):
        raise ValueError(f"{path} holds no evaluation")
    frames = timesteps * int(config.get("action_repeat", 1))
    return Curve(run_dir, str(config["env"]), str(config["variant"]), int(config["seed"]), frames, scores, metric)


def on_common_grid(curves: list[Curve]) -> tuple[np.ndarray, np.ndarray]:
    """Frames of the sparsest run, within every run's range, and each run's scores there (S, X)."""
    end = min(c.frames[-1] for c in curves)
    grid = min(curves, key=lambda c: len(c.frames)).frames
    grid = grid[grid <= end]
    return grid, np.stack([np.interp(grid, c.frames, c.scores) for c in curves])


def group_curves(curves: Sequence[Curve]) -> dict[str, dict[str, list[Curve]]]:
    """{env: {variant: [curves]}}, in the order the curves come."""
    groups: dict[str, dict[str, list[Curve]]] = {}
    for curve in curves:
        groups.setdefault(curve.env, {}).setdefault(curve.variant, []).append(curve)
    return groups


def _variant_colors(curves: Sequence[Curve]) -> tuple[list[str], dict[str, str]]:
    """The variants in :data:`VARIANTS` order and one color each, the same in every panel and figure."""
    order = {v: i for i, v in enumerate(VARIANTS)}
    names = sorted({c.variant for c in curves}, key=lambda v: (order.get(v, len(order)), v))
    return names, {variant: f"C{i}" for i, variant in enumerate(names)}


def figure(curves: list[Curve]) -> Figure:
    """The curves as a matplotlib ``Figure``: a panel of ``PANEL_INCHES`` at ``DPI`` per task, up to 3 a row."""
    from matplotlib.figure import Figure

    groups = group_curves(curves)
    names, colors = _variant_colors(curves)
    columns = min(MAX_COLUMNS, len(groups))
    rows = math.ceil(len(groups) / columns)
    fig = Figure(figsize=(PANEL_INCHES[0] * columns, PANEL_INCHES[1] * rows), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, columns, squeeze=False).ravel()
    for ax, (env, variants) in zip(axes, groups.items(), strict=False):
        metrics = {c.metric for runs in variants.values() for c in runs}
        for variant, runs in sorted(variants.items(), key=lambda item: names.index(item[0])):
            grid, values = on_common_grid(runs)
            low, high = bootstrap_band(values)
            color = colors[variant]
            ax.plot(grid, values.mean(0), color=color,
                    label=f"{variant} (mean of {len(runs)} seed{'s' * (len(runs) > 1)})")
            ax.fill_between(grid, low, high, color=color, alpha=0.25, linewidth=0)
        ax.fill_between([], [], color="0.6", alpha=0.4, linewidth=0, label=BAND_LABEL)
        ax.set_title(env)
        ax.set_xlabel("environment frames")
        ax.set_ylabel(" / ".join(sorted(metrics)))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    for ax in axes[len(groups) :]:
        ax.set_visible(False)
    return fig


def final_scores(curves: Sequence[Curve]) -> dict[str, np.ndarray]:
    """Per variant, the final scores as rliable's (runs, tasks) matrix; tasks with more seeds than the fewest
    keep their first ones (the stratified bootstrap needs as many runs in every task)."""
    by_variant: dict[str, dict[str, list[float]]] = {}
    for curve in curves:
        by_variant.setdefault(curve.variant, {}).setdefault(curve.env, []).append(curve.final)
    matrices = {}
    for variant, tasks in sorted(by_variant.items()):
        runs = min(len(v) for v in tasks.values())
        matrices[variant] = np.array([finals[:runs] for _, finals in sorted(tasks.items())]).T
    return matrices


def score_table(curves: list[Curve]) -> str:
    """Markdown: final score per task and variant (mean +- std over seeds), then per variant rliable's IQM over
    every task and seed with its 95% stratified bootstrap interval (scores are raw, not normalised per task)."""
    lines = ["| task | variant | metric | seeds | final score (mean ± std) |", "| --- | --- | --- | --- | --- |"]
    for env, variants in sorted(group_curves(curves).items()):
        for variant, runs in sorted(variants.items()):
            finals = np.array([c.final for c in runs])
            metrics = "/".join(sorted({c.metric for c in runs}))
            lines.append(f"| {env} | {variant} | {metrics} | {len(runs)} | {finals.mean():.3f} ± {finals.std():.3f} |")
    for variant, scores in final_scores(curves).items():
        iqm, low, high = iqm_with_ci(scores)
        lines.append(f"| **all tasks: interquartile mean [95% CI]** | {variant} | | {scores.size} runs "
                     f"({scores.shape[1]} task{'s' * (scores.shape[1] > 1)}) | {iqm:.3f} [{low:.3f}, {high:.3f}] |")
    return "\n".join(lines) + "\n"


def profile_figure(curves: list[Curve]) -> Figure:
    """rliable's performance profile of the final scores: per variant, the fraction of runs scoring above tau,
    with its 95% stratified bootstrap band."""
    from matplotlib.figure import Figure

    scores = final_scores(curves)
    every = np.concatenate([s.ravel() for s in scores.values()])
    taus = np.linspace(every.min(), every.max(), 101) if every.max() > every.min() else every[:1] + [-1.0, 0, 1.0]
    fig = Figure(figsize=PANEL_INCHES, dpi=DPI, layout="constrained")
    ax = fig.subplots()
    names, colors = _variant_colors(curves)
    profiles = performance_profile(scores, taus)
    for variant in names:
        profile, ci = profiles[variant]
        ax.plot(taus, profile, color=colors[variant], label=f"{variant} ({scores[variant].size} runs)")
        ax.fill_between(taus, ci[0], ci[1], color=colors[variant], alpha=0.25, linewidth=0)
    ax.fill_between([], [], color="0.6", alpha=0.4, linewidth=0, label="shaded: 95% stratified bootstrap CI")
    metrics = " / ".join(sorted({c.metric for c in curves}))
    ax.set_title("performance profile of the final scores")
    ax.set_xlabel(f"final {metrics} τ (raw: tasks are not normalised)")
    ax.set_ylabel("fraction of runs with score > τ")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return fig


def find_runs(paths: Sequence[str | Path]) -> list[Path]:
    """Run folders: each path that is one (holds ``config.yml``), else the run folders with evaluations found
    inside it (the folder ``--log-dir`` fills), in name order."""
    runs: list[Path] = []
    for path in map(Path, paths):
        if Run(path).exists() or not path.is_dir():
            runs.append(path)
            continue
        inside = sorted(c.parent for c in path.rglob(CONFIG) if "checkpoints" not in c.relative_to(path).parts)
        found = [run for run in inside if Run(run).evaluations.is_file()]
        if len(found) < len(inside):
            skipped = ", ".join(str(r) for r in inside if r not in found)
            print(f"vmbrl3 plot: skipped run folders without evaluations.npz yet: {skipped}", file=sys.stderr)
        if not found:
            raise FileNotFoundError(f"{path} is not a vmbrl3 train run folder (no {CONFIG} in it) and holds none "
                                    "with evaluations; give run folders or the --log-dir of vmbrl3 train")
        runs.extend(found)
    return runs


def save_figure(fig: Figure, out: str | Path) -> Path:
    """Write ``fig`` at its own dpi atomically to ``out``, in the format of its suffix (png, pdf, svg, ...); a
    suffix matplotlib does not write is a ValueError that lists those it does. Returns the path."""
    out = Path(out)
    kind = out.suffix.lower().lstrip(".")
    supported = fig.canvas.get_supported_filetypes()
    if kind not in supported:
        raise ValueError(f"--out {out}: {kind or 'no suffix'} is not an image format matplotlib writes; "
                         f"end it in one of {', '.join('.' + k for k in sorted(supported))}")
    buffer = io.BytesIO()
    fig.savefig(buffer, format=kind, dpi="figure")  # its own dpi, whatever matplotlibrc says of savefig.dpi
    return atomic_write_bytes(out, buffer.getvalue())


def plot_runs(run_dirs: Sequence[str | Path], out: str | Path, table: bool = False,
              profile: bool = False) -> dict[str, Path]:
    """``vmbrl3 plot``: write the curves (format from ``out``'s suffix), with ``table`` a markdown table beside it
    (``OUT.md``), with ``profile`` the performance profile (``OUT_profile.SUFFIX``); returns the paths."""
    if not run_dirs:
        raise ValueError("vmbrl3 plot needs at least one run folder")
    out = Path(out)
    curves = [load_curve(d) for d in find_runs(run_dirs)]
    written = {"curves": save_figure(figure(curves), out)}
    print(f"curves of {len(curves)} run(s): {out}")
    if profile:
        path = out.with_name(f"{out.stem}_profile{out.suffix}")
        written["profile"] = save_figure(profile_figure(curves), path)
        print(f"performance profile: {path}")
    if table:
        text = score_table(curves)
        written["md"] = atomic_write_bytes(out.with_suffix(".md"), text.encode())
        print(text, end="")
        print(f"table: {written['md']}")
    return written


__all__ = ["Curve", "bootstrap_band", "figure", "final_scores", "find_runs", "interquartile_mean", "load_curve",
           "plot_runs", "profile_figure", "score_table"]
