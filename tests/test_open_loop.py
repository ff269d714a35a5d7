"""benchmarks/open_loop.py: the point predictions compared with copying the last frame."""

import pytest
import torch

from benchmarks import open_loop
from vmbrl3_sb3.agent.world_model import TaskAgnosticModel
from vmbrl3_sb3.common.presets import get_preset

pytestmark = pytest.mark.slow  # a benchmark


def test_predictive_mean_beats_the_average_sample_and_a_still_video_is_copied_exactly():
    torch.manual_seed(0)
    model = TaskAgnosticModel(64, 32, get_preset("tiny")).eval()
    still = torch.randn(3, 1, 64, 32).expand(3, open_loop.CONTEXT + open_loop.HORIZON, 64, 32)
    result = open_loop.errors(model, still.contiguous(), samples=4)
    assert set(result) == {"sample", "mode", "mean_of_4", "copy_last"}
    assert result["copy_last"] == 0.0
    assert result["mean_of_4"] <= result["sample"]  # the mean's error is at most the samples' average (Jensen)
    assert result["mode"] > 0
