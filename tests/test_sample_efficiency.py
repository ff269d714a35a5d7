"""``benchmarks.study.sample_efficiency``: the aggregation on hand-made runs, bad input, the plan, named arms and
the commits of the runs (the scheduler: ``test_study_runner.py``)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from study_runs import DOT, ROOT, fake_run, ledger_of, notes_of, stand_in_runs

import benchmarks.study.runner as study_runner
import benchmarks.study.sample_efficiency as se
from benchmarks.study import arguments as study_args
from benchmarks.study import summary as study_summary
from benchmarks.study.sample_efficiency import main, pace, planned_runs
from benchmarks.study.table import report_tables
from vmbrl3_sb3.app.aggregate import interquartile_mean
from vmbrl3_sb3.app.plotting import Curve

pytestmark = pytest.mark.slow  # a benchmark


def test_aggregation_frames_to_target_and_ratio(tmp_path, capsys):
    runs, out = tmp_path / "runs", tmp_path / "results" / "se.json"
    mw, dmc = "MW-drawer-open", "DMC-cheetah-run"
    # success rate: scratch mean [.1 .2 .3 .5] -> target .5 at its 4th evaluation (8000 frames)
    fake_run(runs, mw, "scratch", 0, [0.0, 0.2, 0.2, 0.4], True, True)
    fake_run(runs, mw, "scratch", 1, [0.2, 0.2, 0.4, 0.6], True, True)
    fake_run(runs, mw, "vmbrl3", 0, [0.2, 0.6, 0.8, 1.0], True, True)  # mean [.2 .5 .7 .9]: .5 at 4000 frames
    fake_run(runs, mw, "vmbrl3", 1, [0.2, 0.4, 0.6, 0.8], True, True)
    fake_run(runs, mw, "naive_finetune", 0, [0.0, 0.0, 0.2, 0.4], True, True)  # never .5
    fake_run(runs, mw, "naive_finetune", 1, [0.0, 0.2, 0.2], False, True)  # partial: 3 of 4 evaluations
    # returns: scratch peaks early, so its own frames to target come before its final evaluation
    fake_run(runs, dmc, "scratch", 0, [10.0, 50.0, 40.0, 45.0], True, False)
    fake_run(runs, dmc, "vmbrl3", 0, [50.0, 60.0, 70.0, 80.0], True, False)
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", mw, dmc,
            "--variants", "vmbrl3", "scratch", "naive_finetune", "--seeds", "0", "1", "--steps", "4000",
            "--eval-freq", "1000"]
    assert main(argv) == 0
    report = json.loads(out.read_text())
    printed = capsys.readouterr().out
    assert "sample_efficiency: 7/12 runs complete" in printed
    assert "naive_finetune final 0.4, target at never" in printed  # its complete seed's
    assert "naive_finetune final 0.4, target at never, 95% bands" not in printed  # one seed: no bands to compare

    task = report["tasks"][mw]
    assert task["metric"] == "success rate" and task["action_repeat"] == 2
    assert task["target"]["score"] == pytest.approx(0.5) and task["target"]["frames"] == 8000
    assert task["target"]["complete"] and task["target_trivial"] is False
    scratch, vmbrl3, naive = (task["variants"][v] for v in ("scratch", "vmbrl3", "naive_finetune"))
    assert scratch["curve"]["frames"] == [2000, 4000, 6000, 8000]
    assert scratch["curve"]["mean"] == pytest.approx([0.1, 0.2, 0.3, 0.5])
    assert [s["final_score"] for s in scratch["per_seed"]] == pytest.approx([0.4, 0.6])
    assert scratch["frames_to_target"] == 8000 and scratch["sample_efficiency_ratio"] == pytest.approx(1.0)
    assert vmbrl3["final_score_mean"] == pytest.approx(0.9)
    assert vmbrl3["frames_to_target"] == 4000 and vmbrl3["sample_efficiency_ratio"] == pytest.approx(2.0)
    # the bands of 2 seeds span the 2 seeds' scores: vmbrl3 [.2 .2], [.4 .6] ... against scratch [0 .2], [.2 .2] ...
    assert vmbrl3["separate_from_target_at"] == [4000, 6000, 8000]  # at 2000 frames both bands hold .2
    assert scratch["separate_from_target_at"] == []
    assert naive["frames_to_target"] is None and naive["sample_efficiency_ratio"] is None
    # An unfinished seed stays out of the arm's figures while it has a complete one (else the common grid would
    # cut both to the unfinished one's 3 evaluations), and is in per_seed with its latest evaluation.
    assert naive["seeds"] == [0, 1] and naive["seeds_complete"] == 1 and naive["seeds_in_curve"] == [0]
    assert naive["frames_common"] == 8000 and naive["curve"]["mean"] == pytest.approx([0.0, 0.0, 0.2, 0.4])
    assert naive["frames_budget"] == 8000 and naive["final_score_mean"] == pytest.approx(0.4)
    assert naive["separate_from_target_at"] is None  # one seed in its curve: no spread to judge
    assert [(s["seed"], s["frames"], s["complete"]) for s in naive["per_seed"]] == [(0, 8000, True), (1, 6000, False)]
    assert naive["per_seed"][1]["final_score"] == pytest.approx(0.2)
    assert scratch["seeds_in_curve"] == [0, 1] and task["target"]["seeds"] == 2
    low, high = np.array(vmbrl3["curve"]["ci95_low"]), np.array(vmbrl3["curve"]["ci95_high"])
    assert np.all(low <= np.array(vmbrl3["curve"]["mean"]) + 1e-12) and np.all(high >= low)

    task = report["tasks"][dmc]
    assert task["metric"] == "return" and task["target"]["score"] == 45.0
    assert task["variants"]["scratch"]["frames_to_target"] == 4000
    assert task["variants"]["vmbrl3"]["frames_to_target"] == 2000
    assert task["variants"]["vmbrl3"]["sample_efficiency_ratio"] == pytest.approx(2.0)
    assert "naive_finetune" not in task["variants"]
    assert "return" not in task  # the return is its main metric
    assert task["variants"]["vmbrl3"]["separate_from_target_at"] is None  # 1 seed each here: no spread to judge

    by_return = report["tasks"][mw]["return"]  # the returns of the success-rate task are all 0 here: trivial
    assert by_return["metric"] == "return" and by_return["target_trivial"] is True

    # The figure draws the runs the summaries are over: naive_finetune's unfinished seed 1 is left out of it.
    curves = [Curve(runs / f"{mw}_{v}_s{s}", mw, v, s, np.zeros(1), np.zeros(1), "success rate")
              for v in ("scratch", "naive_finetune", "other") for s in (0, 1)]
    kept = se.in_curves(curves, report["tasks"])
    assert [(c.variant, c.seed) for c in kept] == [("scratch", 0), ("scratch", 1), ("naive_finetune", 0),
                                                   ("other", 0), ("other", 1)]  # an arm it has no summary of: kept

    runs_by_name = {r["run"]: r for r in report["runs"]}
    assert runs_by_name[f"{mw}_naive_finetune_s1"]["status"] == "partial"
    assert runs_by_name[f"{mw}_naive_finetune_s1"]["steps_done"] == 3000
    assert runs_by_name[f"{dmc}_scratch_s1"]["status"] == "not started"
    assert runs_by_name[f"{mw}_vmbrl3_s0"]["status"] == "complete"
    assert runs_by_name[f"{mw}_vmbrl3_s0"]["wall_seconds"] is None  # no ledger: not run by the script
    assert report["status"] == {**report["status"], "total": 12, "complete": 7, "partial": 1, "not_started": 4,
                                "failed": 0, "study_complete": False}
    left = report["status"]["remaining"]  # mw naive_finetune s1 at 3000 of 4000; 4 dmc runs not started
    assert left["steps"] == 17000 and {t: v["steps"] for t, v in left["tasks"].items()} == {mw: 1000, dmc: 16000}
    assert left["wall_hours"] is None and "left: 17,000 agent steps, pace not measured yet" in printed  # no ledger
    assert report["budget"]["steps"] == 4000 and report["budget"]["frames"] == {mw: 8000, dmc: 8000}
    assert "not the paper's budget" in report["budget"]["note"]
    assert report["machine"]["cpu_model"] and "torch" in report["machine"]["packages"]
    assert report["command"].endswith(" ".join(argv))
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pace_per_thread_count():
    """Wall time per agent step for each OMP_NUM_THREADS; a stopped invocation that redid work adds seconds only."""
    invocations = [
        {"command": "OMP_NUM_THREADS=1 python -m vmbrl3_sb3.app.cli train", "wall_seconds": 100.0, "steps_before": 0,
         "steps_after": 1000},
        {"command": "OMP_NUM_THREADS=2 python -m vmbrl3_sb3.app.cli train", "wall_seconds": 60.0, "steps_before": 1000,
         "steps_after": 2000},
        {"command": "OMP_NUM_THREADS=2 python -m vmbrl3_sb3.app.cli train", "wall_seconds": 10.0, "steps_before": 2000,
         "steps_after": 2000},
    ]
    one, two = pace(invocations, 4000)
    assert one == {"threads": 1, "invocations": 1, "steps": 1000, "wall_seconds": 100.0,
                   "seconds_per_1000_steps": 100.0, "run_seconds_at_this_pace": 400}
    assert two == {"threads": 2, "invocations": 2, "steps": 1000, "wall_seconds": 70.0,
                   "seconds_per_1000_steps": 70.0, "run_seconds_at_this_pace": 280}
    assert pace([], 4000) == []


def test_remaining_cost_at_the_measured_pace():
    """Steps left per task; hours at the pace measured with the study's threads (a task with none measured takes
    the others'), over the workers; runs outside the plan count nowhere."""
    def status(run, task, done, pace_rows):
        return {"run": run, "task": task, "steps_done": done, "steps_target": 4000, "pace": pace_rows}

    def row(threads, steps, wall):
        return {"threads": threads, "steps": steps, "wall_seconds": wall}

    statuses = [status("a0", "A", 4000, [row(1, 4000, 2000.0)]),  # 0.5 s a step at 1 thread
                status("a1", "A", 1000, [row(1, 1000, 1000.0), row(2, 1000, 100.0)]),  # the 2-thread row: not ours
                status("b0", "B", 0, []),
                status("other", "A", 0, [row(1, 1000, 9000.0)])]  # a run folder the plan does not name
    left = se.remaining_cost(statuses, {"a0", "a1", "b0"}, threads=1, workers=2)
    pace_a = 3000.0 / 5000  # seconds a step: A's planned runs at 1 thread
    assert left["tasks"]["A"] == {"steps": 3000, "seconds_per_1000_steps": 600.0, "pace_from": "this task's runs"}
    assert left["tasks"]["B"] == {"steps": 4000, "seconds_per_1000_steps": 600.0, "pace_from": "other tasks' runs"}
    assert left["steps"] == 7000 and left["run_hours"] == pytest.approx(round(7000 * pace_a / 3600, 2))
    assert left["wall_hours"] == pytest.approx(round(7000 * pace_a / 3600 / 2, 2))
    unmeasured = se.remaining_cost(statuses[2:3], {"b0"}, threads=1, workers=1)
    assert unmeasured["tasks"]["B"]["pace_from"] is None and unmeasured["wall_hours"] is None
    finished = se.remaining_cost([status("c0", "C", 4000, [])], {"c0"}, threads=1, workers=1)
    assert finished["steps"] == 0 and finished["wall_hours"] == 0.0  # nothing left costs nothing, measured or not


