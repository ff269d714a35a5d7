"""Evaluations do not disturb training: the imagination strip leaves the global random streams as they were."""

import numpy as np
import torch
from envs import DotEnv

from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.agent.imagine import imagination_strip


def test_the_imagination_strip_leaves_the_training_rng_as_it_was():
    model = VMBRL3(DotEnv(), size="tiny", pretrained=None, variant="scratch", buffer_size=1000, seed=0)
    torch.manual_seed(1234)
    expected = torch.rand(5)  # what training draws next when nothing runs in between
    torch.manual_seed(1234)
    strip = imagination_strip(model, DotEnv(), context=2, horizon=3, seed=7)
    assert torch.equal(torch.rand(5), expected)
    again = imagination_strip(model, DotEnv(), context=2, horizon=3, seed=7)
    assert strip.ndim == 3 and np.array_equal(strip, again)  # still seeded by its own seed
