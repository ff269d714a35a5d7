"""vmbrl3_sb3.agent.allocator: with it, a big tensor allocated again after a free reuses its pages (few page faults)."""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys

import pytest

PROBE = r"""
import json, resource
import torch
from vmbrl3_sb3.agent.allocator import keep_freed_memory
applied = keep_freed_memory()
x = torch.ones(16 * 2**20)  # 64 MB: over glibc's largest mmap threshold (32 MiB)
def step():  # like an update: big temporaries, freed at the end
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    ((x * 2.0).relu() + 1.0).sum()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"applied": applied, "faults": [step() for _ in range(20)]}))
"""

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc malloc only"
)


def probe(value: str) -> dict:
    env = {**os.environ, "VMBRL3_KEEP_FREED_MEMORY": value, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # a subprocess
def test_freed_big_tensors_are_reused_without_page_faults() -> None:
    kept, system = probe("1"), probe("0")
    assert kept["applied"] is True and system["applied"] is False
    # glibc's default: every 64 MB temporary is a fresh mmap, faulted in page by page at each step (~49k
    # faults). Kept: the heap grows for a few steps (a freed chunk is sometimes split by a small allocation)
    # and then serves every step from pages it has: at most one tensor's pages (16k) over the last 10 steps.
    assert statistics.median(system["faults"][10:]) > 40_000, system
    assert sum(kept["faults"][10:]) <= 16_400, kept


@pytest.mark.slow  # a subprocess
def test_agent_turns_it_on_on_the_cpu() -> None:
    code = (
        "import json\nfrom vmbrl3_sb3 import VMBRL3, allocator\nfrom tests.envs import DotEnv\n"
        "VMBRL3(DotEnv(), size='tiny', buffer_size=200, device='cpu')\n"
        "print(json.dumps(allocator._state))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert json.loads(out.stdout.strip().splitlines()[-1]) is True
