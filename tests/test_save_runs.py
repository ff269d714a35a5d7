"""benchmarks.study.save_runs: a study's curves copied out of its runs dir rebuild the same report."""

import json

import pytest
from study_runs import fake_run

from benchmarks.study.sample_efficiency import main as study_main
from benchmarks.study.save_runs import main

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
