"""``vmbrl3 pack`` / ``vmbrl3 unpack``: a run carried without its replay's frames resumes as if it never moved."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from envs import DotEnv
from tiny_train import TINY_TRAIN

from vmbrl3_sb3.agent.buffers import SequenceReplayBuffer
from vmbrl3_sb3.app.cli import main
from vmbrl3_sb3.app.portable import CARRIED, CHECKPOINT, MANIFEST, RUN_FILES, pack, unpack
from vmbrl3_sb3.app.run_folder import RunFolderBusy, RunLock

RUN = "tests.envs-DotEnv_scratch_s0"
DOT = "tests.envs:DotEnv"
TINY = [*TINY_TRAIN, "--no-progress", "--env", DOT, "--pretrained", "none", "--eval-freq", "0"]
K = 150  # three of DotEnv's 50-step episodes: the checkpoint lies on an episode boundary
TIMING = ("time/fps", "time/time_elapsed")


def _rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "progress.csv", newline="") as f:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(f)]


def _weights(path: Path) -> dict[str, torch.Tensor]:
    from vmbrl3_sb3 import VMBRL3

    return {k: v for k, v in VMBRL3.load(path).policy.state_dict().items() if torch.is_tensor(v)}


def _replay(run_dir: Path, step: int) -> SequenceReplayBuffer:
    return SequenceReplayBuffer.load(run_dir / "checkpoints" / f"step_{step:09d}" / "replay.npz")


def _train(log_dir: Path, steps: int, *extra: str) -> Path:
    assert main(["train", *TINY, *extra, "--steps", str(steps), "--checkpoint-freq", str(K),
                 "--log-dir", str(log_dir)]) == 0
    return log_dir / RUN


@pytest.mark.parametrize("buffer_size", [5000, 130])  # the ring holds every frame / has wrapped (a partial oldest)
def test_carried_run_resumes_as_the_uninterrupted_one(tmp_path, buffer_size):
    size = ["-p", f"buffer_size={buffer_size}"]
    whole = _train(tmp_path / "a", 2 * K, *size)
    half = _train(tmp_path / "b", K, *size)
    bundle, carried = tmp_path / "bundle", tmp_path / "c" / RUN

    assert main(["pack", str(half), "--out", str(bundle), "--without", "final_model.zip"]) == 0
    manifest = json.loads((bundle / MANIFEST).read_text())
    original = _replay(half, K)
    frames = manifest["frames"]
    assert manifest["num_timesteps"] == K and frames["stored"] == original.num_frames
    assert frames["blanked"] + frames["kept"] == frames["stored"] and frames["blanked"] > 0
    assert (frames["kept"] > 0) == (buffer_size == 130)  # only a wrapped ring keeps frames (its oldest episode)
    assert not (bundle / RUN_FILES / "final_model.zip").exists() and (bundle / RUN_FILES / "config.yml").is_file()
    packed = (bundle / CHECKPOINT / "replay.npz").stat().st_size
    assert packed < 0.2 * (half / "checkpoints" / f"step_{K:09d}" / "replay.npz").stat().st_size

    assert main(["unpack", str(bundle), "--run", str(carried), "--env", DOT]) == 0
    restored = _replay(carried, K)
    assert np.array_equal(restored.observations, original.observations)
    assert np.array_equal(restored.rewards, original.rewards)
    record = json.loads((carried / CARRIED).read_text())[-1]
    assert record["frames_rendered"] == frames["blanked"] and record["frames_identical_fraction"] == 1.0
    assert record["reward_max_abs_diff"] == 0.0 and record["versions_differ"] == {}

    assert main(["train", "--resume", str(carried), "--env", DOT, "--steps", str(2 * K), "--no-progress"]) == 0
    assert _rows(carried) == _rows(whole) and any(int(r["time/total_timesteps"]) > K for r in _rows(whole))
    a, c = _weights(whole / "final_model.zip"), _weights(carried / "final_model.zip")
    assert a.keys() == c.keys() and all(torch.equal(a[k], c[k]) for k in a)


def test_unpack_stops_where_the_env_does_not_repeat(tmp_path):
    half = _train(tmp_path / "b", K)
    bundle = tmp_path / "bundle"
    pack(half, bundle)
    path = bundle / CHECKPOINT / "replay.npz"
    replay = SequenceReplayBuffer.load(path)
    paid = float(replay.rewards[0, 60])
    replay.rewards[0, 60] += 0.5  # a step of the second episode: as if the env had paid another reward
    replay.save(path, compress=True)
    with pytest.raises(ValueError, match="episode 1 of tests.envs:DotEnv does not repeat .*--allow-divergence"):
        unpack(bundle, tmp_path / "c", env=DOT)
    assert not (tmp_path / "c").exists() and not list(tmp_path.glob(".c.partial"))  # nothing half made

    record = unpack(bundle, tmp_path / "c", env=DOT, allow_divergence=True)
    assert record["episodes_diverged"] == 1 and record["episodes_rendered"] == 3
    assert record["reward_max_abs_diff"] == pytest.approx(0.5) and record["frames_identical_fraction"] == 1.0
    kept = _replay(tmp_path / "c", K)
    assert float(kept.rewards[0, 60]) == paid  # the re-simulation's reward, not the one it disagreed with


def test_pack_and_unpack_name_what_is_wrong(tmp_path):
    half = _train(tmp_path / "b", K)
    with pytest.raises(FileNotFoundError, match="not a vmbrl3 train run folder"):
        pack(tmp_path, tmp_path / "x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "file").write_text("")
    with pytest.raises(ValueError, match="--out .*full exists and is not an empty folder"):
        pack(half, tmp_path / "full")
    with RunLock(half), pytest.raises(RunFolderBusy, match="in use"):
        pack(half, tmp_path / "bundle")
    with pytest.raises(ValueError, match="is not a vmbrl3 pack bundle"):
        unpack(tmp_path / "full", tmp_path / "c")
    pack(half, tmp_path / "bundle")
    with pytest.raises(ValueError, match="an import path"):
        unpack(tmp_path / "bundle", tmp_path / "c")  # a run's import path is imported only when the user names it
    with pytest.raises(ValueError, match="--run .*full exists"):
        unpack(tmp_path / "bundle", tmp_path / "full", env=DOT)
    fresh = tmp_path / "fresh" / RUN
    assert main(["train", *TINY, "--steps", "40", "--checkpoint-freq", str(K), "--log-dir", str(fresh.parent)]) == 0
    for folder in (fresh / "checkpoints").glob("step_*"):
        for file in folder.iterdir():
            file.unlink()
        folder.rmdir()
    with pytest.raises(ValueError, match="no complete checkpoint to pack"):
        pack(fresh, tmp_path / "bundle2")


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["DMC-cheetah-run", "MW-drawer-open"])
def test_a_real_run_mid_episode_renders_back_identical(tmp_path, env_id):
    """Real MuJoCo physics and rendering, a checkpoint in the middle of an episode (500 and 250 steps long)."""
    args = [*TINY_TRAIN, "--no-progress", "--env", env_id, "--pretrained", "none", "--eval-freq", "0",
            "--steps", "120", "--checkpoint-freq", "60", "--log-dir", str(tmp_path / "runs")]
    assert main(["train", *args]) == 0
    run = tmp_path / "runs" / f"{env_id}_scratch_s0"
    step = json.loads((run / "checkpoints" / "latest.json").read_text())["num_timesteps"]
    pack(run, tmp_path / "bundle")
    record = unpack(tmp_path / "bundle", tmp_path / "carried")
    original, restored = _replay(run, step), _replay(tmp_path / "carried", step)
    assert record["frames_rendered"] == original.num_frames == step + 1 and record["frames_identical_fraction"] == 1.0
    assert np.array_equal(restored.observations, original.observations)


class _Recording(gym.Wrapper):
    """Keeps every action the env receives."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.received: list[np.ndarray] = []

    def step(self, action):
        self.received.append(np.array(action, dtype=np.float32, copy=True))
        return self.env.step(action)


