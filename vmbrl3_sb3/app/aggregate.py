"""Aggregates over seeds and tasks with rliable (Agarwal et al. 2021): stratified bootstrap confidence intervals,
the interquartile mean (IQM) and performance profiles.

Scores are arranged as rliable wants them: (runs, tasks[, points]). With one task, the stratified bootstrap is
the plain bootstrap over seeds. Every interval is a percentile interval with a fixed seed, so plots and JSON
are reproducible.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["BAND_LABEL", "bootstrap_band", "interquartile_mean", "iqm_with_ci", "performance_profile"]

LEVEL = 0.95
SAMPLES = 2000
BAND_LABEL = "shaded: 95% bootstrap CI of the mean over seeds"


def _library() -> tuple[Any, Any]:
    from rliable import library, metrics

    return library, metrics


def _interval(scores: np.ndarray, func: Callable[[np.ndarray], np.ndarray], level: float, samples: int,
              seed: int) -> tuple[np.ndarray, np.ndarray]:
    library, _ = _library()
    with warnings.catch_warnings():  # rliable hands arch a RandomState, which arch >= 7 calls deprecated
        warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
        points, intervals = library.get_interval_estimates({"x": scores}, func, reps=samples,
                                                           confidence_interval_size=level,
                                                           random_state=np.random.RandomState(seed))
    return points["x"], intervals["x"]


def bootstrap_band(values: np.ndarray, level: float = LEVEL, samples: int = SAMPLES,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Percentile bootstrap interval (rliable, over seeds) of the mean over axis 0 of ``values`` (S, X):
    low (X,), high (X,)."""
    values = np.asarray(values, dtype=np.float64)
    _, ci = _interval(values[:, None, :], lambda s: s.mean(axis=0)[0], level, samples, seed)
    return ci[0], ci[1]


def interquartile_mean(values: Sequence[float] | np.ndarray) -> float:
    """rliable's IQM: the mean of the middle 50% of every score given (a 25% trimmed mean each side)."""
    _, metrics = _library()
    return float(metrics.aggregate_iqm(np.asarray(values, dtype=np.float64)))


def iqm_with_ci(scores: np.ndarray, level: float = LEVEL, samples: int = SAMPLES,
                seed: int = 0) -> tuple[float, float, float]:
    """IQM of ``scores`` (runs, tasks) and its stratified bootstrap interval (runs resampled within each task)."""
    _, metrics = _library()
    point, ci = _interval(np.asarray(scores, dtype=np.float64), lambda s: np.array([metrics.aggregate_iqm(s)]),
                          level, samples, seed)
    return float(point[0]), float(ci[0, 0]), float(ci[1, 0])


def performance_profile(scores: Mapping[str, np.ndarray], taus: np.ndarray, level: float = LEVEL,
                        samples: int = SAMPLES, seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """rliable's score distributions: per name, the fraction of runs (runs, tasks) scoring above each tau
    (len(taus),) and its stratified bootstrap interval (2, len(taus))."""
    library, _ = _library()
    taus = np.asarray(taus, dtype=np.float64)
    return {name: _interval(np.asarray(s, dtype=np.float64), lambda x: library.score_distributions(x, taus), level,
                            samples, seed) for name, s in scores.items()}
