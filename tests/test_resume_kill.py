"""Exact resume of ``vmbrl3 train``: a resumed run equals an uninterrupted one, a stop on SIGTERM / Ctrl-C checkpoints
at the end of the episode, and a SIGKILLed run resumes."""

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from tiny_train import TINY_TRAIN

from vmbrl3_sb3.agent.buffers import SequenceReplayBuffer
from vmbrl3_sb3.app.cli import main
from vmbrl3_sb3.app.run_folder import LOCK

pytestmark = pytest.mark.slow  # subprocesses killed and resumed

ROOT = Path(__file__).resolve().parent.parent
RUN = "tests.envs-DotEnv_scratch_s0"  # --pretrained none: a scratch run
DOT = "tests.envs:DotEnv"  # an import path: a resume names it with --env (a run folder's is never imported alone)
TINY = [*TINY_TRAIN, "--no-progress", "--env", "tests.envs:DotEnv", "--pretrained", "none", "--eval-freq", "0"]
K = 150  # a multiple of DotEnv's 50-step episodes and of train_freq 5: the checkpoint lies on an episode boundary
TIMING = ("time/fps", "time/time_elapsed")


def _rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "progress.csv", newline="") as f:
        return list(csv.DictReader(f))


def _final_state(run_dir: Path) -> dict:
    latest = json.loads((run_dir / "checkpoints" / "latest.json").read_text())
    return json.loads((run_dir / "checkpoints" / latest["dir"] / "state.json").read_text())


def _tensors(path: Path) -> dict[str, torch.Tensor]:
    from vmbrl3_sb3 import VMBRL3

    model = VMBRL3.load(path)
    return {k: v for k, v in model.policy.state_dict().items() if torch.is_tensor(v)}


def test_resume_equals_uninterrupted(tmp_path):
    a_dir, b_dir = tmp_path / "a", tmp_path / "b"
    assert main(["train", *TINY, "--steps", str(2 * K), "--checkpoint-freq", str(K), "--log-dir", str(a_dir)]) == 0
    assert main(["train", *TINY, "--steps", str(K), "--checkpoint-freq", str(K), "--log-dir", str(b_dir)]) == 0
    a_run, b_run = a_dir / RUN, b_dir / RUN
    assert _final_state(b_run)["at_episode_boundary"] and _final_state(b_run)["num_timesteps"] == K
    assert main(["train", "--resume", str(b_run), "--env", DOT, "--steps", str(2 * K), "--no-progress"]) == 0

    a_rows, b_rows = _rows(a_run), _rows(b_run)
    assert len(a_rows) == len(b_rows) and any(int(r["time/total_timesteps"]) > K for r in a_rows)
    for a_row, b_row in zip(a_rows, b_rows, strict=True):
        assert {k: v for k, v in a_row.items() if k not in TIMING} == {k: v for k, v in b_row.items()
                                                                      if k not in TIMING}
    a_state, b_state = _final_state(a_run), _final_state(b_run)
    losses = {k: v for k, v in a_state["logger"]["pending"]["values"].items() if k.startswith("train/")}
    assert losses and losses == {k: b_state["logger"]["pending"]["values"][k] for k in losses}  # the last update's
    assert a_state["rng"] == b_state["rng"] and a_state["n_updates"] == b_state["n_updates"] > 0
    a_weights, b_weights = _tensors(a_run / "final_model.zip"), _tensors(b_run / "final_model.zip")
    assert a_weights.keys() == b_weights.keys()
    assert all(torch.equal(a_weights[k], b_weights[k]) for k in a_weights)
    last = f"step_{2 * K:09d}"
    buffers = [SequenceReplayBuffer.load(r / "checkpoints" / last / "replay.npz") for r in (a_run, b_run)]
    assert buffers[0].num_frames == buffers[1].num_frames == 2 * K + 2 * K // 50
    assert np.array_equal(buffers[0].observations, buffers[1].observations)
    assert np.array_equal(buffers[0].actions, buffers[1].actions)


