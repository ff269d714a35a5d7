"""The optimizer every network of the agent uses."""

from __future__ import annotations

from collections.abc import Iterable

import torch


def adam(params: Iterable[torch.nn.Parameter], lr: float, eps: float) -> torch.optim.Adam:
    """Adam with PyTorch's fused kernel (CPU and CUDA): one kernel over all tensors instead of a loop of small
    ops per parameter; the same update rule."""
    return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
