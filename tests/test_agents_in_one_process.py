"""benchmarks/agents_in_one_process.py: agents made in turn in one process stay fast and small."""

import json
import platform

import pytest

from benchmarks import agents_in_one_process


@pytest.mark.slow  # a subprocess
@pytest.mark.skipif(platform.system() != "Linux", reason="reads /proc/self/statm")
def test_agents_made_in_turn_keep_the_rss_of_the_first(tmp_path):
    out = tmp_path / "agents.json"
    agents_in_one_process.main(["--agents", "3", "--written", "100", "--out", str(out)])
    report = json.loads(out.read_text())
    rows = report["per_agent"]["lazy_zeros"]
    assert len(rows) == 3 and rows[0]["buffer_gib"] > 10  # the default buffer, far above what stays resident
    assert rows[-1]["rss_gib"] < rows[0]["rss_gib"] + 0.2 and report["final_rss_gib"]["lazy_zeros"] < 3
    assert (tmp_path / "agents.png").stat().st_size > 0
