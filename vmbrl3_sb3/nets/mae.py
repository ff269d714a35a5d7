"""Masked autoencoders for stage 1: ConvMAE (conv stem, the paper's model) and the plain-patch MAE.

Both are one class, :class:`MaskedAutoencoder`, with a pluggable patch embedding that turns
(N, 3, H, W) normalized pixels into a (N, D, H/P, W/P) token grid, P = ``preset.patch_size`` (8 as
the paper: 64 tokens; 16 for the CPU preset ``small``: 16 tokens): :class:`ConvStem` for ``conv_mae``
and :class:`PatchEmbed` (a kernel = stride = P conv) for ``mae``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from vmbrl3_sb3.common.presets import SizePreset
from vmbrl3_sb3.nets.common import init_linear, sincos_2d, transformer
from vmbrl3_sb3.nets.encoders import Encoder, check_mask_ratio

PATCH_SIZE = 8
"""The paper's patch: the conv stem's 3 stride-2 layers."""


class ConvStem(nn.Sequential):
    """3 conv layers (kernel 4, stride 2, padding 1, ReLU) then a projection to width D.

    (N, 3, H, W) -> (N, D, H/P, W/P): each token sees (and reconstructs) a P x P patch. The projection
    is the paper's 1x1 conv for P = 8; for P = 16 a 2x2 stride-2 conv (patchifying the 8x8 grid).
    """

    def __init__(self, channels: tuple[int, ...], width: int, patch_size: int = PATCH_SIZE) -> None:
        stride = 2 ** len(channels)
        if patch_size % stride:
            raise ValueError(f"patch_size must be a multiple of the conv stem's stride {stride}, got {patch_size}")
        layers: list[nn.Module] = []
        in_ch = 3
        for ch in channels:
            layers += [nn.Conv2d(in_ch, ch, kernel_size=4, stride=2, padding=1), nn.ReLU()]
            in_ch = ch
        k = patch_size // stride
        layers.append(nn.Conv2d(in_ch, width, kernel_size=k, stride=k))
        super().__init__(*layers)


class PatchEmbed(nn.Conv2d):
    """Plain ViT patch embedding, a linear map of each PxPx3 patch: (N, 3, H, W) -> (N, D, H/P, W/P)."""

    def __init__(self, width: int, patch_size: int = PATCH_SIZE) -> None:
        super().__init__(3, width, kernel_size=patch_size, stride=patch_size)
        # MAE initializes the patch projection like a Linear on the flattened patch.
        nn.init.xavier_uniform_(self.weight.view(width, -1))
        nn.init.zeros_(self.bias)


def random_masking(
    tokens: Tensor, mask_ratio: float, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Per-sample random masking as in MAE: shuffle by ``argsort(noise)``, keep the first tokens.

    :param tokens: (N, L, D).
    :param mask_ratio: m in [0, 1); 0 keeps every token in order (no shuffle). For m > 0 at least
        one token is kept and at least one masked; kept = int(L * (1 - m)).
    :param generator: optional RNG for the noise (else torch's global RNG).
    :return: visible tokens (N, L_visible, D); mask (N, L) bool, True = masked, in grid order;
        ``ids_restore`` (N, L) that unshuffles [visible, masked] back to grid order (None at m=0).
    """
    mask_ratio = check_mask_ratio(mask_ratio)
    n, length, dim = tokens.shape
    if mask_ratio == 0.0:
        return tokens, torch.zeros(n, length, dtype=torch.bool, device=tokens.device), None
    keep = min(max(int(length * (1.0 - mask_ratio) + 1e-6), 1), length - 1)
    noise = torch.rand(n, length, generator=generator, device=tokens.device)
    ids_shuffle = noise.argsort(dim=1)
    ids_restore = ids_shuffle.argsort(dim=1)
    ids_keep = ids_shuffle[:, :keep]
    visible = torch.gather(tokens, 1, ids_keep.unsqueeze(-1).expand(-1, -1, dim))
    mask = ids_restore >= keep
    return visible, mask, ids_restore


