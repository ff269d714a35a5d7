"""Frames as images: tensors to uint8 RGB, grids of frames, PNG files (the strips and pre-training previews)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vmbrl3_sb3.common.io import atomic_write_bytes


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


FONT_SCALE = 0.4
LABEL_WIDTH = 78
HEADER_HEIGHT = 32
MARK = (220, 30, 30)


def _text(image: np.ndarray, text: str, x: int, y: int, color: tuple[int, int, int] = (0, 0, 0),
          center: bool = False) -> None:
    """Draw ``text`` with its baseline at ``y`` (left edge ``x``, or centred on ``x``), in place."""
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    if center:
        x -= cv2.getTextSize(text, font, FONT_SCALE, 1)[0][0] // 2
    cv2.putText(image, text, (max(0, x), y), font, FONT_SCALE, color, 1, cv2.LINE_AA)


def labeled_grid(rows: list[np.ndarray], row_labels: list[str], col_labels: list[str] | None = None,
                 spans: list[tuple[int, int, str]] | None = None, divider: int | None = None,
                 pad: int = 2) -> np.ndarray:
    """:func:`grid` with a label left of each row and a header above: column labels (e.g. frame indices) and
    ``spans`` ``(first, end, text)`` naming a range of columns; ``divider`` draws a red line before that column.
    A row label may have several lines (``"error\\ngray = 0"``).

    Rows of (N, H, W, 3) uint8 -> (HEADER_HEIGHT + H', LABEL_WIDTH + W', 3) uint8 on white.
    """
    cells = grid(rows, pad)
    h, w = rows[0].shape[1], rows[0].shape[2]
    out = np.full((HEADER_HEIGHT + cells.shape[0], LABEL_WIDTH + cells.shape[1], 3), 255, np.uint8)
    out[HEADER_HEIGHT:, LABEL_WIDTH:] = cells

    def left(col: int) -> int:
        return LABEL_WIDTH + pad + col * (w + pad)

    for i, label in enumerate(row_labels):  # a label's lines stacked around the row's middle
        lines = label.split("\n")
        for k, line in enumerate(lines):
            _text(out, line, 4, HEADER_HEIGHT + pad + i * (h + pad) + h // 2 + 4 + 14 * k - 7 * (len(lines) - 1))
    for j, label in enumerate(col_labels or []):
        _text(out, label, left(j) + w // 2, HEADER_HEIGHT - 4, center=True)
    for first, end, label in spans or []:
        x0, x1 = left(first), left(end) - pad
        out[13, x0:x1] = (120, 120, 120)
        _text(out, label, (x0 + x1) // 2, 11, center=True)
    if divider is not None:
        x = left(divider) - pad // 2 - 1
        out[HEADER_HEIGHT - 14 :, x : x + max(1, pad // 2 + 1)] = MARK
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


__all__ = ["grid", "labeled_grid", "png_bytes", "to_uint8", "write_png"]
