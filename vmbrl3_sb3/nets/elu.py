"""ELU (alpha 1) as ``max(x, exp(min(x, 0)) - 1)``: the same function as ``torch.nn.ELU``, faster on CPUs.

``torch.nn.functional.elu`` computes ``expm1``, which some CPU builds run unvectorised (its cost:
``benchmarks/results/train_throughput_compare.json`` and the README's Benchmarks). ``exp(x) - 1`` differs from
``expm1(x)`` by at most 6e-8 in float32 (near 0); the gradient is ELU's own, from the output (``exp(x) = y + 1``
where x <= 0).
"""

from __future__ import annotations

import torch
from torch import nn


class _ELUFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        y = torch.exp(x.clamp(max=0)).sub_(1)
        torch.maximum(x, y, out=y)  # exp(x) - 1 >= x everywhere, and 0 < x where x > 0
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        (y,) = ctx.saved_tensors
        return torch.ops.aten.elu_backward(grad, 1.0, 1, 1, True, y)


def elu(x: torch.Tensor) -> torch.Tensor:
    """ELU with alpha 1, elementwise, any shape (first-order gradients)."""
    return _ELUFunction.apply(x)


class ELU(nn.Module):
    """Drop-in for ``nn.ELU()`` (alpha 1): no parameters, so checkpoints are unchanged."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return elu(x)
