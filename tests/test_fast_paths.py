"""The speed-ups that change no math compute what the plain PyTorch pieces compute (benchmarks: the speed)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vmbrl3_sb3.nets.common import _attention, mlp, native_bf16
from vmbrl3_sb3.nets.elu import ELU, elu
from vmbrl3_sb3.nets.optim import adam


def test_elu_matches_torch_forward_and_backward():
    x = (torch.randn(4000, 50) * 4).requires_grad_()
    ref = x.detach().clone().requires_grad_()
    grad = torch.randn_like(x)
    ours, theirs = elu(x), F.elu(ref)
    ours.backward(grad)
    theirs.backward(grad)
    assert (ours - theirs).abs().max() <= 1e-7  # exp(x) - 1 against expm1(x): float32 rounding only
    assert (x.grad - ref.grad).abs().max() <= 1e-6
    assert torch.autograd.gradcheck(elu, (torch.randn(30, 4, dtype=torch.float64, requires_grad=True),))


def test_elu_keeps_dtype_and_special_values():
    x = torch.tensor([float("nan"), -float("inf"), float("inf"), 0.0, -3.0, 2.0])
    out = elu(x)
    assert out[0].isnan() and out[1] == -1 and out[2] == float("inf") and out[3] == 0
    assert torch.allclose(out[4:], F.elu(x[4:]))
    assert elu(torch.randn(5, dtype=torch.bfloat16)).dtype == torch.bfloat16


def test_networks_use_the_fast_elu():
    net = mlp(8, 2, 16, 2)
    assert any(isinstance(m, ELU) for m in net) and not any(isinstance(m, nn.ELU) for m in net)


def test_fused_adam_matches_the_per_parameter_loop():
    torch.manual_seed(0)
    ours, theirs = nn.Linear(20, 7), nn.Linear(20, 7)
    theirs.load_state_dict(ours.state_dict())
    opt_ours = adam(ours.parameters(), lr=1e-3, eps=1e-5)
    opt_theirs = torch.optim.Adam(theirs.parameters(), lr=1e-3, eps=1e-5, foreach=False)
    assert opt_ours.defaults["fused"]
    for _ in range(5):
        x = torch.randn(32, 20)
        for net, opt in ((ours, opt_ours), (theirs, opt_theirs)):
            opt.zero_grad()
            net(x).pow(2).mean().backward()
            opt.step()
    for a, b in zip(ours.parameters(), theirs.parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-6)
    assert not torch.equal(ours.weight, nn.Linear(20, 7).weight)  # it did move


def test_cpu_bf16_attention_matches_the_float32_kernel():
    q, k, v = torch.randn(3, 8, 2, 16, 8).unbind(0)
    reference = F.scaled_dot_product_attention(q, k, v)
    low = _attention(q.bfloat16(), k.bfloat16(), v.bfloat16())
    assert low.dtype == torch.bfloat16
    assert (low.float() - reference).abs().max() < 0.05
    assert torch.equal(_attention(q, k, v), reference)


def test_native_bf16_follows_the_cpu_features(monkeypatch):
    cpu = torch.device("cpu")
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert not native_bf16(cpu)  # emulated bf16 is slower than float32: "auto" stays float32
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert native_bf16(cpu)
    assert native_bf16(torch.device("cuda")) and not native_bf16(torch.device("meta"))
