"""benchmarks/eval_throughput.py: one eval env against several stepped together, on a stand-in env."""

import json

import pytest

from benchmarks import eval_throughput


def test_both_layouts_evaluate_alike_and_the_report_has_the_ratio(tmp_path):
    out = tmp_path / "eval.json"
    eval_throughput.main(["--env", "tests.envs:DotEnv", "--size", "tiny", "--episodes", "4", "--n-eval-envs", "2",
                          "--rounds", "1", "--out", str(out)])
    report = json.loads(out.read_text())
    assert {len(v) for v in report["seconds"].values()} == {1}
    assert report["speedup"] == pytest.approx(report["seconds_median"]["one_env"] / report["seconds_median"]["batched"])
    first = report["first_episode_return"]
    assert first["one_env"] == pytest.approx(first["batched"], abs=1e-4)  # env 0 is seeded alike in both
    assert report["rss_mib_per_env"] >= 0 and report["commit"]


def test_a_batched_layout_needs_two_envs_and_enough_episodes():
    with pytest.raises(SystemExit):
        eval_throughput.main(["--episodes", "2", "--n-eval-envs", "3"])
