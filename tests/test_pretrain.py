"""Pre-training (stages 1 and 2) at the tiny preset: end to end, learning, resuming, DDP, the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vmbrl3_sb3.agent.world_model import TaskAgnosticModel
from vmbrl3_sb3.common.checkpoint import load_pretrained
from vmbrl3_sb3.common.io import atomic_save_npz
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.nets import make_encoder
from vmbrl3_sb3.pretraining.collect import collect_metaworld
from vmbrl3_sb3.pretraining.pretrain import _param_hash, main, pretrain
from vmbrl3_sb3.pretraining.pretrain_config import PretrainConfig

pytestmark = pytest.mark.filterwarnings("ignore:Constant.*may be too high")  # metaworld's scripted policies
FAST = ["--size", "tiny", "--seq-len", "8", "--batch-size1", "8", "--batch-size2", "2", "--eval-batches", "1"]


def bouncing(length: int, seed: int, size: int = 64) -> np.ndarray:
    """(length, size, size, 3) uint8: a colored square bouncing on a dark background (learnable dynamics)."""
    rng = np.random.default_rng(seed)
    frames = np.full((length, size, size, 3), 30, np.uint8)
    color, pos, vel = rng.integers(100, 256, 3), rng.integers(0, size - 16, 2), rng.choice([-3, 3], 2)
    for t in range(length):
        frames[t, pos[0] : pos[0] + 16, pos[1] : pos[1] + 16] = color
        pos = pos + vel
        for i in range(2):
            if not 0 <= pos[i] <= size - 16:
                vel[i], pos[i] = -vel[i], np.clip(pos[i], 0, size - 16)
    return frames


@pytest.fixture(scope="module")
def squares(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("squares")
    for i in range(6):
        atomic_save_npz(root / f"ep{i}.npz", frames=bouncing(24, i))
    return root


@pytest.fixture(scope="module")
def metaworld_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("mw")
    collect_metaworld(root, ["reach"], exclude=["drawer-open"], cameras=["corner2", "corner3"],
                      episodes_per_task=2, max_frames=30, progress=False)
    return root


def config(data: Path, out: Path, **kwargs) -> PretrainConfig:
    base = dict(size="tiny", seq_len=8, batch_size1=8, batch_size2=2, eval_batches=1, log_every=1000,
                eval_every=0, log_dir=str(out.parent / f"{out.stem}_logs"))
    return PretrainConfig(data=str(data), out=str(out), **{**base, **kwargs})


def weights(path: Path) -> dict[str, torch.Tensor]:
    ckpt = load_pretrained(path)
    return {**{f"e.{k}": v for k, v in ckpt.encoder.items()}, **{f"w.{k}": v for k, v in ckpt.task_agnostic.items()}}


def assert_same(a: Path, b: Path) -> None:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for key in wa:
        assert torch.equal(wa[key], wb[key]), key


def test_collect_then_pretrain(metaworld_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "tiny.safetensors"
    main(["--data", str(metaworld_dir), "--out", str(out), "--steps", "3", "--log-dir", str(tmp_path / "logs"), *FAST])
    ckpt = load_pretrained(out)
    assert ckpt.config["size"] == "tiny" and ckpt.config["encoder"] == "conv_mae" and ckpt.task_agnostic
    info = ckpt.info
    assert info["stages"]["1"]["steps"] == 3 and info["stages"]["2"]["steps"] == 3
    assert {"val_mae_loss", "val_tf_loss", "val_open_loop_mse", "val_open_loop_mse_mode", "val_open_loop_mse_mean",
            "val_open_loop_mse_copy_last", "val_open_loop_mse_posterior"} <= info["val"].keys()
    data = info["data"]
    assert data["videos"] == 4 and data["frames"] == 4 * 16 and data["tasks"] == ["reach"]
    assert data["cameras"] == ["corner2", "corner3"] and data["held_out_tasks"] == ["drawer-open"]
    assert data["split"]["val_videos"] == 2  # both cameras of the held-out rollout
    assert "vmbrl3_sb3.pretraining.pretrain" in info["command"] and "--steps 3" in info["command"]
    assert (tmp_path / "logs" / "mae_recon.png").is_file()
    assert (tmp_path / "logs" / "open_loop.png").is_file()
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "logs").iterdir())
    # stage 2 alone from the stage-1-and-2 checkpoint
    out2 = tmp_path / "stage2.safetensors"
    main(["--data", str(metaworld_dir), "--out", str(out2), "--stage", "2", "--init", str(out), "--steps", "2",
          "--log-dir", str(tmp_path / "logs2"), "--seq-len", "8", "--batch-size", "2", "--eval-batches", "1"])
    info2 = load_pretrained(out2).info
    assert load_pretrained(out2).config["size"] == "tiny" and info2["init"]["path"] == str(out)
    assert info2["stages"]["1"]["steps"] == 3 and info2["stages"]["2"]["steps"] == 2


def test_losses_fall(squares: Path, tmp_path: Path) -> None:
    out = tmp_path / "learn.safetensors"
    pretrain(config(squares, out, steps=120, lr1=1e-3, lr2=1e-3, warmup=10, batch_size1=16, batch_size2=4,
                    eval_batches=2, val_fraction=0.3))
    stages = load_pretrained(out).info["stages"]
    mae, wm = stages["1"], stages["2"]
    assert mae["val"]["val_mae_loss"] < 0.5 * mae["val_init"]["val_mae_loss"]
    assert wm["val"]["val_tf_rep_loss"] < 0.3 * wm["val_init"]["val_tf_rep_loss"]
    for key in ("val_open_loop_mse", "val_open_loop_mse_mode", "val_open_loop_mse_mean", "val_open_loop_mse_posterior"):
        assert wm["val"][key] < 0.5 * wm["val_init"][key]


def test_resume_equals_uninterrupted(squares: Path, tmp_path: Path) -> None:
    """Stopped twice (inside stage 1, then inside stage 2) and rerun: the same weights as one run."""
    whole = tmp_path / "whole.safetensors"
    pretrain(config(squares, whole, steps=6, checkpoint_every=2))
    parts = tmp_path / "parts.safetensors"
    state = tmp_path / "parts.safetensors.state.pt"
    partial = tmp_path / "parts.partial.safetensors"
    assert pretrain(config(squares, parts, steps=6, checkpoint_every=2, stop_after=4)) is None
    saved = torch.load(state, weights_only=True)
    assert (saved["phase"], saved["step"]) == (0, 4) and not parts.exists()
    stopped = load_pretrained(partial)  # the weights so far load like a checkpoint; stage 1: no world model yet
    assert stopped.info["partial"] == {"phase": "mae", "step": 4, "steps": 6, "total_step": 4}
    assert stopped.task_agnostic == {} and stopped.encoder
    assert pretrain(config(squares, parts, steps=6, checkpoint_every=2, stop_after=4)) is None
    saved = torch.load(state, weights_only=True)
    assert (saved["phase"], saved["step"]) == (1, 2)
    stopped = load_pretrained(partial)
    assert stopped.info["partial"] == {"phase": "wm", "step": 2, "steps": 6, "total_step": 8}
    assert stopped.task_agnostic
    assert pretrain(config(squares, parts, steps=6, checkpoint_every=2)) == parts
    assert not partial.exists()  # gone with the complete checkpoint
    assert_same(whole, parts)
    assert pretrain(config(squares, parts, steps=6)) == parts  # complete: nothing to do
    with pytest.raises(ValueError, match="--no-resume"):
        pretrain(config(squares, parts, steps=6, batch_size1=4))


def test_longer_rerun_continues(squares: Path, tmp_path: Path) -> None:
    """A finished stage-1 run rerun with more --steps trains on, as if it had been asked for them at once."""
    once, twice = tmp_path / "once.safetensors", tmp_path / "twice.safetensors"
    pretrain(config(squares, once, stage="1", steps=5))
    pretrain(config(squares, twice, stage="1", steps=3))
    assert pretrain(config(squares, twice, stage="1", steps=5)) == twice
    assert_same(once, twice)
    assert load_pretrained(twice).info["stages"]["1"]["steps"] == 5
    pretrain(config(squares, twice, stage="1", steps=2, resume=False))  # start over
    assert load_pretrained(twice).info["stages"]["1"]["steps"] == 2


@pytest.mark.slow  # a subprocess
def test_ctrl_c_saves_state(squares: Path, tmp_path: Path) -> None:
    """The first SIGINT stops after the current step with the training state saved; a rerun resumes."""
    out = tmp_path / "sig.safetensors"
    cmd = [sys.executable, "-m", "vmbrl3_sb3.pretraining.pretrain", "--data", str(squares), "--out", str(out),
           "--stage", "1",
           "--steps", "100000", "--log-every", "5", "--log-dir", str(tmp_path / "logs"), *FAST]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout:
        if "[mae] step 5 train" in line:
            break
    proc.send_signal(signal.SIGINT)
    rest = proc.communicate(timeout=60)[0]
    assert proc.returncode == 130 and "stopped at mae step" in rest, rest  # not 0: `pretrain && train` stops here
    saved = torch.load(tmp_path / "sig.safetensors.state.pt", weights_only=True)
    assert saved["step"] >= 5 and not out.exists()
    assert pretrain(config(squares, out, stage="1", steps=saved["step"] + 2)) == out
    assert load_pretrained(out).info["stages"]["1"]["steps"] == saved["step"] + 2


def test_sigterm_to_vmbrl3_pretrain_exits_143_with_a_resumable_state(squares, tmp_path, monkeypatch, capsys):
    """In stage 2, so that stage 1's end is in the state too; the rerun finishes from it."""
    from vmbrl3_sb3.app.cli import main as cli
    from vmbrl3_sb3.pretraining.pretrain import Pretrainer

    update, sent = Pretrainer._update, []

    def update_then_sigterm(self, module, opt, x, prefix):
        if prefix == "wm_" and self.step == 1 and not sent:
            sent.append(self.step)
            os.kill(os.getpid(), signal.SIGTERM)
        return update(self, module, opt, x, prefix)

    monkeypatch.setattr(Pretrainer, "_update", update_then_sigterm)
    out = tmp_path / "term.safetensors"
    argv = ["pretrain", "--data", str(squares), "--out", str(out), "--steps", "3", "--eval-every", "0",
            "--log-dir", str(tmp_path / "logs"), *FAST]
    assert cli(argv) == 143
    assert "stopped at wm step 2" in capsys.readouterr().out and not out.exists()
    saved = torch.load(tmp_path / "term.safetensors.state.pt", weights_only=True)
    assert (saved["phase"], saved["step"]) == (1, 2)
    assert cli(argv) == 0 and load_pretrained(out).info["stages"]["2"]["steps"] == 3


