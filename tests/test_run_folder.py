"""A run folder keeps its checkpoints, runs no code it names, and has one writer at a time (issue 17, items 1, 3,
4 and the eval-while-pruning race of item 8)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from tiny_train import TINY_TRAIN

from vmbrl3_sb3.app.cli import main
from vmbrl3_sb3.app.run_folder import LOCK, RunLock

ROOT = Path(__file__).resolve().parent.parent
DOT = "tests.envs:DotEnv"
RUN = "tests.envs-DotEnv_scratch_s0"  # --pretrained none: a scratch run
TINY = [*TINY_TRAIN, "--no-progress", "--env", DOT, "--pretrained", "none", "--eval-freq", "0"]
NEWEST, BEFORE = "step_000000300", "step_000000200"


@pytest.fixture(autouse=True)
def _repo_importable(monkeypatch):
    """``tests.envs:DotEnv`` imports from the repository root."""
    monkeypatch.chdir(ROOT)
    monkeypatch.syspath_prepend(str(ROOT))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A run of 300 steps with a checkpoint every 100: checkpoints 200 and 300 are kept."""
    log_dir = tmp_path_factory.mktemp("runs")
    os.chdir(ROOT)
    assert main(["train", *TINY, "--steps", "300", "--checkpoint-freq", "100", "--log-dir", str(log_dir)]) == 0
    return log_dir / RUN


@pytest.fixture
def run(trained, tmp_path):
    """A copy of the trained run without its final model (so eval and resume use the checkpoints)."""
    copy = tmp_path / RUN
    shutil.copytree(trained, copy)
    (copy / "final_model.zip").unlink()
    return copy


def _error(capsys, argv, *parts):
    assert main(argv) == 2
    err = capsys.readouterr().err
    line = err[err.index("vmbrl3: error: "):].splitlines()[0]
    assert "Traceback" not in err and all(part in line for part in parts), err
    return line


def _resumed_from(run_dir: Path) -> list[int]:
    return [r["from"] for r in yaml.safe_load((run_dir / "config.yml").read_text())["resumed"]]


def _resume(run_dir: Path, steps: int = 350) -> int:
    return main(["train", "--resume", str(run_dir), "--env", DOT, "--steps", str(steps), "--no-progress"])


# -- item 1: a resume never deletes a checkpoint it could not read ------------------------------------------------


def test_the_checkpoint_before_the_newest_is_kept(trained):
    assert sorted(p.name for p in (trained / "checkpoints").glob("step_*")) == [BEFORE, NEWEST]


@pytest.mark.parametrize("damage", ["deleted", "empty", "truncated"])
def test_a_lost_or_broken_latest_json_resumes_from_the_newest_checkpoint(run, capsys, damage):
    pointer = run / "checkpoints" / "latest.json"
    if damage == "deleted":
        pointer.unlink()
    else:
        pointer.write_text("" if damage == "empty" else pointer.read_text()[:10])
    assert _resume(run) == 0
    err = capsys.readouterr().err
    assert ("is missing" if damage == "deleted" else "is unreadable") in err
    assert f"resuming from the newest complete checkpoint, {NEWEST}" in err and "starting it over" not in err
    assert _resumed_from(run) == [300]
    assert json.loads(pointer.read_text())["num_timesteps"] == 350


def test_an_unreadable_newest_checkpoint_is_kept_and_the_one_before_used(run, capsys):
    broken = run / "checkpoints" / NEWEST / "model.zip"
    damaged = broken.read_bytes()[:1000]
    broken.write_bytes(damaged)
    assert _resume(run) == 0
    err = capsys.readouterr().err
    aside = run / "checkpoints" / f"unreadable_{NEWEST}"
    assert f"checkpoint {run / 'checkpoints' / NEWEST} cannot be read" in err and f"kept as {aside}" in err
    assert _resumed_from(run) == [200]
    assert (aside / "model.zip").read_bytes() == damaged  # never pruned nor overwritten by the new step 300
    assert sorted(p.name for p in aside.iterdir()) == ["model.zip", "replay.npz", "state.json"]


