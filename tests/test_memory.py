"""benchmarks/memory.py: the soak's RSS samples and the slopes fitted to them."""

import os
import subprocess
import sys

import pytest

from benchmarks.memory import minute_extremes, pooled_slope, slope_mib_per_h, tree_memory


def _samples(slope_per_h: float, start: float, t0: float = 0.0, n: int = 10, jitter: float = 0.0) -> list[dict]:
    return [{"t_s": t0 + 360.0 * k, "rss_mib": start + slope_per_h * (t0 + 360.0 * k) / 3600
             + (jitter if k % 2 else -jitter)} for k in range(n)]


def test_the_pooled_slope_is_within_segments_whatever_each_restart_reloads():
    # three segments growing 12 MiB/h, each restarting from its own level (a resume reloads the process)
    groups = [_samples(12.0, 900.0), _samples(12.0, 500.0, t0=4000.0), _samples(12.0, 1300.0, t0=8000.0, n=2)]
    slope, se = pooled_slope(groups)
    assert slope == pytest.approx(12.0) and se == pytest.approx(0.0, abs=1e-9)
    assert slope_mib_per_h(groups[0] + groups[1]) < 0  # one line through the restarts would say it shrinks
    noisy, noisy_se = pooled_slope([_samples(12.0, 900.0, jitter=5.0), _samples(12.0, 500.0, t0=4000.0, jitter=5.0)])
    assert noisy_se > 0 and abs(noisy - 12.0) < 4 * noisy_se
    assert pooled_slope([groups[2]]) == (None, None)  # fewer than 3 samples: no slope
    assert slope_mib_per_h(groups[2]) is None


def test_minute_extremes_are_the_low_and_high_sample_of_each_minute():
    samples = [{"t_s": t, "rss_mib": r} for t, r in [(1, 100), (20, 180), (50, 120), (61, 130), (70, 90), (130, 1)]]
    assert minute_extremes(samples) == [{"t_s": pytest.approx(71 / 3), "rss_min": 100, "rss_max": 180},
                                        {"t_s": 65.5, "rss_min": 90, "rss_max": 130}]  # a lone sample is left out


def test_tree_memory_counts_the_children_and_a_gone_process_is_none():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        memory = tree_memory(os.getpid())
        assert memory is not None and memory["n_processes"] >= 2
        assert memory["rss_mib"] > memory["rss_main_mib"] >= 10 and memory["hwm_main_mib"] >= memory["rss_main_mib"]
    finally:
        child.kill()
        child.wait()
    assert tree_memory(child.pid) is None