def _check_opens(path: Path) -> None:
    """Open ``path`` by its kind; raises if it is corrupt."""
    name = path.name
    if name.endswith(".zip"):
        with zipfile.ZipFile(path) as zf:
            assert zf.testzip() is None, path
    elif name.endswith(".npz"):
        with np.load(path, allow_pickle=False) as data:
            for key in data.files:
                data[key]  # noqa: B018 (reading checks the CRC)
    elif name.endswith(".json"):
        json.loads(path.read_text())
    elif name.endswith((".yml", ".yaml")):
        assert isinstance(yaml.safe_load(path.read_text()), dict), path
    elif name.endswith(".csv"):
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        assert all(len(row) == len(rows[0]) for row in rows), path  # empty before the first dump
    elif name.startswith("events.out.tfevents."):
        assert path.stat().st_size > 0, path
    elif name == LOCK:
        assert path.read_text() == "" or path.read_text().strip().isdigit(), path  # empty, or the holder's pid
    else:
        raise AssertionError(f"unexpected file in the run folder: {path}")


def _signal_after_checkpoint(tmp_path: Path, sig: int, n_envs: int = 1) -> int:
    """Start ``vmbrl3 train`` (400 steps, a checkpoint per 100), send ``sig`` after the first; its exit code.

    With ``n_envs`` > 1 the signal goes to the whole process group, as Ctrl-C in a terminal does."""
    log_dir, run_dir = tmp_path / "runs", tmp_path / "runs" / RUN
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path}  # this checkout, not another install
    args = [sys.executable, "-m", "vmbrl3_sb3.app.cli", "train", *TINY, "--steps", "400", "--checkpoint-freq", "100",
            "--log-dir", str(log_dir), "--n-envs", str(n_envs)]
    pointer = run_dir / "checkpoints" / "latest.json"
    with open(tmp_path / "train.log", "wb") as out:
        process = subprocess.Popen(args, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
                                   preexec_fn=_own_group_default_sigint)
        try:
            deadline = time.monotonic() + 120
            while not pointer.is_file() and process.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert pointer.is_file(), (tmp_path / "train.log").read_text()
            time.sleep(1.0)  # well past the checkpoint, inside the next rollouts
            assert process.poll() is None, "the run ended before it got the signal"
            if n_envs > 1:
                os.killpg(process.pid, sig)
            else:
                process.send_signal(sig)
            return process.wait(60)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()


def _own_group_default_sigint() -> None:
    os.setpgrp()
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig, code, n_envs",
                         [(signal.SIGTERM, 143, 1), (signal.SIGINT, 130, 1), (signal.SIGINT, 130, 2)])
def test_sigterm_and_ctrl_c_checkpoint_at_the_episode_end_and_stop_with_a_resume_hint(tmp_path, sig, code, n_envs):
    """With 2 envs (subprocess workers) Ctrl-C reaches the workers too: they ignore it, so the run still trains on."""
    assert _signal_after_checkpoint(tmp_path, sig, n_envs) == code
    log = (tmp_path / "train.log").read_text()
    name = signal.Signals(sig).name
    assert f"vmbrl3 train: {name}: training on to the end of the current episode" in log
    hint = re.search(rf"`vmbrl3 train --resume {re.escape(str(tmp_path / 'runs' / RUN))} --env {DOT}` continues from "
                     r"step (\d+)",
                     log)
    assert hint is not None and "Traceback" not in log
    step = int(hint.group(1))
    assert step > 100 and step % (50 * n_envs) == 0  # a checkpoint of its own, at the end of the episode it was in
    run_dir = tmp_path / "runs" / RUN
    assert _final_state(run_dir)["num_timesteps"] == step and _final_state(run_dir)["at_episode_boundary"]
    assert not (run_dir / "final_model.zip").exists()


