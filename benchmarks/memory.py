"""Memory of a process tree over time: RSS samples (psutil, ``VmHWM``) and the slopes fitted to them (MiB/h),
per run and pooled over the segments between restarts. The soak (:mod:`benchmarks.soak`) reports them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import psutil

# ------------------------------------------------------------------------------------------ samples


def rss_bytes(process: psutil.Process | None = None) -> int:
    """Resident bytes of ``process`` (default: this one); 0 when it is gone."""
    try:
        return (process or psutil.Process()).memory_info().rss
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return 0


def _peak_rss(pid: int) -> int:
    """High-water mark of ``pid``'s resident memory (bytes, ``VmHWM``: psutil has no peak RSS); 0 if unknown."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def tree_memory(pid: int) -> dict[str, Any] | None:
    """RSS of ``pid`` and of all its descendants (MiB), its own RSS and high-water mark; None when it is gone."""
    try:
        main = psutil.Process(pid)
        children = main.children(recursive=True)
    except psutil.NoSuchProcess:
        return None
    rss = rss_bytes(main)
    if rss < 10 * 2**20:  # gone, a zombie, or not yet exec'd (the interpreter alone is more)
        return None
    total = rss + sum(rss_bytes(c) for c in children)
    return {"rss_mib": round(total / 2**20, 2), "rss_main_mib": round(rss / 2**20, 2),
            "hwm_main_mib": round(_peak_rss(pid) / 2**20, 2), "n_processes": 1 + len(children)}


# ------------------------------------------------------------------------------------------ statistics


def slope_mib_per_h(samples: list[dict[str, Any]]) -> float | None:
    """Least-squares slope of RSS (MiB) over time (hours); None with fewer than 3 samples."""
    if len(samples) < 3:
        return None
    t = np.array([s["t_s"] for s in samples]) / 3600
    y = np.array([s["rss_mib"] for s in samples])
    if np.ptp(t) == 0:
        return None
    return float(np.polyfit(t, y, 1)[0])


def pooled_slope(groups: list[list[dict[str, Any]]], key: str = "rss_mib") -> tuple[float | None, float | None]:
    """The slope (MiB/h) shared by all groups, each with its own intercept, and its standard error.

    Least squares on per-group demeaned data (groups of fewer than 3 points are left out).
    """
    ts, ys = [], []
    for group in groups:
        if len(group) < 3:
            continue
        t = np.array([s["t_s"] for s in group]) / 3600
        y = np.array([s[key] for s in group], dtype=float)
        ts.append(t - t.mean())
        ys.append(y - y.mean())
    if not ts:
        return None, None
    t, y = np.concatenate(ts), np.concatenate(ys)
    den = float(t @ t)
    if den <= 0:
        return None, None
    slope = float(t @ y) / den
    dof = len(t) - len(ts) - 1
    se = float(np.sqrt(float(((y - slope * t) ** 2).sum()) / dof / den)) if dof > 0 else None
    return slope, se


def minute_extremes(group: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per whole minute of wall time: the lowest and the highest RSS sample (the RSS between updates, their peaks)."""
    buckets: dict[int, list[dict[str, Any]]] = {}
    for s in group:
        buckets.setdefault(int(s["t_s"] // 60), []).append(s)
    return [{"t_s": float(np.mean([s["t_s"] for s in b])), "rss_min": min(s["rss_mib"] for s in b),
             "rss_max": max(s["rss_mib"] for s in b)} for b in buckets.values() if len(b) >= 2]
