"""The README's Python blocks run as written, with shorter step counts, in a fresh interpreter.

A block that needs what a test machine may lack (a hub, a GPU), or that another test runs with checks of its
own, is marked in the README by an HTML comment holding ``readme-test: skip (the reason)`` on the line just above
it; every other block runs, in order, in one process.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # the README's blocks, in a fresh interpreter
README = Path(__file__).resolve().parent.parent / "README.md"
SKIP = re.compile(r"<!--.*readme-test: skip \((.+)\) -->\s*$")
#: What the test shortens, each to be found in the README (a README that changed fails here, not slowly).
SHORTER = {
    "total_timesteps=100_000": "total_timesteps=120",
    'VMBRL3("DMC-cheetah-run", seed=0)': 'VMBRL3("DMC-cheetah-run", seed=0, size="tiny", learning_starts=100, '
    "batch_size=4, batch_length=16, pretrain_gradient_steps=2, mae_batch_size=32, buffer_size=2000, "
    "encoder_warmup_steps=5, encoder_lr_warmup=2)",
}


def python_blocks(text: str) -> list[tuple[str, str | None]]:
    """The README's ```python blocks in order, each with the reason it is skipped (None: it runs)."""
    blocks, lines = [], text.splitlines()
    for i, line in enumerate(lines):
        if line.strip() == "```python":
            end = lines.index("```", i + 1)
            marker = SKIP.search(lines[i - 1]) if i else None
            blocks.append(("\n".join(lines[i + 1 : end]), marker.group(1) if marker else None))
    return blocks


def test_finds_blocks_and_skip_markers():
    text = ("x\n```python\na = 1\n```\n<!-- readme-test: skip (needs a GPU) -->\n```python\nb\n```\n"
            "<!-- example: e; readme-test: skip (run by t.py, with its checks) -->\n```python\nc\n```\n")
    assert python_blocks(text) == [("a = 1", None), ("b", "needs a GPU"), ("c", "run by t.py, with its checks")]


def test_the_readme_python_blocks_run(tmp_path):
    blocks = [code for code, skip in python_blocks(README.read_text()) if skip is None]
    assert blocks, "the README has no Python block to run"
    program = "\n\n".join(blocks)
    for long, short in SHORTER.items():
        assert long in program, f"the README no longer has {long!r}: update SHORTER in {__file__}"
        program = program.replace(long, short)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-c", program], cwd=tmp_path, env=env, capture_output=True, text=True,
                            timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