def _signal_at_step(monkeypatch, step: int, signals: int) -> None:
    """Make the run send itself ``signals`` SIGTERMs in its first gradient update at or after agent step ``step``
    (once per test)."""
    from vmbrl3_sb3 import VMBRL3

    update, sent = VMBRL3.train, []

    def train(self, *args, **kwargs):
        if self.num_timesteps >= step and not sent:
            sent.append(self.num_timesteps)
            for _ in range(signals):
                os.kill(os.getpid(), signal.SIGTERM)
        return update(self, *args, **kwargs)

    monkeypatch.setattr(VMBRL3, "train", train)


def test_first_sigterm_trains_to_the_episode_end_then_resume_finishes(tmp_path, monkeypatch, capfd):
    run_dir = tmp_path / RUN
    _signal_at_step(monkeypatch, 120, signals=1)  # DotEnv's episodes end at 150, 200, ...
    args = ["train", *TINY, "--steps", "400", "--checkpoint-freq", "100", "--log-dir", str(tmp_path)]
    assert main(args) == 143
    err = capfd.readouterr().err
    assert "SIGTERM: training on to the end of the current episode" in err
    assert "(`--resume` then goes on from step 100)" in err
    state = _final_state(run_dir)
    assert state["num_timesteps"] == 150 and state["at_episode_boundary"]  # not 100 (the periodic one) nor 400
    assert not (run_dir / "final_model.zip").exists()
    assert main(["train", "--resume", str(run_dir), "--env", DOT, "--no-progress"]) == 0
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    assert [r["from"] for r in config["resumed"]] == [150] and _final_state(run_dir)["num_timesteps"] == 400


def test_second_sigterm_stops_at_once(tmp_path, monkeypatch, capfd):
    _signal_at_step(monkeypatch, 120, signals=2)
    args = ["train", *TINY, "--steps", "400", "--checkpoint-freq", "100", "--log-dir", str(tmp_path)]
    assert main(args) == 143
    assert f"`vmbrl3 train --resume {tmp_path / RUN} --env {DOT}` continues from step 100" in capfd.readouterr().err
    assert _final_state(tmp_path / RUN)["num_timesteps"] == 100  # the periodic checkpoint; no new one


def test_sigkill_then_resume(tmp_path):
    run_dir = tmp_path / "runs" / RUN
    pointer = run_dir / "checkpoints" / "latest.json"
    assert _signal_after_checkpoint(tmp_path, signal.SIGKILL) == -signal.SIGKILL
    latest = json.loads(pointer.read_text())
    step, folder = latest["num_timesteps"], run_dir / "checkpoints" / latest["dir"]
    assert step >= 100 and step % 50 == 0  # on an episode boundary
    assert not (run_dir / "final_model.zip").exists()
    state = json.loads((folder / "state.json").read_text())
    assert state["num_timesteps"] == step and state["at_episode_boundary"]
    replay = SequenceReplayBuffer.load(folder / "replay.npz")  # loaded before the resume prunes it
    assert replay.num_frames == step + int(replay._episodes.sum()) and int(replay._episodes.sum()) == step // 50
    assert not replay._in_episode.any()
    for path in run_dir.rglob("*"):
        if path.is_file() and not path.name.endswith(".tmp"):
            _check_opens(path)

    assert main(["train", "--resume", str(run_dir), "--env", DOT, "--no-progress"]) == 0
    from vmbrl3_sb3 import VMBRL3

    model = VMBRL3.load(run_dir / "final_model.zip")
    assert model.num_timesteps == 400
    config = yaml.safe_load((run_dir / "config.yml").read_text())
    assert [r["from"] for r in config["resumed"]] == [step]
    steps = [int(r["time/total_timesteps"]) for r in _rows(run_dir)]
    assert steps == sorted(steps) and steps[-1] == 400 and any(s > step for s in steps)
    assert json.loads(pointer.read_text())["num_timesteps"] == 400
    files = [p for p in run_dir.rglob("*") if p.is_file()]
    assert not [p for p in files if p.name.endswith(".tmp")]
    for path in files:
        _check_opens(path)


@pytest.fixture(autouse=True)
def _repo_importable(monkeypatch):
    """``tests.envs:DotEnv`` imports from the repository root."""
    monkeypatch.chdir(ROOT)
    monkeypatch.syspath_prepend(str(ROOT))
