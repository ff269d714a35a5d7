"""Frames as images: tensors to uint8 RGB, grids of frames, PNG files (the strips and pre-training previews)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vmbrl3_sb3.io import atomic_write_bytes


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """(N, 3, H, W) in [0, 1] (or already uint8) -> (N, H, W, 3) uint8 on the host."""
    if images.dtype != torch.uint8:
        images = (images.clamp(0, 1) * 255).round().to(torch.uint8)
    return images.permute(0, 2, 3, 1).cpu().numpy()


def grid(rows: list[np.ndarray], pad: int = 2) -> np.ndarray:
    """Rows of (N, H, W, 3) uint8 images -> one (H', W', 3) image, ``pad`` white pixels between cells."""
    n, h, w = max(len(r) for r in rows), rows[0].shape[1], rows[0].shape[2]
    out = np.full((len(rows) * (h + pad) + pad, n * (w + pad) + pad, 3), 255, np.uint8)
    for i, row in enumerate(rows):
        for j, img in enumerate(row):
            y, x = pad + i * (h + pad), pad + j * (w + pad)
            out[y : y + h, x : x + w] = img
    return out


def png_bytes(image: np.ndarray) -> bytes:
    """An (H, W, 3) RGB uint8 image as PNG bytes."""
    import cv2

    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError(f"cannot encode a {image.shape} image as PNG")
    return data.tobytes()


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) RGB uint8 image as PNG, atomically."""
    return atomic_write_bytes(path, png_bytes(image))


__all__ = ["grid", "png_bytes", "to_uint8", "write_png"]
