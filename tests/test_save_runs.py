"""benchmarks.study.save_runs: a study's curves copied out of its runs dir rebuild the same report."""

import json

import pytest
from study_runs import DOT, TINY, fake_run

from benchmarks.study.restore_runs import main as restore_main
from benchmarks.study.runner import FINISHED, run_finished, steps_done
from benchmarks.study.sample_efficiency import carried
from benchmarks.study.sample_efficiency import main as study_main
from benchmarks.study.save_runs import main
from vmbrl3_sb3.agent.buffers import SequenceReplayBuffer
from vmbrl3_sb3.app.cli import main as cli

pytestmark = pytest.mark.slow  # a benchmark


def test_the_saved_curves_rebuild_the_report(tmp_path, capsys):
    runs, saved = tmp_path / "runs", tmp_path / "saved"
    dmc = "DMC-cheetah-run"
    for seed in (0, 1):
        fake_run(runs, dmc, "scratch", seed, [0.0, 5.0 + seed, 10.0], False, False)
        fake_run(runs, dmc, "vmbrl3", seed, [0.0, 20.0, 40.0 + seed], False, False)
    (runs / "logs").mkdir()
    (runs / "logs" / f"{dmc}_vmbrl3_s0.log").write_text("=== a run's log\n")
    (runs / "ledger.json").write_text(json.dumps({"runs": {}, "sessions": [{"workers": 2}]}))
    (runs / "not-a-run").mkdir()

    assert main(["--runs-dir", str(runs), "--to", str(saved)]) == 0
    assert "4 runs' curves and the ledger copied" in capsys.readouterr().out
    assert sorted(p.name for p in saved.iterdir()) == sorted(
        ["ledger.json", *(f"{dmc}_{v}_s{s}" for v in ("scratch", "vmbrl3") for s in (0, 1))])
    run = saved / f"{dmc}_vmbrl3_s0"
    assert sorted(p.name for p in run.iterdir()) == ["config.yml", "evaluations.npz", "train.log"]  # no checkpoints
    assert (run / "evaluations.npz").read_bytes() == (runs / run.name / "evaluations.npz").read_bytes()
    assert (run / "train.log").read_text() == "=== a run's log\n"

    reports = {}
    for name, folder in (("runs", runs), ("saved", saved)):
        out = tmp_path / f"{name}.json"
        assert study_main(["--aggregate-only", "--runs-dir", str(folder), "--out", str(out), "--tasks", dmc,
                           "--variants", "vmbrl3", "scratch", "--seeds", "0", "1", "--steps", "3000",
                           "--eval-freq", "1000"]) == 0
        reports[name] = json.loads(out.read_text())["tasks"][dmc]["variants"]
    for variant in ("vmbrl3", "scratch"):
        for key in ("curve", "per_seed", "final_score_mean", "frames_to_target", "final_train"):
            assert reports["saved"][variant][key] == reports["runs"][variant][key], (variant, key)
    assert reports["saved"]["vmbrl3"]["final_score_mean"] == 40.5


def test_a_missing_runs_dir_is_a_clear_error(tmp_path, capsys):
    assert main(["--runs-dir", str(tmp_path / "nope"), "--to", str(tmp_path / "saved")]) == 2
    assert "is not a folder: pass the study's --runs-dir" in capsys.readouterr().err


def test_carried_runs_come_back_on_another_machine(tmp_path, capsys):
    """save_runs --carry, then restore_runs into an empty runs dir: the unfinished run resumes from its checkpoint,
    the finished one counts as finished, and their logs and the ledger are back."""
    runs, saved, fresh = tmp_path / "runs", tmp_path / "saved", tmp_path / "fresh"
    train = [*TINY, "--no-progress", "--env", DOT, "--pretrained", "none", "--eval-freq", "50", "--eval-episodes", "1",
             "--checkpoint-freq", "50", "--log-dir", str(runs)]
    assert cli(["train", *train, "--steps", "100", "--seed", "0"]) == 0
    assert cli(["train", *train, "--steps", "100", "--seed", "1"]) == 0
    stopped, finished = runs / "tests.envs-DotEnv_scratch_s0", runs / "tests.envs-DotEnv_scratch_s1"
    (stopped / "final_model.zip").unlink()  # as a run stopped at its checkpoint leaves it
    (runs / "logs").mkdir()
    (runs / "logs" / f"{stopped.name}.log").write_text("=== the stopped run's log\n")
    (runs / "ledger.json").write_text(json.dumps({"runs": {}, "sessions": [{"workers": 2}]}))

    assert main(["--runs-dir", str(runs), "--to", str(saved), "--carry"]) == 0
    out = capsys.readouterr().out
    assert f"{stopped.name}: carried at step 100" in out and f"{finished.name}: finished" in out
    assert json.loads((saved / stopped.name / "carry" / "carry.json").read_text())["num_timesteps"] == 100
    assert not (saved / finished.name / "carry").exists()
    assert json.loads((saved / finished.name / FINISHED).read_text())["num_timesteps"] == 100
    assert main(["--runs-dir", str(runs), "--to", str(saved), "--carry"]) == 0
    assert f"{stopped.name}: carry at step 100 already" in capsys.readouterr().out

    assert restore_main(["--from", str(saved), "--runs-dir", str(fresh), "--env", DOT]) == 0
    out = capsys.readouterr().out
    assert f"{stopped.name}: resumes from step 100" in out and "100.00% identical" in out
    assert steps_done(fresh / stopped.name) == 100 and not run_finished(fresh / stopped.name, 100)
    moves = carried(fresh / stopped.name)  # what the study's report says of the move
    assert [(m["num_timesteps"], m["frames_identical_fraction"], m["episodes_diverged"]) for m in moves] == [
        (100, 1.0, 0)]
    assert run_finished(fresh / finished.name, 100) and not run_finished(fresh / finished.name, 200)
    assert steps_done(fresh / finished.name) == 100
    assert (fresh / "logs" / f"{stopped.name}.log").read_text() == "=== the stopped run's log\n"
    assert (fresh / "ledger.json").read_text() == (runs / "ledger.json").read_text()
    restored = (fresh / stopped.name / "evaluations.npz").read_bytes()
    assert restored == (stopped / "evaluations.npz").read_bytes()
    assert restore_main(["--from", str(saved), "--runs-dir", str(fresh), "--env", DOT]) == 0
    assert "kept (the runs dir has it)" in capsys.readouterr().out
    assert cli(["train", "--resume", str(fresh / stopped.name), "--env", DOT, "--steps", "150", "--no-progress"]) == 0
    assert steps_done(fresh / stopped.name) == 150

    bundled = saved / stopped.name / "carry" / "checkpoint" / "replay.npz"
    replay = SequenceReplayBuffer.load(bundled)
    replay.rewards[0, 10] += 0.5  # as another simulator would pay it
    replay.save(bundled, compress=True)
    other = tmp_path / "other"
    assert restore_main(["--from", str(saved), "--runs-dir", str(other), "--env", DOT]) == 1
    out = capsys.readouterr().out
    assert f"{stopped.name}: cannot be unpacked: " in out and run_finished(other / finished.name, 100)
    assert not (other / stopped.name).exists()
    assert restore_main(["--from", str(saved), "--runs-dir", str(other), "--env", DOT, "--allow-divergence"]) == 0
    assert "1 episodes re-simulated" in capsys.readouterr().out and steps_done(other / stopped.name) == 100