def test_the_env_gets_exactly_the_action_the_replay_stores():
    """The premise of unpack: SB3's ``unscale_action`` of a stored action is what the env was given, bit for bit,
    for the prefill's random actions and for the actor's (also where the bounds make scaling round)."""
    from vmbrl3_sb3 import VMBRL3

    env = _Recording(DotEnv())
    env.action_space = gym.spaces.Box(-0.3, 2.7, (1,), np.float32)  # bounds whose scaling rounds
    model = VMBRL3(env, size="tiny", pretrained=None, seed=0, device="cpu", learning_starts=30, batch_size=2,
                   batch_length=8, pretrain_gradient_steps=1, encoder_warmup_steps=0, encoder_lr_warmup=0,
                   buffer_size=500)
    model.learn(120)
    replay = model.replay_buffer
    stored = np.concatenate([replay.actions[0, slots[1:]] for _, slots in replay.stored_episodes(0)])
    given = np.stack(model.env.envs[0].get_wrapper_attr("received"))
    assert len(given) == len(stored) == 120
    assert np.array_equal(model.policy.unscale_action(stored), given)
    for learning_starts in (0, 10**9):  # the actor's actions, then random ones
        pairs = [model._sample_action(learning_starts) for _ in range(1000)]
        sent, kept = np.concatenate([a for a, _ in pairs]), np.concatenate([b for _, b in pairs])
        assert np.array_equal(model.policy.unscale_action(kept), sent)