def test_seed_major_order():
    assert planned_runs(["A", "B"], ["vmbrl3", "scratch"], [0, 1])[:4] == [
        ("A", "vmbrl3", 0), ("A", "scratch", 0), ("B", "vmbrl3", 0), ("B", "scratch", 0)]


@pytest.mark.parametrize("argv, message", [
    (["--variants", "vmbrl3", "bogus"], "invalid choice: 'bogus'"),
    (["--variants", "vmbrl3"], "must include scratch"),
    (["--steps", "0"], "--steps must be positive"),
    (["--steps", "100", "--eval-freq", "200"], "--eval-freq 200 is more than --steps 100"),
    (["--steps", "150", "--eval-freq", "100"], "the runs' last evaluation would be at step 100, before they end, so "
                                                "their curves and final scores would miss the last 50 steps; use "
                                                "--steps 200 or an --eval-freq that divides it"),
    (["--eval-episodes", "0"], "--eval-episodes must be positive"),
    (["--seeds", "0", "0"], "duplicate"),
    (["--time-limit", "0"], "--time-limit must be positive"),
    (["--workers", "0"], "--workers must be >= 1, got 0"),
    (["--tasks", "DMC-cheetah-rn"], "nearest: DMC-cheetah-run"),
    (["--tasks", DOT, "-p", "batch_sise=4"], "unknown hyperparameter"),
    (["--aggregate-only", "--runs-dir", "/nonexistent/se"], "does not exist"),
])
def test_bad_input(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_success_rate_task_also_summarized_by_return(tmp_path, capsys):
    """All success rates 0 (a trivial target) but the returns differ: the return block has the ratio."""
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    mw = "MW-drawer-open"
    fake_run(runs, mw, "scratch", 0, [0.0] * 4, True, True, returns=[100.0, 200.0, 300.0, 400.0])
    fake_run(runs, mw, "vmbrl3", 0, [0.0] * 4, True, True, returns=[200.0, 400.0, 450.0, 500.0])
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", mw,
            "--variants", "vmbrl3", "scratch", "--seeds", "0", "--steps", "4000", "--eval-freq", "1000"]
    assert main(argv) == 0
    task = json.loads(out.read_text())["tasks"][mw]
    assert task["metric"] == "success rate" and task["target_trivial"] is True
    assert task["variants"]["vmbrl3"]["sample_efficiency_ratio"] == pytest.approx(1.0)
    by_return = task["return"]
    assert by_return["metric"] == "return" and by_return["target"]["score"] == 400.0
    assert by_return["target_trivial"] is False
    assert by_return["variants"]["scratch"]["frames_to_target"] == 8000
    assert by_return["variants"]["vmbrl3"]["frames_to_target"] == 4000
    assert by_return["variants"]["vmbrl3"]["sample_efficiency_ratio"] == pytest.approx(2.0)
    assert by_return["variants"]["vmbrl3"]["separate_from_target_at"] is None  # 1 seed each: no spread to judge
    out_text = capsys.readouterr().out
    assert f"{mw} return: target 400; vmbrl3 final 500, target at 4000 frames (ratio 2.00);" in out_text
    # the success rates are the same everywhere, but one seed each has no spread: the summary claims no overlap
    assert "vmbrl3 final 0, target at 2000 frames (ratio 1.00), 0.5 at never" in out_text
    assert "bands overlap" not in out_text
    assert out.with_suffix(".png").stat().st_size > 0


