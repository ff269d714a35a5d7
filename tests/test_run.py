"""The run folder object: its config, its models and checkpoints, the env it names (no training here)."""

from __future__ import annotations

import json

import pytest

from vmbrl3_sb3.app.run import Run
from vmbrl3_sb3.app.run_folder import RUN_FORMAT

CONFIG = {"format": RUN_FORMAT, "env": "DMC-cheetah-run", "settings": {"seed": 0}, "resumed": [], "shape": (3, 64)}


def _checkpoint(run: Run, step: int) -> None:
    folder = run.path / "checkpoints" / f"step_{step:09d}"
    folder.mkdir(parents=True)
    for name in ("model.zip", "replay.npz", "state.json"):
        (folder / name).write_bytes(b"x")
    (run.path / "checkpoints" / "latest.json").write_text(json.dumps({"dir": folder.name, "num_timesteps": step}))


def test_config_round_trip_and_checks(tmp_path):
    run = Run(tmp_path / "r")
    assert not run.exists()
    with pytest.raises(FileNotFoundError, match="not a vmbrl3 train run folder"):
        run.config()
    run.write_config(CONFIG)
    assert run.exists() and run.config() == {**CONFIG, "shape": [3, 64]}  # YAML-safe: tuples to lists
    run.config_path.write_text("format: other\n")
    with pytest.raises(ValueError, match="not a vmbrl3 run config"):
        run.config()


def test_newest_model_is_the_final_one_else_the_latest_checkpoint(tmp_path):
    run = Run(tmp_path)
    with pytest.raises(FileNotFoundError, match="no final_model.zip and no checkpoint"):
        run.newest_model()
    _checkpoint(run, 100)
    assert run.newest_model() == tmp_path / "checkpoints" / "step_000000100" / "model.zip"
    assert run.latest_step() == 100 and run.latest_checkpoint().name == "step_000000100"
    run.final_model.write_bytes(b"x")
    assert run.newest_model() == tmp_path / "final_model.zip"


def test_of_model_finds_the_run_a_model_belongs_to(tmp_path):
    run = Run(tmp_path / "r")
    run.write_config(CONFIG)
    _checkpoint(run, 5)
    assert Run.of_model(run.newest_model()) == run
    assert Run.of_model(tmp_path / "elsewhere" / "m.zip") is None


def test_env_never_resolves_an_import_path_on_its_own(tmp_path):
    run = Run(tmp_path)
    run.write_config({**CONFIG, "env": "helpers:Env"})
    with pytest.raises(ValueError, match="an import path"):
        run.env()
    assert run.env("helpers:Env") == "helpers:Env"
    run.write_config(CONFIG)
    assert run.env() == "DMC-cheetah-run"
