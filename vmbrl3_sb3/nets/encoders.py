"""The visual encoder interface (ConvMAE, plain-patch MAE, DreamerV2 CNN); :func:`~vmbrl3_sb3.nets.make_encoder`
builds one.

The world model and the pre-training code only see :class:`Encoder`: images in, tokens out
(``features``), plus a reconstruction loss for stage 1 (``loss``) and pictures for inspection
(``reconstruct``).
"""

from __future__ import annotations

import abc

import torch
from torch import Tensor, nn

# Pixels are scaled to [0, 1], then shifted and scaled by these fixed numbers so that inputs and
# reconstruction targets are roughly zero-mean with unit-ish variance (a fixed std instead of
# per-dataset statistics keeps checkpoints independent of the data they were trained on).
PIXEL_MEAN = 0.5
PIXEL_STD = 0.25
CPU_FEATURE_CHUNK = 128
"""Frames per forward pass of :meth:`Encoder.features` on the CPU."""

ENCODER_KINDS = ("conv_mae", "mae", "cnn")


def check_mask_ratio(mask_ratio: float) -> float:
    """Return ``mask_ratio`` as a float, raising ValueError unless 0 <= m < 1."""
    mask_ratio = float(mask_ratio)
    if not 0.0 <= mask_ratio < 1.0:
        raise ValueError(f"mask_ratio must be in [0, 1), got {mask_ratio}")
    return mask_ratio


class Encoder(nn.Module, abc.ABC):
    """Base class of every visual encoder: images (N, 3, H, W) in [0, 255] -> tokens (N, L, D).

    :attr kind: "conv_mae", "mae" or "cnn".
    :attr num_tokens: L, tokens per image at ``mask_ratio=0``.
    :attr token_dim: D, the width of each token.
    :attr image_size: H = W expected at the input.
    """

    kind: str
    num_tokens: int
    token_dim: int
    image_size: int

    def normalize(self, images: Tensor) -> Tensor:
        """Check the shape and map uint8/float pixels in [0, 255] to ``(x / 255 - 0.5) / 0.25``.

        :param images: (N, 3, H, W) with H = W = ``image_size``.
        :return: float32 (N, 3, H, W), channels-last in memory.
        """
        size = self.image_size
        if images.dim() != 4 or tuple(images.shape[1:]) != (3, size, size):
            raise ValueError(
                f"{self.kind} encoder expects images of shape (N, 3, {size}, {size}) "
                f"(channel-first, values in [0, 255]), got {tuple(images.shape)}"
            )
        # One multiply and one in-place subtract on a fresh tensor (never on the caller's), channels-last:
        # the conv stems run ~30% faster on the CPU with NHWC inputs (same values).
        images = images.contiguous(memory_format=torch.channels_last)
        return (images * (1.0 / (255.0 * PIXEL_STD))).sub_(PIXEL_MEAN / PIXEL_STD).float()

    @staticmethod
    def denormalize(pixels: Tensor) -> Tensor:
        """Inverse of :meth:`normalize` (up to the 255 scale), clamped to [0, 1]."""
        return (pixels * PIXEL_STD + PIXEL_MEAN).clamp(0.0, 1.0)

    def features(self, images: Tensor) -> Tensor:
        """Unmasked tokens for the world model: (..., 3, H, W) -> (..., L, D), e.g. (B, T, L, D).

        On the CPU the frames go through in chunks of ``CPU_FEATURE_CHUNK``: the conv stem's activations
        of a chunk stay in cache and in reused heap memory (800 frames at once: ~25% slower, same values).
        """
        lead = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])
        if flat.device.type == "cpu" and flat.shape[0] > CPU_FEATURE_CHUNK:
            tokens = torch.cat([self(chunk, mask_ratio=0.0) for chunk in flat.split(CPU_FEATURE_CHUNK)])
        else:
            tokens = self(flat, mask_ratio=0.0)
        return tokens.reshape(*lead, self.num_tokens, self.token_dim)

    @abc.abstractmethod
    def forward(self, images: Tensor, mask_ratio: float = 0.0, generator: torch.Generator | None = None) -> Tensor:
        """Tokens of the visible patches after the final LayerNorm: (N, L_visible, D).

        ``mask_ratio=0`` gives all L tokens in grid order (row-major), no shuffling.
        """

    @abc.abstractmethod
    def loss(
        self, images: Tensor, mask_ratio: float, generator: torch.Generator | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """Scalar pixel reconstruction loss (eq. 2 with a unit-variance Gaussian: MSE on
        normalized pixels) and metrics ``{"mae_loss": ...}``."""

    @abc.abstractmethod
    def decode(self, tokens: Tensor) -> Tensor:
        """Images in [0, 1] (N, 3, H, W) from all L tokens (N, L, D), e.g. tokens the world model predicted."""

    @abc.abstractmethod
    def reconstruct(
        self, images: Tensor, mask_ratio: float, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Reconstruction in [0, 1] (N, 3, H, W), visible patches pasted from the input when
        m > 0, and the mask (N, L), True = masked."""


__all__ = ["Encoder", "check_mask_ratio", "ENCODER_KINDS", "PIXEL_MEAN", "PIXEL_STD"]