def test_load_curve_picks_a_metric_and_says_when_it_cannot(tmp_path):
    from vmbrl3_sb3.app.plotting import load_curve

    fake_run(tmp_path, "MW-drawer-open", "scratch", 0, [0.2, 0.4], True, True, returns=[10.0, 30.0])
    fake_run(tmp_path, "DMC-cheetah-run", "scratch", 0, [5.0, 7.0], True, False)
    mw, dmc = tmp_path / "MW-drawer-open_scratch_s0", tmp_path / "DMC-cheetah-run_scratch_s0"
    assert load_curve(mw).metric == "success rate" and load_curve(mw).scores == pytest.approx([0.2, 0.4])
    by_return = load_curve(mw, metric="return")
    assert by_return.metric == "return" and by_return.scores == pytest.approx([10.0, 30.0])
    assert load_curve(dmc).metric == "return"
    with pytest.raises(KeyError, match="holds no successes"):
        load_curve(dmc, metric="success rate")
    with pytest.raises(ValueError, match="metric must be"):
        load_curve(mw, metric="reward")


def test_final_train_is_the_mean_over_seeds_of_the_last_logged_values(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    dmc = "DMC-cheetah-run"
    for seed, losses in ((0, ("0.5", "", "0.25")), (1, ("0.75", "0.5", ""))):
        fake_run(runs, dmc, "scratch", seed, [1.0, 2.0], True, False)
        rows = ["time/total_timesteps,train/reward_loss,eval/mean_reward"]
        rows += [f"{1000 * (i + 1)},{loss},1.0" for i, loss in enumerate(losses)]
        (runs / f"{dmc}_scratch_s{seed}" / "progress.csv").write_text("\n".join(rows) + "\n")
    assert study_summary.last_logged(runs / f"{dmc}_scratch_s0") == {"train/reward_loss": 0.25}  # blank cells skipped
    assert study_summary.last_logged(runs / f"{dmc}_scratch_s1") == {"train/reward_loss": 0.5}
    assert study_summary.last_logged(tmp_path / "nowhere") == {}
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", dmc, "--variants", "scratch",
            "--seeds", "0", "1", "--steps", "2000", "--eval-freq", "1000"]
    assert main(argv) == 0
    final_train = json.loads(out.read_text())["tasks"][dmc]["variants"]["scratch"]["final_train"]
    assert final_train == {"reward_loss": pytest.approx(0.375)}


