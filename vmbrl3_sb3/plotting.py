"""``vmbrl3 plot``: learning curves of train runs and a table of final scores.

Each run folder gives its ``evaluations.npz`` (SB3's format) and its ``config.yml`` (env, variant, seed,
action repeat). Curves show the return, or the success rate where the env reports one, against environment
frames (timesteps x action repeat): one panel per task, one line per variant, the mean over seeds with a 95%
bootstrap confidence band (NumPy, fixed seed). The table lists each task's final scores (the last
evaluation) and, per variant, the interquartile mean over every task and seed.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vmbrl3_sb3.io import atomic_write_bytes
from vmbrl3_sb3.training import read_config
from vmbrl3_sb3.world_model import VARIANTS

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
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    path = run_dir / "evaluations.npz"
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


def bootstrap_band(values: np.ndarray, level: float = 0.95, samples: int = 2000,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Percentile bootstrap interval of the mean over axis 0 (seeds) of ``values`` (S, X): low (X,), high (X,)."""
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(values), size=(samples, len(values)))
    means = values[picks].mean(1)
    tail = 100 * (1 - level) / 2
    return np.percentile(means, tail, axis=0), np.percentile(means, 100 - tail, axis=0)


def interquartile_mean(values: Sequence[float]) -> float:
    """Mean of the middle 50% of ``values`` (a 25% trimmed mean each side, as rliable's IQM)."""
    ordered = np.sort(np.asarray(values, dtype=np.float64))
    cut = int(math.floor(0.25 * len(ordered)))
    return float(ordered[cut : len(ordered) - cut].mean())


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


def figure(curves: list[Curve]) -> Figure:
    """The curves as a matplotlib ``Figure``: a panel of ``PANEL_INCHES`` at ``DPI`` per task, up to 3 a row."""
    from matplotlib.figure import Figure

    groups = group_curves(curves)
    order = {v: i for i, v in enumerate(VARIANTS)}
    names = sorted({c.variant for c in curves}, key=lambda v: (order.get(v, len(order)), v))
    colors = {variant: f"C{i}" for i, variant in enumerate(names)}  # one color per variant in every panel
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
            ax.plot(grid, values.mean(0), color=color, label=f"{variant} ({len(runs)} seed{'s' * (len(runs) > 1)})")
            ax.fill_between(grid, low, high, color=color, alpha=0.25, linewidth=0)
        ax.set_title(env)
        ax.set_xlabel("environment frames")
        ax.set_ylabel(" / ".join(sorted(metrics)))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    for ax in axes[len(groups) :]:
        ax.set_visible(False)
    return fig


def score_table(curves: list[Curve]) -> str:
    """Markdown: final score per task and variant (mean +- std over seeds), then the IQM per variant."""
    lines = ["| task | variant | metric | seeds | final score (mean ± std) |", "| --- | --- | --- | --- | --- |"]
    for env, variants in sorted(group_curves(curves).items()):
        for variant, runs in sorted(variants.items()):
            finals = np.array([c.final for c in runs])
            metrics = "/".join(sorted({c.metric for c in runs}))
            lines.append(f"| {env} | {variant} | {metrics} | {len(runs)} | {finals.mean():.3f} ± {finals.std():.3f} |")
    by_variant: dict[str, list[float]] = {}
    for curve in curves:
        by_variant.setdefault(curve.variant, []).append(curve.final)
    for variant, finals in sorted(by_variant.items()):
        lines.append(f"| **all tasks: interquartile mean** | {variant} | | {len(finals)} runs "
                     f"| {interquartile_mean(finals):.3f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def plot_runs(run_dirs: Sequence[str | Path], out: str | Path, table: bool = False) -> dict[str, Path]:
    """``vmbrl3 plot``: write the curves PNG (and with ``table`` a markdown table beside it); returns the paths."""
    if not run_dirs:
        raise ValueError("vmbrl3 plot needs at least one run folder")
    curves = [load_curve(d) for d in run_dirs]
    out = Path(out)
    buffer = io.BytesIO()
    figure(curves).savefig(buffer, format="png", dpi=DPI)
    written = {"png": atomic_write_bytes(out, buffer.getvalue())}
    print(f"curves of {len(curves)} run(s): {out}")
    if table:
        text = score_table(curves)
        written["md"] = atomic_write_bytes(out.with_suffix(".md"), text.encode())
        print(text, end="")
        print(f"table: {written['md']}")
    return written


__all__ = ["Curve", "bootstrap_band", "figure", "interquartile_mean", "load_curve", "plot_runs", "score_table"]
