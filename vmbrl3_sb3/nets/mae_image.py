"""The MAE reconstruction picture: input frames, the masked input the encoder sees, and the reconstruction.

Used by ``vmbrl3 pretrain`` (``mae_recon.png``) and by :class:`vmbrl3_sb3.agent.image_callback.ImageLogCallback`
(tensorboard, during ``learn``). At mask ratio 0 (the ``cnn`` encoder) the masked row is the input itself.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from vmbrl3_sb3.common.images import labeled_grid, to_uint8

__all__ = ["MASK_GRAY", "mae_reconstruction"]

MASK_GRAY = 128 / 255


@torch.no_grad()
def mae_reconstruction(encoder: nn.Module, frames: torch.Tensor, mask_ratio: float,
                       generator: torch.Generator | None = None) -> np.ndarray:
    """Rows input / masked (gray patches are hidden) / reconstruction (visible patches pasted back), labelled.

    :param encoder: an encoder of :mod:`vmbrl3_sb3.nets.encoders` (``reconstruct(frames, mask_ratio)``).
    :param frames: (N, 3, H, W) uint8 or float in [0, 1].
    :return: (HEADER + 3 H + pads, LABEL + N W + pads, 3) uint8.
    """
    recon, mask = encoder.reconstruct(frames, mask_ratio, generator)
    images = frames.float() / 255 if frames.dtype == torch.uint8 else frames
    if mask is not None and mask.numel() and mask_ratio > 0:
        side = math.isqrt(mask.shape[1])
        pixel_mask = mask.view(-1, 1, side, side).float()
        pixel_mask = nn.functional.interpolate(pixel_mask, size=frames.shape[-2:], mode="nearest").bool()
        masked = torch.where(pixel_mask, torch.full_like(images, MASK_GRAY), images)
    else:
        masked = images
    return labeled_grid([to_uint8(images), to_uint8(masked), to_uint8(recon)],
                        ["input", f"masked\n{mask_ratio:.0%} hidden", "MAE recon"])
