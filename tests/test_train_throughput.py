"""benchmarks/train_throughput.py --compare: two codes timed in their own processes, their results compared."""

import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from benchmarks import train_throughput

pytestmark = pytest.mark.slow  # a benchmark: fresh processes that build agents

ROOT = Path(__file__).resolve().parent.parent


def _worktrees() -> str:
    return subprocess.run(["git", "worktree", "list"], cwd=ROOT, capture_output=True, text=True, check=True).stdout


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs the git checkout")
def test_compare_times_both_codes_and_finds_the_same_results(tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    try:
        result = train_throughput.code_compare("HEAD", "tiny", reps=1, rounds=1)
    finally:
        for line in _worktrees().splitlines():
            if line.startswith(str(tmp_path)):
                subprocess.run(["git", "worktree", "remove", "--force", line.split()[0]], cwd=ROOT, check=True)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    assert result["baseline_commit"] == head
    assert set(result["seconds_per_update"]) == {"baseline", "current"}
    assert all(s > 0 for s in result["seconds_per_update"].values()) and result["speedup"] > 0
    same = result["same_results"]  # the working tree's math is HEAD's in this checkout
    assert same["met"] and same["weights_max_relative_diff"] <= 1e-6 and same["weights_of_another_shape"] == 0, same
    assert str(tmp_path) not in _worktrees()


def test_relative_differences():
    assert train_throughput._relative(1.0, 1.0) == 0.0
    assert train_throughput._relative(1.1, 1.0) == pytest.approx(0.1 / 1.1)
    old = torch.ones(4)
    assert train_throughput._relative_norm(old * 1.5, old) == pytest.approx(0.5)