def test_train_windows_are_the_logged_values_over_fifths_of_the_budget_then_over_seeds(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    dmc = "DMC-cheetah-run"  # action repeat 2: 2000 steps are 4000 frames, fifths of 800 frames
    logged = {0: [(0, "", ""), (200, -1, 1), (400, -3, 1), (1000, -5, 2), (2000, -7, ""), (2100, -100, 100)],
              1: [(400, -4, 3), (600, -6, ""), (2000, -9, 5)]}
    for seed, rows in logged.items():
        fake_run(runs, dmc, "scratch", seed, [1.0, 2.0], True, False, steps=2000)
        lines = ["time/total_timesteps,train/actor_entropy,train/kl"] + [",".join(map(str, r)) for r in rows]
        (runs / f"{dmc}_scratch_s{seed}" / "progress.csv").write_text("\n".join(lines) + "\n")
    edges = [0.0, 800.0, 1600.0, 2400.0, 3200.0, 4000.0]
    # frames 800 ends the first window; step 2100 (4200 frames) is past the budget; blank cells are skipped
    assert study_summary.window_means(runs / f"{dmc}_scratch_s0", edges, 2) == {
        "train/actor_entropy": [-2.0, None, -5.0, None, -7.0], "train/kl": [1.0, None, 2.0, None, None],
        "train/reward_loss": [None] * 5}
    assert study_summary.window_means(tmp_path / "nowhere", edges, 2) == {}
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", dmc, "--variants", "scratch",
            "--seeds", "0", "1", "--steps", "2000", "--eval-freq", "1000"]
    assert main(argv) == 0
    report = json.loads(out.read_text())
    windows = report["tasks"][dmc]["variants"]["scratch"]["train_windows"]
    assert windows == {"frames": edges, "actor_entropy": [-3.0, -6.0, -5.0, None, -8.0],
                       "kl": [2.0, None, 2.0, None, 5.0], "reward_loss": [None] * 5}
    fake_run(runs, dmc, "vmbrl3", 0, [1.0, 2.0], True, False, steps=2000)  # no progress.csv: no windows, no rows
    assert main([*argv, "--variants", "vmbrl3", "scratch"]) == 0
    report = json.loads(out.read_text())
    assert report["tasks"][dmc]["variants"]["vmbrl3"]["train_windows"] is None
    table = report_tables(report)
    assert "| actor entropy | `vmbrl3` |" not in table
    assert "| logged, mean over frames | arm | 0-0.8k | 0.8k-1.6k | 1.6k-2.4k | 2.4k-3.2k | 3.2k-4k |" in table
    assert "| actor entropy | `scratch` | -3 | -6 | -5 | - | -8 |" in table and "| KL | `scratch` | 2 | - |" in table


