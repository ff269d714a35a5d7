"""Size presets: one name selects the widths of every part of the agent.

``tiny`` keeps tests fast (< 1 M parameters; 16x16 patches, as ``small``: 16 tokens per frame cost a
quarter of 64 tokens' attention and token heads), ``small`` is for CPU work (16x16 patches, i.e. 16
tokens per frame, and 16x16 latents cut an update at batch 16x50 from 265 to ~105 GFLOP against
64 tokens and 32x32 latents; its time per update: the README's Benchmarks), ``paper``
follows Table 1 of the paper (about 36 M parameters in all; for GPUs): MAE width 256, GRU state
1024 as APV, 32x32 latents, 4x400 heads; the MAE decoder (width 128, as MAE's light decoders)
and the RSSM's layers (768) are sized so that the total lands at the paper's 36 M.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

#: The three models of the paper's comparison (section 5): pre-trained and stacked, from scratch, pre-trained and
#: fine-tuned whole.
VARIANTS = ("vmbrl3", "scratch", "naive_finetune")


@dataclass(frozen=True)
class SizePreset:
    """Widths of every network. Depths follow the paper and are the same for all presets.

    :param name: preset name.
    :param conv_channels: channels of the 3 conv-stem layers (kernel 4, stride 2).
    :param mae_width: token width D of the MAE encoder.
    :param mae_heads: attention heads of the MAE encoder.
    :param mae_depth: ViT encoder blocks (4 in the paper).
    :param decoder_width: token width of the MAE decoder.
    :param decoder_heads: attention heads of the MAE decoder.
    :param decoder_depth: ViT decoder blocks (3 in the paper).
    :param wm_heads: heads of the world model's 2-layer token transformers.
    :param wm_layers: layers of those transformers (2 in the paper).
    :param deter: GRU state size of each RSSM.
    :param hidden: width of the RSSM's MLPs.
    :param stoch: number of categorical latents.
    :param classes: classes per categorical latent.
    :param mlp_units: width of the reward, continuation, actor and critic MLPs.
    :param mlp_layers: hidden layers of those MLPs.
    :param patch_size: pixels per token side of the MAE: 8 (the paper, 64 tokens at 64x64) or 16 (16 tokens).
    """

    name: str
    conv_channels: tuple[int, int, int]
    mae_width: int
    mae_heads: int
    decoder_width: int
    decoder_heads: int
    wm_heads: int
    deter: int
    hidden: int
    stoch: int
    classes: int
    mlp_units: int
    mlp_layers: int
    mae_depth: int = 4
    decoder_depth: int = 3
    wm_layers: int = 2
    patch_size: int = 8

    def to_dict(self) -> dict:
        """The preset's fields as a plain dict (for configs and checkpoints)."""
        return dataclasses.asdict(self)


PRESETS: dict[str, SizePreset] = {
    "tiny": SizePreset(
        name="tiny",
        conv_channels=(8, 16, 32),
        mae_width=32,
        mae_heads=2,
        decoder_width=32,
        decoder_heads=2,
        wm_heads=2,
        deter=64,
        hidden=64,
        stoch=8,
        classes=8,
        mlp_units=64,
        mlp_layers=2,
        patch_size=16,
    ),
    "small": SizePreset(
        name="small",
        conv_channels=(16, 32, 64),
        mae_width=64,
        mae_heads=4,
        decoder_width=64,
        decoder_heads=4,
        wm_heads=4,
        deter=200,
        hidden=200,
        stoch=16,
        classes=16,
        mlp_units=200,
        mlp_layers=2,
        patch_size=16,
    ),
    "paper": SizePreset(
        name="paper",
        conv_channels=(32, 64, 128),
        mae_width=256,
        mae_heads=8,
        decoder_width=128,
        decoder_heads=4,
        wm_heads=8,
        deter=1024,
        hidden=768,
        stoch=32,
        classes=32,
        mlp_units=400,
        mlp_layers=4,
    ),
}


def get_preset(size: str | SizePreset) -> SizePreset:
    """Return the preset called ``size`` (or ``size`` itself), with a clear error otherwise."""
    if isinstance(size, SizePreset):
        return size
    if size not in PRESETS:
        raise ValueError(f"Unknown size preset {size!r}. Choose one of {sorted(PRESETS)}.")
    return PRESETS[size]