def test_when_no_checkpoint_can_be_read_nothing_is_touched(run, capsys):
    for name in (NEWEST, BEFORE):
        (run / "checkpoints" / name / "replay.npz").write_bytes(b"PK\x03\x04 not a replay buffer")
    before = sorted(str(p.relative_to(run)) for p in run.rglob("*"))
    _error(capsys, ["train", "--resume", str(run), "--env", DOT], "no checkpoint can be read", NEWEST, BEFORE,
           "restore them from a copy")
    assert sorted(str(p.relative_to(run)) for p in run.rglob("*")) == before


# -- item 3: a run folder runs no code ----------------------------------------------------------------------------


def test_a_run_folder_env_import_path_is_never_imported_alone(run, tmp_path, monkeypatch, capsys, trained):
    marker = tmp_path / "marker"
    (tmp_path / "helpers.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\nEnv = None\n")
    monkeypatch.chdir(tmp_path)  # the cwd fallback of the env import would find helpers.py here
    shutil.copy(trained / "final_model.zip", run / "final_model.zip")
    config = yaml.safe_load((run / "config.yml").read_text())
    for env in ("helpers:Env", "this:x"):
        config["env"] = config["settings"]["env"] = env
        (run / "config.yml").write_text(yaml.safe_dump(config))
        fix = f"if you trust it, pass --env {env}"
        _error(capsys, ["eval", "--model", str(run), "--episodes", "1"], f"names the env '{env}', an import path", fix)
        _error(capsys, ["imagine", "--model", str(run), "--out", str(tmp_path / "strip.png")], "an import path", fix)
        _error(capsys, ["train", "--resume", str(run)], "an import path", fix)
    assert not marker.exists() and "this" not in sys.modules
    monkeypatch.chdir(ROOT)
    assert main(["eval", "--model", str(run), "--env", DOT, "--episodes", "1"]) == 0  # the user's own --env works


# -- item 4: one writer at a time ---------------------------------------------------------------------------------


@pytest.mark.slow  # a subprocess
def test_a_second_writer_is_refused_naming_the_holder_and_the_lock_goes_with_it(run, capsys):
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom vmbrl3_sb3.app.run_folder import RunLock\n"
                               f"RunLock({str(run)!r}).acquire()\nprint('held', flush=True)\ntime.sleep(120)"],
                              cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        config = (run / "config.yml").read_text()
        _error(capsys, ["train", "--resume", str(run), "--env", DOT],
               f"run folder {run} is in use by another vmbrl3 train (pid {holder.pid})", f"kill {holder.pid}")
        assert (run / "config.yml").read_text() == config and _resumed_from(run) == []
    finally:
        holder.kill()  # SIGKILL: the kernel drops its lock
        holder.wait()
    assert _resume(run) == 0 and _resumed_from(run) == [300]
    assert (run / LOCK).read_text() == ""  # released, its pid cleared
    with RunLock(run):
        pass


# -- item 8: eval while the training prunes checkpoints -----------------------------------------------------------


def test_eval_of_a_run_folder_while_its_training_prunes_the_checkpoint(run, monkeypatch, capsys):
    from vmbrl3_sb3 import VMBRL3

    load, calls = VMBRL3.load, []

    def load_after_a_newer_checkpoint(path, *args, **kwargs):
        if not calls:  # the training writes step 400 and prunes step 300 between resolving and reading it
            checkpoints = Path(path).parent.parent
            shutil.copytree(checkpoints / NEWEST, checkpoints / "step_000000400")
            (checkpoints / "latest.json").write_text(json.dumps({"dir": "step_000000400", "num_timesteps": 400}))
            shutil.rmtree(checkpoints / NEWEST)
        calls.append(Path(path).parent.name)
        return load(path, *args, **kwargs)

    monkeypatch.setattr(VMBRL3, "load", load_after_a_newer_checkpoint)
    assert main(["eval", "--model", str(run), "--env", DOT, "--episodes", "1"]) == 0
    assert calls == [NEWEST, "step_000000400"] and "return" in capsys.readouterr().out