def test_separate_from_compares_only_the_shared_frames():
    curve = {"frames": [2000, 4000, 6000], "ci95_low": [0.0, 5.0, 9.0], "ci95_high": [1.0, 6.0, 10.0]}
    other = {"frames": [2000, 4000], "ci95_low": [0.5, 1.0], "ci95_high": [2.0, 4.9]}
    assert study_summary.separate_from(curve, other) == [4000]  # 2000 overlaps; 6000 is not in the other's curve
    assert study_summary.separate_from(other, curve) == [4000]
    below = {"frames": [2000], "ci95_low": [-3.0], "ci95_high": [-0.1]}
    assert study_summary.separate_from(below, curve) == [2000]


def test_the_old_command_and_the_study_paths_stay(tmp_path):
    """``python -m benchmarks.sample_efficiency`` still runs the study (an alias), and the default runs dir and
    report stay where a study started before the move left them, so that it resumes there."""
    import benchmarks.sample_efficiency as alias

    assert study_args.RUNS == ROOT / "benchmarks" / "runs" / "sample_efficiency"
    assert study_args.RESULTS == ROOT / "benchmarks" / "results" and study_runner.ROOT == ROOT
    assert alias.main is se.main and alias.write_report is se.write_report and alias.TARGET_VARIANT == "scratch"
    assert alias.RUNS is study_args.RUNS and alias.parse_args is study_args.parse_args  # moved, still found
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    fake_run(runs, "DMC-cheetah-run", "scratch", 0, [1.0, 2.0], True, False, steps=2000)
    fake_run(runs, "DMC-cheetah-run", "vmbrl3", 0, [2.0, 3.0], True, False, steps=2000)
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", "DMC-cheetah-run",
            "--variants", "vmbrl3", "scratch", "--seeds", "0", "--steps", "2000", "--eval-freq", "1000"]
    done = subprocess.run([sys.executable, "-m", "benchmarks.sample_efficiency", *argv], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "sample_efficiency: 2/2 runs complete" in done.stdout
    task = json.loads(out.read_text())["tasks"]["DMC-cheetah-run"]
    assert task["variants"]["vmbrl3"]["frames_to_target"] == 2000  # scratch's target 2.0 at 1000 steps x repeat 2


# ---------------------------------------------------------------------------------------------- named arms

ARMS = ["vmbrl3_fixed=vmbrl3:finetune_encoder=false,beta_pre=0.5", "vmbrl3_tuned=vmbrl3", "scratch=scratch"]


def test_arms_plan_folders_and_commands(tmp_path):
    runs = tmp_path / "runs"
    args = study_args.parse_args(["--tasks", "DMC-cheetah-run", "--arms", *ARMS, "--seeds", "0", "1", "-p", "gamma=0.9",
                          "--runs-dir", str(runs)])
    plan = se.study_plan(args)
    assert [(r.task, r.arm, r.variant, r.seed) for r in plan[:3]] == [
        ("DMC-cheetah-run", "vmbrl3_fixed", "vmbrl3", 0), ("DMC-cheetah-run", "vmbrl3_tuned", "vmbrl3", 0),
        ("DMC-cheetah-run", "scratch", "scratch", 0)]  # seed-major, arms in the order given
    assert [r.run_dir.name for r in plan] == [f"DMC-cheetah-run_{arm}_s{seed}" for seed in (0, 1)
                                              for arm in ("vmbrl3_fixed", "vmbrl3_tuned", "scratch")]
    fixed, tuned, scratch = plan[:3]

    def flags(command, flag):
        return [command[i + 1] for i, item in enumerate(command) if item == flag]

    assert flags(fixed.command, "--variant") == ["vmbrl3"]
    assert flags(fixed.command, "-p") == ["gamma=0.9", "finetune_encoder=false", "beta_pre=0.5"]  # the arm's last
    # vmbrl3 train puts the run in LOG_DIR/RUN_NAME: the folder the plan expects (else it would never finish)
    assert flags(fixed.command, "--run-name") == [fixed.run_dir.name]
    assert Path(flags(fixed.command, "--log-dir")[0]) == runs.resolve() and fixed.command[-1] == "--resume"
    assert flags(tuned.command, "-p") == ["gamma=0.9"] and flags(tuned.command, "--run-name") == [tuned.run_dir.name]
    # an arm named as its variant: vmbrl3 train's own folder name, as a study of --variants has always had
    assert flags(scratch.command, "--run-name") == [] and flags(scratch.command, "--variant") == ["scratch"]
    legacy = se.study_plan(study_args.parse_args(["--tasks", "DMC-cheetah-run", "--seeds", "0",
                                                  "--runs-dir", str(runs)]))
    assert [(r.run_dir.name, r.arm) for r in legacy] == [(f"DMC-cheetah-run_{v}_s0", v) for v in study_args.VARIANTS]
    assert all("--run-name" not in r.command for r in legacy)


def test_an_arm_can_run_on_some_tasks_only(tmp_path, capsys):
    """Issue 20's study: vmbrl3 and scratch on both tasks, naive_finetune on DMC-cheetah-run only."""
    dmc, mw = "DMC-cheetah-run", "MW-drawer-open"
    base = ["--tasks", dmc, mw, "--variants", "vmbrl3", "scratch", "naive_finetune", "--seeds", "0", "1",
            "--runs-dir", str(tmp_path / "runs")]
    plan = se.study_plan(study_args.parse_args([*base, "--arm-tasks", f"naive_finetune={dmc}"]))
    assert [(r.task, r.arm) for r in plan if r.seed == 0] == [
        (dmc, "vmbrl3"), (dmc, "scratch"), (dmc, "naive_finetune"), (mw, "vmbrl3"), (mw, "scratch")]
    assert len(plan) == 10
    for item, match in ((f"scratch={dmc}", "the target arm scratch runs on every task"),
                        ("naive_finetune=DMC-walker-walk", "DMC-walker-walk not in --tasks"),
                        ("nope=DMC-cheetah-run", "expected ARM=TASK"), ("naive_finetune=", "expected ARM=TASK")):
        with pytest.raises(SystemExit):
            study_args.parse_args([*base, "--arm-tasks", item])
        assert match in capsys.readouterr().err
    runs, out = tmp_path / "agg", tmp_path / "se.json"
    for task in (dmc, mw):
        for variant in ("vmbrl3", "scratch"):
            scores = [0.0, 0.2, 0.4, 0.6] if task == mw else [1.0, 2.0, 3.0, 4.0]
            fake_run(runs, task, variant, 0, scores, True, task == mw)
    fake_run(runs, dmc, "naive_finetune", 0, [1.0, 1.0, 2.0, 2.0], True, False)
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", dmc, mw, "--variants",
            "vmbrl3", "scratch", "naive_finetune", "--arm-tasks", f"naive_finetune={dmc}", "--seeds", "0",
            "--steps", "4000", "--eval-freq", "1000"]
    assert main(argv) == 0
    assert "5/5 runs complete" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["settings"]["arms"]["naive_finetune"]["tasks"] == [dmc]
    assert "naive_finetune" in report["tasks"][dmc]["variants"]
    assert report["status"]["study_complete"]


