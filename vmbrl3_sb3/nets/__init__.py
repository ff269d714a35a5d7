"""Network building blocks: encoders (ConvMAE, MAE, CNN), the RSSM, MLP heads; :func:`make_encoder` builds an encoder.

The encoders' modules import their interface (:mod:`vmbrl3_sb3.nets.encoders`), never this factory: no circle.
"""

from vmbrl3_sb3.common.presets import SizePreset
from vmbrl3_sb3.nets.cnn import ConvAutoencoder
from vmbrl3_sb3.nets.encoders import ENCODER_KINDS, Encoder
from vmbrl3_sb3.nets.mae import conv_mae, plain_mae


def make_encoder(kind: str, preset: SizePreset, image_size: int = 64) -> Encoder:
    """Build the encoder ``kind`` ("conv_mae", "mae" or "cnn") at the widths of ``preset``."""
    builders = {"conv_mae": conv_mae, "mae": plain_mae, "cnn": ConvAutoencoder}
    if kind not in builders:
        raise ValueError(f"Unknown encoder kind {kind!r}. Choose one of {list(ENCODER_KINDS)}.")
    return builders[kind](preset, image_size=image_size)


__all__ = ["make_encoder"]
