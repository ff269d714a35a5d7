"""The ``cnn`` ablation: a DreamerV2-style conv encoder/decoder on pixels behind the Encoder interface.

Four conv layers (kernel 4, stride 2, padding 1, ELU) with channels (c0, 2c0, 4c0, 8c0) take a
64x64 image to a 4x4 map; its 16 positions are the tokens, each projected to D by a Linear and a
LayerNorm (so the world model sees tokens on the same scale as the MAE's). The decoder mirrors it
with transposed convs. Masking is not supported: ``mask_ratio`` must be 0.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from vmbrl3_sb3.common.presets import SizePreset
from vmbrl3_sb3.nets.elu import ELU
from vmbrl3_sb3.nets.encoders import Encoder, check_mask_ratio

STRIDE = 16  # 4 stride-2 layers


class ConvAutoencoder(Encoder):
    """DreamerV2 conv autoencoder: (N, 3, H, W) -> (N, (H/16)^2, D) tokens -> (N, 3, H, W) pixels.

    :param preset: ``conv_channels[0]`` sets c0, ``mae_width`` sets D.
    :param image_size: H = W of the input, a multiple of 16.
    """

    kind = "cnn"

    def __init__(self, preset: SizePreset, image_size: int = 64) -> None:
        super().__init__()
        if image_size % STRIDE:
            raise ValueError(f"the cnn encoder needs image_size a multiple of {STRIDE}, got {image_size}")
        c0 = preset.conv_channels[0]
        channels = (c0, 2 * c0, 4 * c0, 8 * c0)
        self.image_size = image_size
        self.grid = image_size // STRIDE
        self.num_tokens = self.grid * self.grid
        self.token_dim = preset.mae_width

        enc: list[nn.Module] = []
        in_ch = 3
        for ch in channels:
            enc += [nn.Conv2d(in_ch, ch, kernel_size=4, stride=2, padding=1), ELU()]
            in_ch = ch
        self.convs = nn.Sequential(*enc)
        self.proj = nn.Linear(channels[-1], self.token_dim)
        self.norm = nn.LayerNorm(self.token_dim)

        self.unproj = nn.Linear(self.token_dim, channels[-1])
        dec: list[nn.Module] = []
        outs = (*channels[-2::-1], 3)
        for i, ch in enumerate(outs):
            dec.append(nn.ConvTranspose2d(in_ch, ch, kernel_size=4, stride=2, padding=1))
            if i < len(outs) - 1:
                dec.append(ELU())
            in_ch = ch
        self.deconvs = nn.Sequential(*dec)

    def _check(self, mask_ratio: float) -> None:
        if check_mask_ratio(mask_ratio) != 0.0:
            raise ValueError(
                f"the 'cnn' encoder does not support masking: mask_ratio must be 0, got {mask_ratio} "
                "(use the 'conv_mae' or 'mae' encoder for masked pre-training)"
            )

    def _encode(self, pixels: Tensor) -> Tensor:
        """Normalized pixels (N, 3, H, W) -> tokens (N, L, D)."""
        return self.norm(self.proj(self.convs(pixels).flatten(2).transpose(1, 2)))

    def _decode(self, tokens: Tensor) -> Tensor:
        """Tokens (N, L, D) -> normalized pixels (N, 3, H, W)."""
        x = self.unproj(tokens).transpose(1, 2)
        return self.deconvs(x.reshape(x.shape[0], x.shape[1], self.grid, self.grid))

    def forward(self, images: Tensor, mask_ratio: float = 0.0, generator: torch.Generator | None = None) -> Tensor:
        """(N, 3, H, W) in [0, 255] -> tokens (N, L, D); ``mask_ratio`` must be 0."""
        self._check(mask_ratio)
        return self._encode(self.normalize(images))

    def loss(
        self, images: Tensor, mask_ratio: float = 0.0, generator: torch.Generator | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """MSE over all normalized pixels; ``mask_ratio`` must be 0."""
        self._check(mask_ratio)
        pixels = self.normalize(images)
        loss = (self._decode(self._encode(pixels)) - pixels).pow(2).mean()
        return loss, {"mae_loss": loss.item()}

    @torch.no_grad()
    def decode(self, tokens: Tensor) -> Tensor:
        """Tokens (N, L, D) -> images in [0, 1] (N, 3, H, W)."""
        return self.denormalize(self._decode(tokens))

    @torch.no_grad()
    def reconstruct(
        self, images: Tensor, mask_ratio: float = 0.0, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Reconstruction (N, 3, H, W) in [0, 1] and an all-False mask (N, L)."""
        self._check(mask_ratio)
        recon = self._decode(self._encode(self.normalize(images)))
        mask = torch.zeros(images.shape[0], self.num_tokens, dtype=torch.bool, device=images.device)
        return self.denormalize(recon), mask


__all__ = ["ConvAutoencoder"]