def test_aggregation_groups_by_arm_with_a_target_arm(tmp_path, capsys):
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    dmc = "DMC-cheetah-run"
    for seed in (0, 1):  # two arms of the same variant, told apart by their folders' names
        fake_run(runs, dmc, "vmbrl3", seed, [20.0, 40.0, 60.0, 80.0], True, False, arm="vmbrl3_fixed")
        fake_run(runs, dmc, "vmbrl3", seed, [10.0, 20.0, 30.0, 40.0], True, False, arm="vmbrl3_tuned")
        fake_run(runs, dmc, "scratch", seed, [10.0, 10.0, 20.0, 40.0], True, False)
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", dmc, "--arms", *ARMS,
            "--seeds", "0", "1", "--steps", "4000", "--eval-freq", "1000"]
    assert main(argv) == 0
    assert "6/6 runs complete" in capsys.readouterr().out
    report = json.loads(out.read_text())
    task = report["tasks"][dmc]
    assert list(task["variants"]) == ["vmbrl3_fixed", "vmbrl3_tuned", "scratch"]  # by arm, in the --arms order
    assert task["target"]["variant"] == "scratch" and task["target"]["score"] == 40.0
    fixed, tuned = task["variants"]["vmbrl3_fixed"], task["variants"]["vmbrl3_tuned"]
    assert fixed["final_score_mean"] == 80.0 and tuned["final_score_mean"] == 40.0
    assert fixed["frames_to_target"] == 4000 and fixed["sample_efficiency_ratio"] == pytest.approx(2.0)
    assert tuned["frames_to_target"] == 8000 and tuned["seeds_complete"] == 2
    runs_by_name = {r["run"]: r for r in report["runs"]}
    assert runs_by_name[f"{dmc}_vmbrl3_fixed_s1"]["arm"] == "vmbrl3_fixed"
    assert runs_by_name[f"{dmc}_vmbrl3_fixed_s1"]["variant"] == "vmbrl3"
    assert report["settings"]["arms"]["vmbrl3_fixed"] == {"variant": "vmbrl3",
                                                          "hyperparams": ["finetune_encoder=false", "beta_pre=0.5"],
                                                          "tasks": [dmc]}

    assert main([*argv, "--target", "vmbrl3_tuned"]) == 0  # another arm as the target
    task = json.loads(out.read_text())["tasks"][dmc]
    assert task["target"] == {**task["target"], "variant": "vmbrl3_tuned", "score": 40.0}
    assert task["variants"]["scratch"]["frames_to_target"] == 8000
    assert task["variants"]["vmbrl3_tuned"]["sample_efficiency_ratio"] == pytest.approx(1.0)
    assert task["variants"]["vmbrl3_fixed"]["sample_efficiency_ratio"] == pytest.approx(2.0)


