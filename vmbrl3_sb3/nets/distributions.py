"""Action distributions for continuous actions in [-1, 1], as DreamerV2's ``DistLayer``.

Each distribution is over a vector of ``A`` independent action dimensions: ``log_prob`` and
``entropy`` sum over the last axis, the way ``tfd.Independent(..., 1)`` does. The API follows
SB3's distributions and TensorFlow Probability: ``rsample``, ``sample``, ``log_prob``,
``entropy`` and ``mode()`` (a method).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def _std_normal_pdf(x: Tensor) -> Tensor:
    return torch.exp(-0.5 * x.square() - _LOG_SQRT_2PI)


class ActionDistribution:
    """Base class: a batch of ``(...,)`` distributions over actions of shape ``(..., A)``."""

    def rsample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> Tensor:
        """Reparameterised sample, shape ``sample_shape + (..., A)``, differentiable."""
        raise NotImplementedError

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> Tensor:
        """Sample without gradients, shape ``sample_shape + (..., A)``."""
        with torch.no_grad():
            return self.rsample(sample_shape)

    def log_prob(self, action: Tensor) -> Tensor:
        """Log-density of ``action`` (..., A), summed over A: shape (...)."""
        raise NotImplementedError

    def entropy(self) -> Tensor:
        """Entropy summed over A: shape (...)."""
        raise NotImplementedError

    def mode(self) -> Tensor:
        """Deterministic action (..., A)."""
        raise NotImplementedError


class TruncNormal(ActionDistribution):
    """Normal(loc, scale) truncated to [low, high], as DreamerV2's ``TruncNormalDist``.

    Samples come from the inverse CDF, so ``rsample`` is differentiable w.r.t. ``loc`` and
    ``scale``; they are then clipped ``clip`` inside the bounds with a straight-through gradient.
    ``loc`` must lie inside [low, high] (true for ``tanh`` means), so the standardised bounds
    satisfy alpha <= 0 <= beta, the normaliser Z stays large and both tails are computed
    without cancellation.

    :param loc: mean of the untruncated normal (..., A), inside [low, high].
    :param scale: its standard deviation (..., A), positive.
    """

    def __init__(self, loc: Tensor, scale: Tensor, low: float = -1.0, high: float = 1.0, clip: float = 1e-6):
        self.loc, self.scale = loc, scale
        self.low, self.high, self.clip = low, high, clip
        self._alpha = (low - loc) / scale
        self._beta = (high - loc) / scale
        self._cdf_alpha = torch.special.ndtr(self._alpha)
        self._sf_beta = torch.special.ndtr(-self._beta)
        self._z = 1.0 - self._cdf_alpha - self._sf_beta

    def rsample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> Tensor:
        shape = torch.Size(sample_shape) + self.loc.shape
        u = torch.rand(shape, dtype=self.loc.dtype, device=self.loc.device)
        # Invert the CDF from whichever tail is nearer: p = P(X < x), q = P(X > x) = 1 - p.
        p = self._cdf_alpha + u * self._z
        q = self._sf_beta + (1.0 - u) * self._z
        lower = p < 0.5
        tiny = torch.finfo(p.dtype).tiny
        half = torch.full_like(p, 0.5)
        p = torch.where(lower, p, half).clamp_min(tiny)
        q = torch.where(lower, half, q).clamp_min(tiny)
        std = torch.where(lower, torch.special.ndtri(p), -torch.special.ndtri(q))
        event = self.loc + self.scale * std
        clipped = event.clamp(self.low + self.clip, self.high - self.clip)
        return event + (clipped - event).detach()

    def log_prob(self, action: Tensor) -> Tensor:
        x = (action - self.loc) / self.scale
        logp = -0.5 * x.square() - _LOG_SQRT_2PI - self.scale.log() - self._z.log()
        inside = (action >= self.low) & (action <= self.high)
        return torch.where(inside, logp, torch.full_like(logp, -math.inf)).sum(-1)

    def entropy(self) -> Tensor:
        a, b, z = self._alpha, self._beta, self._z
        tails = (a * _std_normal_pdf(a) - b * _std_normal_pdf(b)) / (2.0 * z)
        ent = 0.5 + _LOG_SQRT_2PI + self.scale.log() + z.log() + tails
        return ent.sum(-1)

    def mode(self) -> Tensor:
        return self.loc


class TanhNormal(ActionDistribution):
    """tanh(Normal(loc, scale)), as DreamerV2's ``tanh_normal`` (Normal + ``TanhBijector``).

    ``entropy`` is the normal's entropy plus a Monte Carlo estimate of E[log |d tanh(u)/du|]
    from ``entropy_samples`` reparameterised samples (DreamerV2's ``SampleDist`` estimates the
    whole entropy from 100 samples). ``mode()`` is tanh(loc) (DreamerV2 picks the most likely of
    100 samples).

    :param loc: mean before the tanh (..., A).
    :param scale: standard deviation before the tanh (..., A), positive.
    """

    def __init__(self, loc: Tensor, scale: Tensor, entropy_samples: int = 16, eps: float = 1e-6):
        self.loc, self.scale = loc, scale
        self.entropy_samples, self.eps = entropy_samples, eps

    @staticmethod
    def _log_det_jacobian(u: Tensor) -> Tensor:
        """log(1 - tanh(u)^2), computed stably for large |u|."""
        return 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))

    def _rsample_pre_tanh(self, sample_shape: torch.Size | tuple[int, ...]) -> Tensor:
        shape = torch.Size(sample_shape) + self.loc.shape
        noise = torch.randn(shape, dtype=self.loc.dtype, device=self.loc.device)
        return self.loc + self.scale * noise

    def rsample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> Tensor:
        return torch.tanh(self._rsample_pre_tanh(sample_shape))

    def log_prob(self, action: Tensor) -> Tensor:
        u = torch.atanh(action.clamp(-1.0 + self.eps, 1.0 - self.eps))
        x = (u - self.loc) / self.scale
        logp = -0.5 * x.square() - _LOG_SQRT_2PI - self.scale.log() - self._log_det_jacobian(u)
        return logp.sum(-1)

    def entropy(self) -> Tensor:
        normal = 0.5 + _LOG_SQRT_2PI + self.scale.log()
        u = self._rsample_pre_tanh((self.entropy_samples,))
        return (normal + self._log_det_jacobian(u).mean(0)).sum(-1)

    def mode(self) -> Tensor:
        return torch.tanh(self.loc)


ACTION_DISTS = ("trunc_normal", "tanh_normal")


def make_action_dist(name: str, raw: Tensor, min_std: float = 0.1) -> ActionDistribution:
    """Build the action distribution ``name`` from a network output, as DreamerV2's ``DistLayer``.

    :param name: ``"trunc_normal"`` (mean tanh(m), std 2 sigmoid(s / 2) + min_std) or
        ``"tanh_normal"`` (pre-tanh mean 5 tanh(m / 5), std softplus(s) + min_std).
    :param raw: (..., 2A): raw means m, then raw standard deviations s.
    :param min_std: lower bound added to the standard deviation.
    """
    mean, std = raw.float().chunk(2, dim=-1)  # float32 also under autocast: ndtri has no bfloat16 kernel
    if name == "trunc_normal":
        return TruncNormal(torch.tanh(mean), 2.0 * torch.sigmoid(std / 2.0) + min_std)
    if name == "tanh_normal":
        return TanhNormal(5.0 * torch.tanh(mean / 5.0), F.softplus(std) + min_std)
    raise ValueError(f"Unknown action distribution {name!r}. Choose one of {list(ACTION_DISTS)}.")


__all__ = ["ACTION_DISTS", "ActionDistribution", "TanhNormal", "TruncNormal", "make_action_dist"]
