"""Importing vmbrl3_sb3 turns on PyTorch's transparent-huge-page allocation (unless the user set it)."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROBE = """
import os, vmbrl3_sb3, torch
x = torch.ones(16, 1024, 1024)  # 64 MiB
rollup = open("/proc/self/smaps_rollup").read().splitlines()
huge = int(next(line for line in rollup if line.startswith("AnonHugePages")).split()[1])
print(os.environ["THP_MEM_ALLOC_ENABLE"], huge)
"""


@pytest.mark.skipif(not Path("/sys/kernel/mm/transparent_hugepage/enabled").is_file(), reason="no THP")
@pytest.mark.parametrize("given, flag", [(None, "1"), ("0", "0")])
def test_huge_pages_back_large_tensors_unless_turned_off(given, flag):
    mode = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), **({"THP_MEM_ALLOC_ENABLE": given} if given else {})}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    seen, huge_kib = out.stdout.split()
    assert seen == flag
    if "[madvise]" in mode:  # (with [always] the kernel backs both, with [never] neither)
        assert (int(huge_kib) >= 32 * 1024) == (flag == "1")
