"""benchmarks/run_pace.py --layout-compare: one run at 2 threads against two at once, on a stand-in env."""

import json

import pytest

from benchmarks import run_pace

pytestmark = pytest.mark.slow  # a benchmark: real `vmbrl3 train` subprocesses


def test_layout_compare_runs_two_at_once_and_sizes_the_study(tmp_path):
    out = tmp_path / "layouts.json"
    run_pace.main(["--env", "tests.envs:DotEnv", "--size", "tiny", "--steps", "200", "--from-step", "100",
                   "--eval-freq", "100", "--eval-episodes", "1", "--action-repeat", "1", "--target-frames", "1000",
                   "--layout-compare", "--study-runs", "3", "--out", str(out)])
    report = json.loads(out.read_text())
    layouts = report["layouts"]
    (one,), (a, b) = layouts["rounds"]["one_run_2_threads"][0], layouts["rounds"]["two_runs_1_thread"][0]
    for run in (one, a, b):
        assert run["seconds_per_1000_steps"] > 0 and run["to_step"] == 200 and run["from_step"] == 100
    # the pair ran at once: each had written a checkpoint before the other ended
    first = max(a["checkpoint_seconds"]["100"], b["checkpoint_seconds"]["100"])
    assert first < min(a["wall_seconds"], b["wall_seconds"])
    hours = layouts["run_hours_median"]
    assert hours["one_run_2_threads"] == pytest.approx(one["target_run_hours"])
    assert layouts["study_hours"]["one_run_2_threads"] == pytest.approx(3 * hours["one_run_2_threads"])
    assert layouts["study_hours"]["two_runs_1_thread"] == pytest.approx(2 * hours["two_runs_1_thread"])  # 2 + 1 runs
    assert layouts["sooner"] == min(layouts["study_hours"], key=layouts["study_hours"].get)
    assert "runs" not in report and report["commit"]


def test_layout_compare_is_of_this_code_only(capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_pace.main(["--layout-compare", "--compare", "HEAD"])
    assert exit_info.value.code == 2 and "drop --compare" in capsys.readouterr().err


def test_a_failed_run_reports_its_stderr_from_its_log(tmp_path):
    with pytest.raises(RuntimeError, match="NoSuchEnv") as failure:
        run_pace.main(["--env", "tests.envs:NoSuchEnv", "--size", "tiny", "--steps", "200", "--from-step", "100",
                       "--eval-freq", "100", "--eval-episodes", "1", "--action-repeat", "1",
                       "--out", str(tmp_path / "pace.json")])
    assert "failed" in str(failure.value)