class MaskedAutoencoder(Encoder):
    """ViT MAE over a token grid from ``embed``: 4-block encoder on visible tokens, 3-block decoder.

    The encoder adds fixed 2D sin-cos positions to the grid, drops masked tokens, runs
    ``preset.mae_depth`` pre-norm blocks and a final LayerNorm. The decoder maps to
    ``decoder_width``, re-inserts a learned mask token at masked places, adds positions, runs
    ``preset.decoder_depth`` blocks and a LayerNorm, and predicts each token's PxPx3 normalized pixels.

    :param embed: module mapping (N, 3, H, W) normalized pixels to (N, D, H/P, W/P), P = ``preset.patch_size``.
    :param preset: widths, depths and the patch size.
    :param image_size: H = W of the input, a multiple of P.
    :param kind: name reported by ``self.kind``.
    """

    def __init__(self, embed: nn.Module, preset: SizePreset, image_size: int = 64, kind: str = "conv_mae"):
        super().__init__()
        patch = preset.patch_size
        if image_size % patch:
            raise ValueError(f"image_size must be a multiple of the patch size {patch}, got {image_size}")
        grid = image_size // patch
        width, dec_width = preset.mae_width, preset.decoder_width
        self.kind = kind
        self.image_size = image_size
        self.patch_size = patch
        self.grid = grid
        self.num_tokens = grid * grid
        self.token_dim = width

        self.embed = embed
        self.register_buffer("pos_embed", sincos_2d(grid, width)[None], persistent=False)
        self.blocks = transformer(width, preset.mae_heads, preset.mae_depth)
        self.norm = nn.LayerNorm(width)

        self.decoder_embed = nn.Linear(width, dec_width)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dec_width))
        self.register_buffer("decoder_pos", sincos_2d(grid, dec_width)[None], persistent=False)
        self.decoder_blocks = transformer(dec_width, preset.decoder_heads, preset.decoder_depth)
        self.decoder_norm = nn.LayerNorm(dec_width)
        self.decoder_pred = nn.Linear(dec_width, patch * patch * 3)

        init_linear(self.blocks)
        init_linear(self.decoder_blocks)
        init_linear(self.decoder_embed)
        init_linear(self.decoder_pred)
        nn.init.normal_(self.mask_token, std=0.02)
        with torch.no_grad():
            out = embed(torch.zeros(1, 3, image_size, image_size))
        if tuple(out.shape[1:]) != (width, grid, grid):
            raise ValueError(
                f"embed must map (N, 3, {image_size}, {image_size}) to (N, {width}, "
                f"{grid}, {grid}), got {tuple(out.shape)}"
            )

    def patchify(self, pixels: Tensor) -> Tensor:
        """(N, 3, H, W) -> (N, L, P*P*3) patches in token (row-major) order, pixel order (y, x, c)."""
        n, p, g = pixels.shape[0], self.patch_size, self.grid
        x = pixels.reshape(n, 3, g, p, g, p).permute(0, 2, 4, 3, 5, 1)
        return x.reshape(n, g * g, p * p * 3)

    def unpatchify(self, patches: Tensor) -> Tensor:
        """Inverse of :meth:`patchify`: (N, L, P*P*3) -> (N, 3, H, W)."""
        n, p, g = patches.shape[0], self.patch_size, self.grid
        x = patches.reshape(n, g, g, p, p, 3).permute(0, 5, 1, 3, 2, 4)
        return x.reshape(n, 3, g * p, g * p)

    def _encode(
        self, images: Tensor, mask_ratio: float, generator: torch.Generator | None
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
        """Returns visible latents (N, L_vis, D), mask (N, L), ids_restore, normalized pixels."""
        pixels = self.normalize(images)
        tokens = self.embed(pixels).flatten(2).transpose(1, 2) + self.pos_embed
        visible, mask, ids_restore = random_masking(tokens, mask_ratio, generator)
        return self.norm(self.blocks(visible)), mask, ids_restore, pixels

    def _decode_hidden(self, latent: Tensor, ids_restore: Tensor | None) -> Tensor:
        """Visible latents (N, L_vis, D) -> normalized decoder tokens (N, L, decoder_width), grid order."""
        x = self.decoder_embed(latent)
        if ids_restore is not None:
            n, keep, width = x.shape
            fill = self.mask_token.expand(n, self.num_tokens - keep, width)
            x = torch.gather(torch.cat([x, fill], dim=1), 1, ids_restore.unsqueeze(-1).expand(-1, -1, width))
        return self.decoder_norm(self.decoder_blocks(x + self.decoder_pos))

    def forward(self, images: Tensor, mask_ratio: float = 0.0, generator: torch.Generator | None = None) -> Tensor:
        """(N, 3, H, W) in [0, 255] -> visible tokens (N, L_visible, D); all L in order at m=0."""
        return self._encode(images, mask_ratio, generator)[0]

    def loss(
        self, images: Tensor, mask_ratio: float, generator: torch.Generator | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """MSE on normalized pixels, averaged over masked patches (m > 0) or all patches (m = 0).

        With m > 0 a second term trains the decoder alone to decode full mask-0 tokens of a quarter of the
        batch (:meth:`decode` then shows what the world model imagines); it does not touch the encoder.
        """
        latent, _, ids_restore, pixels = self._encode(images, mask_ratio, generator)
        hidden = self._decode_hidden(latent, ids_restore)
        target = self.patchify(pixels)
        if ids_restore is not None:
            # Every sample masks the same number of tokens: predict and compare only those.
            ids_masked = ids_restore.argsort(dim=1)[:, latent.shape[1] :]
            hidden = torch.gather(hidden, 1, ids_masked.unsqueeze(-1).expand(-1, -1, hidden.shape[-1]))
            target = torch.gather(target, 1, ids_masked.unsqueeze(-1).expand(-1, -1, target.shape[-1]))
        loss = (self.decoder_pred(hidden) - target).pow(2).mean()
        metrics = {"mae_loss": loss.item()}
        if ids_restore is not None:
            # The world model predicts mask-0 tokens; teach the decoder to read those too (a quarter of
            # the batch, encoder detached) so that imagined tokens decode into images.
            k = max(1, images.shape[0] // 4)
            with torch.no_grad():
                full, _, _, full_pixels = self._encode(images[:k], 0.0, None)
            decode_loss = (self.decoder_pred(self._decode_hidden(full, None)) - self.patchify(full_pixels)).pow(2)
            decode_loss = decode_loss.mean()
            loss = loss + decode_loss
            metrics["mae_decode_loss"] = decode_loss.item()
        return loss, metrics

    @torch.no_grad()
    def decode(self, tokens: Tensor) -> Tensor:
        """All L encoder tokens (N, L, D) -> images in [0, 1] (N, 3, H, W) through the decoder."""
        return self.denormalize(self.unpatchify(self.decoder_pred(self._decode_hidden(tokens, None))))

    @torch.no_grad()
    def reconstruct(
        self, images: Tensor, mask_ratio: float, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Reconstruction (N, 3, H, W) in [0, 1] (visible patches from the input at m > 0), mask (N, L)."""
        latent, mask, ids_restore, pixels = self._encode(images, mask_ratio, generator)
        patches = self.decoder_pred(self._decode_hidden(latent, ids_restore))
        if ids_restore is not None:
            patches = torch.where(mask.unsqueeze(-1), patches, self.patchify(pixels))
        return self.denormalize(self.unpatchify(patches)), mask


def conv_mae(preset: SizePreset, image_size: int = 64) -> MaskedAutoencoder:
    """The paper's ConvMAE: conv stem (``preset.conv_channels``) + projection to D-wide tokens."""
    stem = ConvStem(preset.conv_channels, preset.mae_width, preset.patch_size)
    return MaskedAutoencoder(stem, preset, image_size, "conv_mae")


def plain_mae(preset: SizePreset, image_size: int = 64) -> MaskedAutoencoder:
    """The ``mae`` ablation: plain PxP patch embedding, no conv stem, same token grid."""
    return MaskedAutoencoder(PatchEmbed(preset.mae_width, preset.patch_size), preset, image_size, "mae")


__all__ = ["MaskedAutoencoder", "ConvStem", "PatchEmbed", "random_masking", "conv_mae", "plain_mae"]
