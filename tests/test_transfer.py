"""benchmarks/transfer.py on the tiny preset: fine-tuning lowers the held-out open-loop errors; the summary."""

import argparse

import gymnasium as gym
import numpy as np
import pytest

from benchmarks import transfer
from vmbrl3_sb3.agent.buffers import SequenceReplayBuffer

pytestmark = pytest.mark.slow  # a benchmark

TASK = "DMC-cartpole-balance"  # 1-dim actions


def _episodes(n: int, steps: int, seed: int) -> list[dict[str, np.ndarray]]:
    """Frames whose brightness follows the summed actions, reward = the action: learnable from the actions."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        actions = rng.uniform(-1, 1, (steps, 1)).astype(np.float32)
        level = np.concatenate([[0.0], np.cumsum(actions[:, 0])]) * 12 + 128
        frames = np.clip(level, 0, 255).astype(np.uint8)[:, None, None, None] * np.ones((1, 64, 64, 3), np.uint8)
        out.append({"frames": frames, "actions": actions, "rewards": actions[:, 0].copy()})
    return out


def test_fine_tuning_lowers_open_loop_errors_and_summaries_average_seeds(tiny_checkpoint):
    train, test = _episodes(4, 60, seed=0), _episodes(1, 60, seed=1)
    space = gym.spaces.Box(0, 255, (3, 64, 64), np.uint8)
    buffer = SequenceReplayBuffer(61, space, gym.spaces.Box(-1, 1, (1,), np.float32), device="cpu", seed=0)
    transfer.fill(buffer, test)
    assert buffer.num_frames == 61
    held_out = buffer.sample(8, 12)
    args = argparse.Namespace(pretrained={"conv_mae": str(tiny_checkpoint)}, size="tiny", batch_size=8,
                              batch_length=16, context=4, evals=[0, 40], autocast="off")  # float32: the
    # thresholds below were set for it; bf16 against float32 is the benchmark's own comparison (--autocast)
    runs = [transfer.run(TASK, "conv_mae", "vmbrl3", seed, train, held_out, args) for seed in (0, 1)]
    for result in runs:
        first, last = result["evals"]
        assert (first["updates"], last["updates"]) == (0, 40)
        assert last["reward_mse"] < 0.5 * first["reward_mse"]
        assert last["pixel_mse"] < first["pixel_mse"]
        assert first["copy_last_pixel_mse"] == pytest.approx(last["copy_last_pixel_mse"])  # the same windows
        assert result["pretrained"] == str(tiny_checkpoint) and result["update_seconds"] > 0
    curve = transfer.summarize(runs)[TASK]["conv_mae"]["vmbrl3"]["curve"]
    values = [r["evals"][1]["reward_mse"] for r in runs]
    assert curve[1]["seeds"] == 2 and curve[1]["reward_mse"] == pytest.approx(np.mean(values))
    assert curve[1]["reward_mse_std"] == pytest.approx(np.std(values, ddof=1))
