"""benchmarks/run_checks.py, the soak's integrity checks, on a real run folder and on copies broken as a kill breaks
files."""

import json
import shutil

import pytest

from benchmarks import run_checks
from vmbrl3_sb3.app.cli import main

TINY = ["--size", "tiny", "--no-progress", "-p", "learning_starts=20", "-p", "batch_size=4", "-p", "batch_length=16",
        "-p", "pretrain_gradient_steps=1", "-p", "mae_batch_size=16",
        "-p", "encoder_warmup_steps=0", "-p", "encoder_lr_warmup=0", "-p", "buffer_size=1000"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("runs")
    assert main(["train", "--env", "tests.envs:DotEnv", "--pretrained", "none", *TINY, "--steps", "40",
                 "--eval-freq", "20", "--eval-episodes", "1", "--checkpoint-freq", "20",
                 "--log-dir", str(log_dir)]) == 0
    (folder,) = log_dir.iterdir()
    return folder


def test_a_finished_run_folder_passes(run_dir):
    report = run_checks.check_files(run_dir, partial_csv_ok=False)
    assert report["ok"] and not report["problems"] and report["files_checked"] >= 5
    assert run_checks.checkpoint_step(run_dir) == 40
    assert run_checks.checkpoint_fill(run_dir) == 41  # 40 steps and the episode's first frame
    steps = run_checks.csv_steps(run_dir)
    assert steps and run_checks.monotonic_steps(steps) and steps[-1] <= 40
    assert run_checks.resumed_list(run_dir) == []


def test_what_a_kill_breaks_is_reported(run_dir, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    pointer = json.loads((broken / "checkpoints" / "latest.json").read_text())
    model = broken / "checkpoints" / pointer["dir"] / "model.zip"
    model.write_bytes(model.read_bytes()[: model.stat().st_size // 2])  # a write cut short
    png = next(broken.glob("*.png"))
    png.write_bytes(png.read_bytes()[:-8])
    (broken / "progress.csv").write_text((broken / "progress.csv").read_text() + "1,2")  # a row cut by the kill
    (broken / ".config.yml.1a2b.tmp").write_text("half")  # an atomic write's temp file
    report = run_checks.check_files(broken, partial_csv_ok=True)
    assert not report["ok"]
    assert any(p.startswith(f"checkpoints/{pointer['dir']}/model.zip") for p in report["problems"])
    assert f"{png.name}: not a complete PNG" in report["problems"]
    assert report["notes"] == ["progress.csv: last row cut short by the kill"]  # allowed after a kill
    assert report["temp_files"] == [".config.yml.1a2b.tmp"]
    strict = run_checks.check_files(broken, partial_csv_ok=False)
    assert any(p.startswith("progress.csv: rows") for p in strict["problems"])
    shutil.rmtree(broken / "checkpoints" / pointer["dir"])
    gone = run_checks.check_files(broken, partial_csv_ok=True)
    assert any(f"latest.json names {pointer['dir']}, which lacks" in p for p in gone["problems"])
    assert run_checks.checkpoint_fill(broken) is None
