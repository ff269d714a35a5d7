"""Encoders (conv_mae, mae, cnn) at the tiny preset's widths: shapes, gradients, learning, masking, errors. Most
tests use the paper's 8x8 patches (an 8x8 grid of tokens); the tiny preset's own 16x16 patches have their own."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from vmbrl3_sb3.common.presets import PRESETS
from vmbrl3_sb3.nets import make_encoder
from vmbrl3_sb3.nets.common import param_count
from vmbrl3_sb3.nets.encoders import ENCODER_KINDS, Encoder
from vmbrl3_sb3.nets.mae import MaskedAutoencoder, random_masking

TINY = dataclasses.replace(PRESETS["tiny"], patch_size=8)  # the paper's 64 tokens per frame
MAE_KINDS = ("conv_mae", "mae")
TOKENS = {"conv_mae": 64, "mae": 64, "cnn": 16}


def squares(n: int, size: int = 64, seed: int = 0) -> torch.Tensor:
    """(n, 3, size, size) uint8: a random background color with two random colored squares."""
    g = torch.Generator().manual_seed(seed)
    images = torch.empty(n, 3, size, size, dtype=torch.uint8)
    for i in range(n):
        images[i] = torch.randint(0, 256, (3, 1, 1), generator=g, dtype=torch.uint8)
        for _ in range(2):
            side = int(torch.randint(12, 28, (1,), generator=g))
            y, x = torch.randint(0, size - side, (2,), generator=g).tolist()
            images[i, :, y : y + side, x : x + side] = torch.randint(0, 256, (3, 1, 1), generator=g)
    return images


def build(kind: str) -> Encoder:
    torch.manual_seed(0)
    return make_encoder(kind, TINY)


@pytest.mark.parametrize("kind", ENCODER_KINDS)
def test_shapes(kind: str) -> None:
    enc = build(kind)
    n_tok, dim = TOKENS[kind], TINY.mae_width
    assert (enc.kind, enc.num_tokens, enc.token_dim, enc.image_size) == (kind, n_tok, dim, 64)
    assert param_count(enc) < 500_000
    images = squares(4)
    assert enc(images).shape == (4, n_tok, dim)
    assert enc(images.float(), mask_ratio=0.0).shape == (4, n_tok, dim)
    assert enc.features(images.reshape(2, 2, 3, 64, 64)).shape == (2, 2, n_tok, dim)
    ratio = 0.75 if kind in MAE_KINDS else 0.0
    if kind in MAE_KINDS:
        assert enc(images, mask_ratio=0.75).shape == (4, 16, dim)
    recon, mask = enc.reconstruct(images, ratio)
    assert recon.shape == (4, 3, 64, 64) and recon.dtype == torch.float32
    assert 0.0 <= recon.min() and recon.max() <= 1.0
    assert mask.shape == (4, n_tok) and mask.dtype == torch.bool
    assert int(mask.sum()) == (4 * 48 if kind in MAE_KINDS else 0)
    loss, metrics = enc.loss(images, ratio)
    decode_term = metrics.get("mae_decode_loss", 0.0)
    assert ("mae_decode_loss" in metrics) == (ratio > 0)
    assert loss.dim() == 0 and metrics["mae_loss"] + decode_term == pytest.approx(loss.item(), rel=1e-5)
    with pytest.raises(ValueError, match="shape"):
        enc(images[:, :, :32, :32])


@pytest.mark.parametrize("kind,ratio", [("conv_mae", 0.75), ("conv_mae", 0.0), ("mae", 0.75), ("cnn", 0.0)])
def test_gradients_reach_every_parameter(kind: str, ratio: float) -> None:
    enc = build(kind)
    enc.loss(squares(4), ratio)[0].backward()
    unused = {"mask_token"} if ratio == 0.0 and kind in MAE_KINDS else set()
    for name, p in enc.named_parameters():
        if name in unused:
            assert p.grad is None
        else:
            assert p.grad is not None and p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("kind,ratio,steps", [("conv_mae", 0.75, 60), ("mae", 0.75, 60), ("cnn", 0.0, 60)])
def test_loss_falls_on_fixed_batch(kind: str, ratio: float, steps: int) -> None:
    enc = build(kind)
    images = squares(8)
    opt = torch.optim.Adam(enc.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        loss, _ = enc.loss(images, ratio)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:3]) / 3, sum(losses[-3:]) / 3
    assert last < 0.5 * first, (first, last)


@pytest.mark.parametrize("kind", MAE_KINDS)
def test_masking(kind: str) -> None:
    enc = build(kind)
    assert isinstance(enc, MaskedAutoencoder)
    images = squares(6)
    for ratio, visible in [(0.5, 32), (0.75, 16), (0.9, 6)]:
        assert enc(images, mask_ratio=ratio).shape[1] == visible
        _, mask = enc.reconstruct(images, ratio)
        assert (mask.sum(1) == 64 - visible).all()
    # Different samples get different masks.
    _, mask = enc.reconstruct(images, 0.75)
    assert len({tuple(m.tolist()) for m in mask}) == 6
    # m = 0 keeps every token in grid order: features == forward(m=0), independent of the batch.
    enc.eval()
    with torch.no_grad():
        full = enc(images, mask_ratio=0.0)
        torch.testing.assert_close(enc.features(images[None])[0], full)
        torch.testing.assert_close(enc(images[2:3])[0], full[2], atol=1e-5, rtol=1e-5)
    # The same seed gives the same mask; a generator argument works too.
    torch.manual_seed(3)
    a = enc.reconstruct(images, 0.75)[1]
    torch.manual_seed(3)
    b = enc.reconstruct(images, 0.75)[1]
    assert torch.equal(a, b)
    c = enc.reconstruct(images, 0.75, generator=torch.Generator().manual_seed(5))[1]
    d = enc.reconstruct(images, 0.75, generator=torch.Generator().manual_seed(5))[1]
    assert torch.equal(c, d) and not torch.equal(a, c)


def test_random_masking_keeps_the_unmasked_tokens() -> None:
    tokens = torch.arange(2 * 8 * 3, dtype=torch.float32).reshape(2, 8, 3)
    visible, mask, ids_restore = random_masking(tokens, 0.5)
    assert visible.shape == (2, 4, 3) and ids_restore is not None
    for i in range(2):
        kept = tokens[i][~mask[i]]
        assert torch.equal(visible[i].sort(dim=0).values, kept.sort(dim=0).values)
    same, none_masked, no_ids = random_masking(tokens, 0.0)
    assert same is tokens and not none_masked.any() and no_ids is None
    with pytest.raises(ValueError, match="mask_ratio"):
        random_masking(tokens, 1.0)


def test_reconstruct_pastes_visible_patches() -> None:
    enc = build("conv_mae")
    images = squares(2)
    recon, mask = enc.reconstruct(images, 0.75)
    target = enc.patchify(images.float() / 255.0)
    got = enc.patchify(recon)
    torch.testing.assert_close(got[~mask], target[~mask], atol=1e-5, rtol=0)
    assert not torch.allclose(got[mask], target[mask], atol=1e-2)
    torch.testing.assert_close(enc.unpatchify(target), images.float() / 255.0)


@pytest.mark.parametrize("kind", MAE_KINDS)
def test_patch_16_gives_a_4x4_grid_that_round_trips(kind: str) -> None:
    torch.manual_seed(0)
    assert PRESETS["tiny"].patch_size == 16
    enc = make_encoder(kind, PRESETS["tiny"])
    images = squares(3)
    assert (enc.num_tokens, enc.patch_size) == (16, 16) and enc(images).shape == (3, 16, TINY.mae_width)
    assert enc(images, mask_ratio=0.75).shape == (3, 4, TINY.mae_width)
    pixels = enc.normalize(images)
    patches = enc.patchify(pixels)
    assert patches.shape == (3, 16, 16 * 16 * 3)
    assert torch.equal(patches[1, 5].view(16, 16, 3), pixels[1, :, 16:32, 16:32].permute(1, 2, 0))  # token (1, 1)
    assert torch.equal(enc.unpatchify(patches), pixels)
    loss, _ = enc.loss(images, 0.75)
    loss.backward()
    assert all(p.grad is not None for p in enc.embed.parameters())


def test_cnn_rejects_masking() -> None:
    enc = build("cnn")
    images = squares(2)
    for call in (
        lambda: enc(images, mask_ratio=0.75),
        lambda: enc.loss(images, 0.5),
        lambda: enc.reconstruct(images, 0.75),
    ):
        with pytest.raises(ValueError, match="does not support masking"):
            call()


def test_make_encoder_rejects_unknown_kind() -> None:
    with pytest.raises(ValueError, match="conv_mae.*mae.*cnn"):
        make_encoder("vit", TINY)


@pytest.mark.parametrize("kind", ["conv_mae", "mae", "cnn"])
def test_decode_of_features_matches_reconstruction_at_mask_zero(kind):
    torch.manual_seed(0)
    encoder = make_encoder(kind, PRESETS["tiny"])
    images = torch.randint(0, 255, (3, 3, 64, 64), dtype=torch.uint8)
    decoded = encoder.decode(encoder.features(images))
    recon, _ = encoder.reconstruct(images, 0.0)
    assert decoded.shape == (3, 3, 64, 64) and decoded.min() >= 0 and decoded.max() <= 1
    torch.testing.assert_close(decoded, recon)


def test_decoder_learns_to_decode_full_tokens():
    """The masked loss also trains the decoder on mask-0 tokens, so decode(features(x)) approaches x."""
    torch.manual_seed(0)
    encoder = make_encoder("conv_mae", PRESETS["tiny"])
    images = torch.zeros(8, 3, 64, 64)
    for i in range(8):
        images[i, i % 3, 8 * i : 8 * i + 16, 8:40] = 255.0
    before = (encoder.decode(encoder.features(images)) - images / 255).pow(2).mean()
    opt = torch.optim.Adam(encoder.parameters(), lr=2e-3)
    for _ in range(150):
        loss, _ = encoder.loss(images, 0.75)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = (encoder.decode(encoder.features(images)) - images / 255).pow(2).mean()
    assert after < 0.3 * before, (before, after)


@pytest.mark.parametrize("kind", ENCODER_KINDS)
def test_chunked_cpu_features_equal_one_pass(kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """``features`` splits many CPU frames into chunks: the tokens (and their gradients) are the one pass's."""
    import vmbrl3_sb3.nets.encoders as encoders

    torch.manual_seed(0)
    enc = make_encoder(kind, PRESETS["tiny"]).eval()
    images = torch.randint(0, 256, (2, 5, 3, 64, 64), dtype=torch.uint8)
    whole = enc.features(images)
    monkeypatch.setattr(encoders, "CPU_FEATURE_CHUNK", 3)
    chunked = enc.features(images)
    assert chunked.shape == whole.shape == (2, 5, enc.num_tokens, enc.token_dim)
    torch.testing.assert_close(chunked, whole, rtol=1e-5, atol=1e-5)
    chunked.square().sum().backward()
    chunked_grads = {name: p.grad.clone() for name, p in enc.named_parameters() if p.grad is not None}
    enc.zero_grad()
    monkeypatch.setattr(encoders, "CPU_FEATURE_CHUNK", 10**6)
    enc.features(images).square().sum().backward()
    assert chunked_grads
    for name, p in enc.named_parameters():
        if name in chunked_grads:
            torch.testing.assert_close(chunked_grads[name], p.grad, rtol=1e-4, atol=1e-5)