def test_arms_ledger_records_the_arm_only_where_it_is_not_the_variant(tmp_path, monkeypatch):
    runs, notes = tmp_path / "runs", tmp_path / "notes"
    stand_in_runs(monkeypatch, notes, runs, {"vmbrl3_fixed": 0.2, "scratch": 0.2})
    argv = ["--tasks", DOT, "--arms", "vmbrl3_fixed=vmbrl3:finetune_encoder=false", "scratch=scratch", "--seeds", "0",
            "--steps", "200", "--eval-freq", "100", "--runs-dir", str(runs), "--out", str(tmp_path / "se.json")]
    assert main(argv) == 0
    assert all("end" in notes_of(notes / arm) for arm in ("vmbrl3_fixed", "scratch"))
    entries = ledger_of(runs)["runs"]
    fixed, scratch = entries["tests.envs-DotEnv_vmbrl3_fixed_s0"], entries["tests.envs-DotEnv_scratch_s0"]
    assert {k: v for k, v in fixed.items() if k != "invocations"} == {"task": DOT, "variant": "vmbrl3", "seed": 0,
                                                                       "arm": "vmbrl3_fixed"}
    assert {k: v for k, v in scratch.items() if k != "invocations"} == {"task": DOT, "variant": "scratch", "seed": 0}


@pytest.mark.parametrize(("arms", "more", "message"), [
    (["vmbrl3_fixed", "scratch=scratch"], [], "expected NAME=VARIANT[:key=value,...]"),
    (["fixed=vmbrl", "scratch=scratch"], [], "unknown variant 'vmbrl' (did you mean vmbrl3?)"),
    (["fixed=vmbrl3:finetune_encoder=false,,gamma=1", "scratch=scratch"], [], "an empty key=value item"),
    (["fixed=vmbrl3:finetune_encodr=false", "scratch=scratch"], [], "--arms fixed: -p finetune_encodr: unknown"),
    (["fixed=vmbrl3:gamma=high", "scratch=scratch"], [], "--arms fixed: -p gamma: expected float"),
    (["fixed=vmbrl3:size=tiny", "scratch=scratch"], [], "--arms fixed: size=... is set by --size"),
    (["fixed=vmbrl3:gamma=0.9", "scratch=scratch"], ["-p", "gamma=0.9"], "gamma is set for every arm by -p"),
    (["a/b=vmbrl3", "scratch=scratch"], [], "the name 'a/b' must be letters"),
    (["fixed_s1=vmbrl3", "scratch=scratch"], [], "not ending in _s<digits>"),
    (["fixed=vmbrl3", "fixed=scratch", "scratch=scratch"], [], "--arms: duplicate values in fixed fixed scratch"),
    (["fixed=vmbrl3"], [], "--arms must include scratch"),
    (["fixed=vmbrl3", "scratch=scratch"], ["--target", "tuned"], "--arms must include tuned"),
    (["fixed=vmbrl3", "scratch=scratch"], ["--variants", "scratch"], "not allowed with argument"),
])
def test_bad_arms(arms, more, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--tasks", "DMC-cheetah-run", "--arms", *arms, *more])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_every_run_records_its_commit_and_a_task_is_not_resumed_by_another(tmp_path, monkeypatch, capsys):
    runs, notes = tmp_path / "runs", tmp_path / "notes"
    stand_in_runs(monkeypatch, notes, runs, {"vmbrl3": 0.1, "scratch": 0.1})
    argv = ["--tasks", DOT, "--variants", "vmbrl3", "scratch", "--seeds", "0", "--steps", "200", "--eval-freq", "100",
            "--runs-dir", str(runs), "--out", str(tmp_path / "se.json")]

    def checkout(commit: str) -> None:
        monkeypatch.setattr(study_runner, "git_commit", lambda: commit)
        monkeypatch.setattr(se, "git_commit", lambda: commit)

    checkout("aaaa")
    assert main(argv) == 0
    ledger = ledger_of(runs)
    assert ledger["sessions"][-1]["commit"] == "aaaa"
    assert {i["commit"] for e in ledger["runs"].values() for i in e["invocations"]} == {"aaaa"}
    report = json.loads((tmp_path / "se.json").read_text())
    assert report["commits"] == {DOT: ["aaaa"]} and report["status"]["mixed_commits"] == []
    assert all(r["commits"] == ["aaaa"] for r in report["runs"])
    capsys.readouterr()

    checkout("bbbb+dirty")  # the stand-in runs never finish, so this would train them on
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"runs of {DOT} in this runs dir were trained by commit aaaa" in err and "git worktree add" in err
    assert len(notes_of(notes / "vmbrl3")["start threads=1 lock=held inherited=True"]) == 1  # nothing ran

    assert main([*argv, "--allow-mixed-commits"]) == 0
    report = json.loads((tmp_path / "se.json").read_text())
    assert report["commits"] == {DOT: ["aaaa", "bbbb+dirty"]} and report["status"]["mixed_commits"] == [DOT]
    assert "mixed commits" in report["summary"]


def test_no_ratio_when_the_target_arm_is_at_its_target_from_frame_0(tmp_path, capsys):
    """scratch ends where its untrained policy began: it reaches the target at frame 0, so no arm has a ratio
    (frames / 0 frames), and the summary prints none, not 0.00."""
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    task_id = "DMC-cheetah-run"
    fake_run(runs, task_id, "scratch", 0, [5.0, 1.0, 2.0, 5.0], True, False, first_step=0)
    fake_run(runs, task_id, "vmbrl3", 0, [2.0, 1.0, 40.0, 90.0], True, False, first_step=0)
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", task_id,
            "--variants", "vmbrl3", "scratch", "--seeds", "0", "--steps", "3000", "--eval-freq", "1000"]
    assert main(argv) == 0
    task = json.loads(out.read_text())["tasks"][task_id]
    assert task["target"]["score"] == 5.0 and task["variants"]["scratch"]["frames_to_target"] == 0
    assert task["variants"]["vmbrl3"]["frames_to_target"] > 0
    assert all(v["sample_efficiency_ratio"] is None for v in task["variants"].values())
    assert "ratio" not in capsys.readouterr().out


