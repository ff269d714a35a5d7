"""The open-loop errors (vmbrl3_sb3.pretraining.open_loop) that pretrain validates and benchmarks/open_loop.py
reports: the point predictions compared with copying the last frame."""

import pytest
import torch

from vmbrl3_sb3.agent.world_model import TaskAgnosticModel
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.pretraining.open_loop import CONTEXT, HORIZON, open_loop_errors


def test_predictive_mean_beats_the_average_sample_and_a_still_video_is_copied_exactly():
    torch.manual_seed(0)
    model = TaskAgnosticModel(16, 32, get_preset("tiny")).eval()
    still = torch.randn(3, 1, 16, 32).expand(3, CONTEXT + HORIZON + 10, 16, 32)  # longer windows are cut
    result = open_loop_errors(model, still.contiguous(), samples=4)
    assert set(result) == {"sample", "mode", "mean", "copy_last", "posterior"}
    assert result["copy_last"] == 0.0
    assert result["mean"] <= result["sample"]  # the mean's error is at most the samples' average (Jensen)
    assert result["mode"] > 0 and result["posterior"] > 0  # an untrained model reconstructs nothing


def test_the_horizon_is_what_follows_the_context():
    """Predictions of a model that copies perfectly vs a moving video: only the HORIZON frames after CONTEXT count."""
    torch.manual_seed(0)
    model = TaskAgnosticModel(16, 32, get_preset("tiny")).eval()
    ramp = torch.arange(CONTEXT + HORIZON + 10, dtype=torch.float32)[None, :, None, None].expand(2, -1, 16, 32)
    copy = open_loop_errors(model, ramp.contiguous(), samples=2)["copy_last"]
    expected = torch.arange(1, HORIZON + 1, dtype=torch.float32).pow(2).mean().item()  # frame t - frame 4
    assert copy == expected
    short = open_loop_errors(model, ramp[:, :8].contiguous(), samples=2)["copy_last"]  # 5 context, 3 predicted
    assert short == torch.tensor([1.0, 4.0, 9.0]).mean().item()


def test_the_benchmark_says_beats_copy_last_only_when_the_paired_interval_is_below_zero():
    from benchmarks.open_loop import against_copy_last
    from vmbrl3_sb3.pretraining.open_loop import open_loop_window_errors

    model = TaskAgnosticModel(16, 32, get_preset("tiny")).eval()
    video = torch.randn(6, CONTEXT + HORIZON, 16, 32)
    torch.manual_seed(0)
    errors = open_loop_window_errors(model, video, samples=2)
    assert all(value.shape == (6,) for value in errors.values())
    torch.manual_seed(0)  # the same draws: the scalars are the windows' means
    assert open_loop_errors(model, video, samples=2) == pytest.approx({k: v.mean().item() for k, v in errors.items()})
    copy = torch.tensor([0.50, 0.40, 0.60, 0.50])
    better = against_copy_last({"mean": copy - 0.1, "copy_last": copy})
    assert better["beats_copy_last"] and better["mean_minus_copy_last"] == pytest.approx(-0.1)
    noisy = against_copy_last({"mean": copy + torch.tensor([-0.2, 0.2, -0.2, 0.15]), "copy_last": copy})
    low, high = noisy["mean_minus_copy_last_ci95"]
    assert low < 0 < high and not noisy["beats_copy_last"]  # below on average, but not reliably