@pytest.mark.parametrize(("encoder", "interleave"), [("cnn", False), ("mae", True)])
def test_encoders_and_interleave(squares: Path, tmp_path: Path, encoder: str, interleave: bool) -> None:
    out = tmp_path / "x.safetensors"
    pretrain(config(squares, out, encoder=encoder, interleave=interleave, steps=2, workers=1))
    ckpt = load_pretrained(out)
    assert ckpt.config["encoder"] == encoder
    stages = ckpt.info["stages"]
    assert list(stages) == (["1+2"] if interleave else ["1", "2"])
    assert stages["1+2" if interleave else "1"]["mask_ratio"] == (0.0 if encoder == "cnn" else 0.75)
    assert all(stage["steps"] == 2 for stage in stages.values())
    assert "val_tf_loss" in ckpt.info["val"]


@pytest.mark.slow  # a subprocess
def test_ddp_two_processes(metaworld_dir: Path, tmp_path: Path) -> None:
    """torchrun with 2 CPU processes (gloo): both ranks end with the same parameters, only rank 0 writes."""
    out, dump = tmp_path / "ddp.safetensors", tmp_path / "dump"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "vmbrl3_sb3.pretraining.pretrain", "--data", str(metaworld_dir), "--out", str(out), "--steps", "3",
           "--log-dir", str(tmp_path / "logs"), "--debug-dump", str(dump), "--checkpoint-every", "2",
           *FAST]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    ranks = [json.loads((dump / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["hash"] == ranks[1]["hash"] and ranks[0]["step"] == 6
    ckpt = load_pretrained(out)
    assert ckpt.info["world_size"] == 2
    preset = get_preset("tiny")
    encoder = make_encoder("conv_mae", preset)
    encoder.load_state_dict(ckpt.encoder)
    wm = TaskAgnosticModel(encoder.num_tokens, encoder.token_dim, preset)
    wm.load_state_dict(ckpt.task_agnostic)
    assert _param_hash(encoder, wm) == ranks[0]["hash"]
    assert result.stdout.count("wrote ") == 1  # rank 0 alone writes and logs


@pytest.mark.slow  # a subprocess
def test_cli_help_and_errors(squares: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    result = subprocess.run([sys.executable, "-m", "vmbrl3_sb3.pretraining.pretrain", "--help"], capture_output=True,
                            text=True)
    assert result.returncode == 0 and "--interleave" in result.stdout and "torchrun" in result.stdout
    out = str(tmp_path / "x.safetensors")
    for args, message in [
        (["--stage", "2", "--steps", "2"], "--init"),
        (["--steps", "2", "--batch-size", "4"], "ambiguous"),
        (["--stage", "1"], "--steps"),
    ]:
        with pytest.raises(SystemExit) as err:
            main(["--data", str(squares), "--out", out, *args])
        assert err.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--data", str(tmp_path / "nothing"), "--out", out, "--steps", "1"])
    assert "vmbrl3 collect" in capsys.readouterr().err