def test_runs_of_unknown_commit_are_not_resumed_without_allow_mixed_commits(tmp_path):
    """A ledger from before commits were recorded: the study cannot tell, says so, and suggests no worktree."""
    run_dir = tmp_path / "runs" / f"{DOT}_scratch_s0"
    plan = [study_runner.PlannedRun(DOT, "scratch", 0, run_dir, [])]
    old = {"runs": {run_dir.name: {"invocations": [{"exit_code": -15}]}}}
    message = se.mixed_commit_error(old, plan, "cccc")
    assert message is not None and "before the ledger recorded commits" in message
    assert "git worktree add" not in message
    same = {"runs": {run_dir.name: {"invocations": [{"commit": "cccc"}]}}}
    assert se.mixed_commit_error(same, plan, "cccc") is None
    both = {"runs": {run_dir.name: {"invocations": [{}, {"commit": "aaaa"}]}}}
    assert "git worktree add ../study aaaa" in se.mixed_commit_error(both, plan, "cccc")


def test_iqm_per_seed_ratios_and_a_fixed_level(tmp_path, capsys):
    """3 seeds: the interquartile mean of the final scores, each seed's frames to the target and ratio, and each
    arm's frames to a fixed level (--levels overrides the default 200 of DMC-cheetah-run)."""
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    dmc = "DMC-cheetah-run"
    for seed, scores in enumerate([[0.0, 5.0, 10.0, 20.0], [0.0, 10.0, 20.0, 30.0], [0.0, 20.0, 30.0, 40.0]]):
        fake_run(runs, dmc, "scratch", seed, scores, True, False)  # mean [0 11.7 20 30]: target 30 at 8000 frames
    for seed, scores in enumerate([[0.0, 30.0, 60.0, 90.0], [0.0, 40.0, 120.0, 150.0], [0.0, 10.0, 20.0, 600.0]]):
        fake_run(runs, dmc, "vmbrl3", seed, scores, True, False)  # mean [0 26.7 66.7 280]
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", dmc,
            "--variants", "vmbrl3", "scratch", "--seeds", "0", "1", "2", "--steps", "4000", "--eval-freq", "1000"]
    assert main([*argv, "--levels", f"{dmc}=100"]) == 0
    report = json.loads(out.read_text())
    task = report["tasks"][dmc]
    scratch, vmbrl3 = task["variants"]["scratch"], task["variants"]["vmbrl3"]
    assert task["level"] == 100.0 and report["settings"]["levels"][dmc] == 100.0
    assert vmbrl3["final_score_mean"] == pytest.approx(280.0)
    # rliable's IQM (the project's one, vmbrl3_sb3.app.aggregate): a 25% trimmed mean, which at 3 seeds trims none
    assert vmbrl3["final_score_iqm"] == pytest.approx(interquartile_mean([90.0, 150.0, 600.0])) == 280.0
    assert study_summary.interquartile_mean([1.0, 2.0, 3.0, 100.0]) == pytest.approx(2.5)  # the middle two
    assert [s["frames_to_target"] for s in vmbrl3["per_seed"]] == [4000, 4000, 8000]  # target 30
    assert vmbrl3["frames_to_target"] == 6000 and vmbrl3["sample_efficiency_ratio"] == pytest.approx(8000 / 6000)
    assert vmbrl3["sample_efficiency_ratio_per_seed"] == pytest.approx([2.0, 2.0, 1.0])
    assert [s["frames_to_target"] for s in scratch["per_seed"]] == [None, 8000, 6000]  # seed 0 never reaches 30
    assert scratch["sample_efficiency_ratio_per_seed"][0] is None
    assert vmbrl3["frames_to_level"] == 8000 and scratch["frames_to_level"] is None
    assert "vmbrl3 final 280, target at 6000 frames (ratio 1.33), 100 at 8000 frames" in capsys.readouterr().out

    assert main(argv) == 0  # the default level of this task
    assert json.loads(out.read_text())["tasks"][dmc]["level"] == 200.0
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--levels", f"{dmc}=high"])
    assert exit_info.value.code == 2 and "expected TASK=LEVEL with a number" in capsys.readouterr().err
