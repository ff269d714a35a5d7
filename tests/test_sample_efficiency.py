"""``benchmarks.sample_efficiency``: the aggregation on hand-made runs, bad input, and a tiny study end to end."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from benchmarks.sample_efficiency import main, planned_runs

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--size", "tiny", "-p", "learning_starts=100", "-p", "batch_size=4", "-p", "batch_length=16",
        "-p", "pretrain_gradient_steps=2", "-p", "mae_batch_size=32", "-p", "buffer_size=5000"]  # fmt: skip
DOT = "tests.envs:DotEnv"


def _run(runs_dir: Path, env: str, variant: str, seed: int, scores: list[float], complete: bool,
         success: bool, steps: int = 4000, episodes: int = 5) -> None:  # fmt: skip
    """A run folder as ``vmbrl3 train`` leaves it: evaluations every 1000 steps with these mean scores."""
    name = f"{env}_{variant}_s{seed}"
    run_dir = runs_dir / name
    (run_dir / "checkpoints").mkdir(parents=True)
    config = {"format": "vmbrl3-run-1", "env": env, "variant": variant, "seed": seed, "action_repeat": 2,
              "settings": {"env": env, "variant": variant, "seed": seed, "steps": steps}}  # fmt: skip
    (run_dir / "config.yml").write_text(yaml.safe_dump(config))
    timesteps = np.arange(1, len(scores) + 1) * 1000
    arrays = {"timesteps": timesteps, "ep_lengths": np.full((len(scores), episodes), 250)}
    if success:  # round(score * episodes) of the episodes succeed
        arrays["successes"] = np.array([[k < round(s * episodes) for k in range(episodes)] for s in scores])
        arrays["results"] = np.zeros((len(scores), episodes))
    else:
        arrays["results"] = np.repeat(np.asarray(scores, dtype=np.float64)[:, None], episodes, axis=1)
    np.savez(run_dir / "evaluations.npz", **arrays)
    done = int(timesteps[-1])
    (run_dir / "checkpoints" / "latest.json").write_text(json.dumps({"dir": f"step_{done:09d}", "num_timesteps": done}))
    if complete:
        (run_dir / "final_model.zip").write_bytes(b"")


def test_aggregation_frames_to_target_and_ratio(tmp_path, capsys):
    runs, out = tmp_path / "runs", tmp_path / "results" / "se.json"
    mw, dmc = "MW-drawer-open", "DMC-cheetah-run"
    # success rate: scratch mean [.1 .2 .3 .5] -> target .5 at its 4th evaluation (8000 frames)
    _run(runs, mw, "scratch", 0, [0.0, 0.2, 0.2, 0.4], True, True)
    _run(runs, mw, "scratch", 1, [0.2, 0.2, 0.4, 0.6], True, True)
    _run(runs, mw, "vmbrl3", 0, [0.2, 0.6, 0.8, 1.0], True, True)  # mean [.2 .5 .7 .9]: .5 at 4000 frames
    _run(runs, mw, "vmbrl3", 1, [0.2, 0.4, 0.6, 0.8], True, True)
    _run(runs, mw, "naive_finetune", 0, [0.0, 0.0, 0.2, 0.4], True, True)  # never .5
    _run(runs, mw, "naive_finetune", 1, [0.0, 0.2, 0.2], False, True)  # partial: 3 of 4 evaluations
    # returns: scratch peaks early, so its own frames to target come before its final evaluation
    _run(runs, dmc, "scratch", 0, [10.0, 50.0, 40.0, 45.0], True, False)
    _run(runs, dmc, "vmbrl3", 0, [50.0, 60.0, 70.0, 80.0], True, False)
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", mw, dmc,
            "--variants", "vmbrl3", "scratch", "naive_finetune", "--seeds", "0", "1", "--steps", "4000",
            "--eval-freq", "1000"]  # fmt: skip
    assert main(argv) == 0
    report = json.loads(out.read_text())
    assert "sample_efficiency: 7/12 runs complete" in capsys.readouterr().out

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
    assert naive["frames_to_target"] is None and naive["sample_efficiency_ratio"] is None
    assert naive["seeds"] == [0, 1] and naive["seeds_complete"] == 1 and naive["frames_common"] == 6000
    assert naive["frames_budget"] == 8000 and naive["final_score_mean"] == pytest.approx(0.2)
    low, high = np.array(vmbrl3["curve"]["ci95_low"]), np.array(vmbrl3["curve"]["ci95_high"])
    assert np.all(low <= np.array(vmbrl3["curve"]["mean"]) + 1e-12) and np.all(high >= low)

    task = report["tasks"][dmc]
    assert task["metric"] == "return" and task["target"]["score"] == 45.0
    assert task["variants"]["scratch"]["frames_to_target"] == 4000
    assert task["variants"]["vmbrl3"]["frames_to_target"] == 2000
    assert task["variants"]["vmbrl3"]["sample_efficiency_ratio"] == pytest.approx(2.0)
    assert "naive_finetune" not in task["variants"]

    runs_by_name = {r["run"]: r for r in report["runs"]}
    assert runs_by_name[f"{mw}_naive_finetune_s1"]["status"] == "partial"
    assert runs_by_name[f"{mw}_naive_finetune_s1"]["steps_done"] == 3000
    assert runs_by_name[f"{dmc}_scratch_s1"]["status"] == "not started"
    assert runs_by_name[f"{mw}_vmbrl3_s0"]["status"] == "complete"
    assert runs_by_name[f"{mw}_vmbrl3_s0"]["wall_seconds"] is None  # no ledger: not run by the script
    assert report["status"] == {**report["status"], "total": 12, "complete": 7, "partial": 1, "not_started": 4,
                                "failed": 0, "study_complete": False}  # fmt: skip
    assert report["budget"]["steps"] == 4000 and report["budget"]["frames"] == {mw: 8000, dmc: 8000}
    assert "not the paper's budget" in report["budget"]["note"]
    assert report["machine"]["cpu_model"] and "torch" in report["machine"]["packages"]
    assert report["command"].endswith(" ".join(argv))
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_seed_major_order():
    assert planned_runs(["A", "B"], ["vmbrl3", "scratch"], [0, 1])[:4] == [
        ("A", "vmbrl3", 0), ("A", "scratch", 0), ("B", "vmbrl3", 0), ("B", "scratch", 0)]  # fmt: skip


@pytest.mark.parametrize("argv, message", [
    (["--variants", "vmbrl3", "bogus"], "invalid choice: 'bogus'"),
    (["--variants", "vmbrl3"], "must include scratch"),
    (["--steps", "0"], "--steps must be positive"),
    (["--steps", "100", "--eval-freq", "200"], "--eval-freq 200 is more than --steps 100"),
    (["--eval-episodes", "0"], "--eval-episodes must be positive"),
    (["--seeds", "0", "0"], "duplicate"),
    (["--time-limit", "0"], "--time-limit must be positive"),
    (["--tasks", "DMC-cheetah-rn"], "nearest: DMC-cheetah-run"),
    (["--tasks", DOT, "-p", "batch_sise=4"], "unknown hyperparameter"),
    (["--aggregate-only", "--runs-dir", "/nonexistent/se"], "does not exist"),
])  # fmt: skip
def test_bad_input(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def _invocations(runs: Path) -> dict[str, int]:
    ledger = json.loads((runs / "ledger.json").read_text())
    return {name: len(entry["invocations"]) for name, entry in ledger["runs"].items()}


def test_tiny_study_stops_at_time_limit_resumes_and_skips_finished(tmp_path, tiny_checkpoint, monkeypatch):
    monkeypatch.chdir(ROOT)  # tests.envs:DotEnv imports from the repository root
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    argv = ["--tasks", DOT, "--variants", "vmbrl3", "scratch", "--seeds", "0", "--steps", "200", "--eval-freq", "100",
            "--eval-episodes", "1", "--pretrained", str(tiny_checkpoint), "--runs-dir", str(runs), "--out", str(out),
            *TINY]  # fmt: skip
    first, second = "tests.envs-DotEnv_vmbrl3_s0", "tests.envs-DotEnv_scratch_s0"

    assert main([*argv, "--time-limit", "0.05"]) == 0  # 3 s: the first run is stopped, the second never starts
    report = json.loads(out.read_text())
    runs_by_name = {r["run"]: r for r in report["runs"]}
    assert runs_by_name[first]["stopped_by"] == "time limit" and runs_by_name[first]["status"] == "partial"
    assert runs_by_name[second]["status"] == "not started" and _invocations(runs) == {first: 1}
    assert report["sessions"][-1]["stopped_by"] == "time limit" and not report["status"]["study_complete"]

    assert main(argv) == 0  # goes on: both runs finish
    report = json.loads(out.read_text())
    assert report["status"]["study_complete"] and _invocations(runs) == {first: 2, second: 1}
    task = report["tasks"][DOT]
    assert set(task["variants"]) == {"vmbrl3", "scratch"}
    for summary in task["variants"].values():
        assert summary["curve"]["frames"] == [100, 200] and summary["seeds_complete"] == 1
        assert len(summary["curve"]["mean"]) == len(summary["curve"]["ci95_low"]) == 2
    scratch = task["variants"]["scratch"]
    assert task["target"]["score"] == scratch["final_score_mean"] == scratch["per_seed"][0]["final_score"]
    assert scratch["frames_to_target"] is not None and scratch["sample_efficiency_ratio"] == pytest.approx(1.0)
    for run in report["runs"]:
        assert run["complete"] and run["steps_done"] == 200 and run["last_exit_code"] == 0 and run["wall_seconds"] > 0
        assert "OMP_NUM_THREADS=1 python -m vmbrl3_sb3.cli train" in run["train_command"]
    logs = {p.name: p.read_bytes() for p in (runs / "logs").iterdir()}
    assert b"final model:" in logs[f"{first}.log"] and b"final model:" in logs[f"{second}.log"]

    assert main(argv) == 0  # finished runs are skipped: no new subprocess, no new log lines
    assert _invocations(runs) == {first: 2, second: 1}
    assert {p.name: p.read_bytes() for p in (runs / "logs").iterdir()} == logs
    assert json.loads(out.read_text())["sessions"][-1]["runs_started"] == 0
