"""APV's video-based intrinsic bonus: novelty of the task-agnostic state among recent ones.

The public APV and VMBRL3 code add ``beta`` times this bonus to the reward the world model's reward head
learns to predict, so the actor, which maximises imagined rewards, is drawn to novel states. The bonus of a
frame is the mean distance, after a fixed random projection, from its task-agnostic feature (h_tf, z_tf)
averaged over a window of ``window`` frames to its ``k`` nearest neighbours in a FIFO queue of the last
``queue_size`` such features, divided by a running mean of its magnitude (DreamerV2's ``StreamNorm``).
"""

from __future__ import annotations

import torch
from torch import nn


class IntrinsicBonus(nn.Module):
    """k-NN novelty of windowed task-agnostic features: (B, T, F) -> bonus (B, T - window + 1).

    Its queue, projection and normaliser are buffers: they are saved with the agent and a loaded agent
    goes on with the same queue.

    :param feat_dim: F, size of the task-agnostic feature.
    :param k: neighbours averaged (APV: 16).
    :param window: frames averaged before the projection (APV: 5).
    :param queue_size: features remembered (APV: 4096).
    :param dim: projection size (APV: 128).
    :param momentum: of the running magnitude that normalises the bonus (APV: 0.99).
    """

    def __init__(
        self, feat_dim: int, k: int = 16, window: int = 5, queue_size: int = 4096, dim: int = 128,
        momentum: float = 0.99,
    ) -> None:
        super().__init__()
        self.k, self.window, self.momentum = k, window, momentum
        generator = torch.Generator().manual_seed(0)
        self.register_buffer("projection", torch.randn(feat_dim, dim, generator=generator) / dim)
        self.register_buffer("queue", torch.zeros(queue_size, dim))
        self.register_buffer("filled", torch.zeros((), dtype=torch.long))
        self.register_buffer("magnitude", torch.ones(()))

    @torch.no_grad()
    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """Push the batch's windowed features into the queue and return their normalised bonus (B, T')."""
        batch, steps = feat.shape[:2]
        if steps < self.window:
            raise ValueError(f"the intrinsic bonus averages {self.window} frames: sequences of {steps} are too short")
        windows = feat.float().unfold(1, self.window, 1).mean(-1)  # (B, T', F)
        codes = (windows @ self.projection).flatten(0, 1)  # (B * T', dim)
        size = self.queue.shape[0]
        n = min(len(codes), size)
        self.queue.copy_(torch.cat([codes[:n], self.queue[: size - n]]))
        self.filled.copy_(torch.clamp(self.filled + n, max=size))
        queue = self.queue[: int(self.filled)]
        dist = torch.cdist(codes, queue)
        bonus = dist.topk(min(self.k, len(queue)), dim=1, largest=False).values.mean(1)
        self.magnitude.mul_(self.momentum).add_((1 - self.momentum) * bonus.abs().mean())
        return (bonus / self.magnitude.clamp_min(1e-8)).view(batch, -1)
