"""Small shared pieces: the MLP used by every head, 2D sin-cos positions, a transformer stack."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel

from vmbrl3_sb3.nets.elu import ELU


def mlp(in_dim: int, out_dim: int, units: int, layers: int, norm: bool = True) -> nn.Sequential:
    """``layers`` hidden layers of ``units`` (Linear -> LayerNorm -> ELU, as DreamerV2), then a linear output."""
    mods: list[nn.Module] = []
    dim = in_dim
    for _ in range(layers):
        mods.append(nn.Linear(dim, units, bias=not norm))
        if norm:
            mods.append(nn.LayerNorm(units))
        mods.append(ELU())
        dim = units
    mods.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*mods)


def sincos_2d(grid: int, dim: int) -> torch.Tensor:
    """Fixed 2D sin-cos positional embedding (MAE), shape (grid*grid, dim); dim divisible by 4."""
    if dim % 4:
        raise ValueError(f"sin-cos embedding needs a width divisible by 4, got {dim}")
    quarter = dim // 4
    omega = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float32) / quarter))
    coords = torch.arange(grid, dtype=torch.float32)
    yy, xx = torch.meshgrid(coords, coords, indexing="ij")
    out_y = yy.reshape(-1, 1) * omega[None]
    out_x = xx.reshape(-1, 1) * omega[None]
    return torch.cat([out_y.sin(), out_y.cos(), out_x.sin(), out_x.cos()], dim=1)


def _attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``scaled_dot_product_attention`` over (N, heads, L, d); on the CPU under bf16 autocast by its math
    backend, since the CPU's bf16 flash kernel is about 2x slower than it at these short sequences (L <= 64)."""
    if q.device.type == "cpu" and q.dtype == torch.bfloat16:
        with sdpa_kernel(SDPBackend.MATH):
            return F.scaled_dot_product_attention(q, k, v)
    return F.scaled_dot_product_attention(q, k, v)


class Transformer(nn.TransformerEncoder):
    """Pre-norm transformer blocks (MHSA + GELU MLP of ratio 4) over (N, L, width), batch first.

    The modules, parameter names and initialisation are ``nn.TransformerEncoder``'s (checkpoints load
    either way); the forward pass is written out: the packed q/k/v projection is viewed per head and
    fed to ``scaled_dot_product_attention`` directly, without ``nn.MultiheadAttention``'s sequence-first
    transposes and copies (same outputs; ~15% faster forward + backward on the CPU).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        n, length, width = x.shape
        for layer in self.layers:
            attn = layer.self_attn
            heads = attn.num_heads
            qkv = F.linear(layer.norm1(x), attn.in_proj_weight, attn.in_proj_bias)
            q, k, v = qkv.view(n, length, 3, heads, width // heads).permute(2, 0, 3, 1, 4)
            out = _attention(q, k, v).transpose(1, 2).reshape(n, length, width)
            x = x + attn.out_proj(out)
            x = x + layer.linear2(F.gelu(layer.linear1(layer.norm2(x))))
        return x


def transformer(width: int, heads: int, depth: int) -> Transformer:
    """``depth`` pre-norm blocks of width ``width`` with ``heads`` heads (no dropout), input (N, L, width)."""
    layer = nn.TransformerEncoderLayer(
        d_model=width,
        nhead=heads,
        dim_feedforward=4 * width,
        dropout=0.0,
        activation="gelu",
        batch_first=True,
        norm_first=True,
    )
    return Transformer(layer, num_layers=depth, enable_nested_tensor=False)


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` runs bfloat16 matmuls natively: CUDA, or a CPU with AVX512-BF16 or AMX (where they are
    2x or more the float32 ones; elsewhere bf16 is emulated and slower)."""
    if device.type == "cuda":
        return True
    if device.type != "cpu":
        return False
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")  # torch.cpu's (private) CPU-feature probes
    return any(getattr(torch.cpu, name, lambda: False)() for name in probes)


def autocast(device_type: str, dtype: torch.dtype | None) -> torch.autocast:
    """``torch.autocast`` to ``dtype`` on ``device_type``, or a disabled one when ``dtype`` is None."""
    return torch.autocast(device_type, dtype=dtype or torch.bfloat16, enabled=dtype is not None)


def init_linear(module: nn.Module) -> None:
    """Xavier-uniform weights and zero biases for every Linear in ``module`` (MAE's init)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def param_count(module: nn.Module) -> int:
    """Number of parameters of ``module``."""
    return sum(p.numel() for p in module.parameters())


__all__ = ["Transformer", "autocast", "mlp", "native_bf16", "sincos_2d", "transformer", "init_linear", "param_count"]
