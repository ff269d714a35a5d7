"""Recurrent state-space model with discrete latents (DreamerV2), action-free or action-conditional.

State at time t: ``deter`` h_t (N, deter) and ``stoch`` z_t (N, stoch, classes), a one-hot sample with
straight-through gradients. ``feat`` = concat(h_t, flat z_t), the input of every head.

- sequence model  h_t = GRU(h_{t-1}, [z_{t-1}, a_{t-1}])   (no action when ``action_dim == 0``)
- posterior       q(z_t | h_t, x_t)   x_t: whatever the owner feeds (MAE embedding, task-agnostic state)
- prior           p(z_t | h_t)

The posterior's first layer is split into an h-part and an x-part, so the x-part is computed for all time
steps at once outside the scan (:meth:`project_posterior_input`); the prior is applied to all h_t after it.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from vmbrl3_sb3.nets.common import mlp
from vmbrl3_sb3.nets.elu import ELU


class State(NamedTuple):
    """Latent state; leading dims are batch (and time): deter (..., deter), stoch (..., stoch, classes)."""

    deter: torch.Tensor
    stoch: torch.Tensor

    def feat(self) -> torch.Tensor:
        """(..., deter + stoch * classes)."""
        return torch.cat([self.deter, self.stoch.flatten(-2)], -1)

    def detach(self) -> State:
        """The same state cut from the autograd graph."""
        return State(self.deter.detach(), self.stoch.detach())

    def flatten(self) -> State:
        """Merge the two leading (batch, time) dims into one."""
        return State(self.deter.flatten(0, 1), self.stoch.flatten(0, 1))


def categorical_kl(lhs_logits: torch.Tensor, rhs_logits: torch.Tensor) -> torch.Tensor:
    """KL(lhs || rhs) of independent categoricals given log-probabilities (..., stoch, classes) -> (...)."""
    return (lhs_logits.exp() * (lhs_logits - rhs_logits)).sum((-2, -1))


def kl_balance_loss(
    post_logits: torch.Tensor, prior_logits: torch.Tensor, balance: float, free_nats: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """DreamerV2's balanced KL with free nats (applied to the batch mean, ``free_avg``).

    loss = balance * max(mean KL(sg(q) || p), free) + (1 - balance) * max(mean KL(q || sg(p)), free)
    ``balance`` weighs training the prior towards the posterior. Returns (loss, mean KL value).
    """
    kl_prior = categorical_kl(post_logits.detach(), prior_logits).mean()
    kl_post = categorical_kl(post_logits, prior_logits.detach()).mean()
    loss = balance * kl_prior.clamp(min=free_nats) + (1 - balance) * kl_post.clamp(min=free_nats)
    return loss, kl_prior.detach()


class RSSM(nn.Module):
    """DreamerV2 RSSM with ``stoch`` categoricals of ``classes`` classes.

    :param deter: GRU state size.
    :param hidden: width of the input, prior and posterior layers.
    :param stoch: number of categorical latents.
    :param classes: classes per latent.
    :param action_dim: action size; 0 makes the model action-free (stage 2).
    :param post_in_dim: size of the posterior's input x_t.
    :param unimix: uniform mixture of the categoricals (0.01 = 1%).
    """

    def __init__(
        self,
        deter: int,
        hidden: int,
        stoch: int,
        classes: int,
        action_dim: int,
        post_in_dim: int,
        unimix: float = 0.01,
    ) -> None:
        super().__init__()
        self.deter_dim, self.stoch, self.classes = deter, stoch, classes
        self.action_dim, self.post_in_dim, self.unimix = action_dim, post_in_dim, unimix
        self.img_in = nn.Sequential(
            nn.Linear(stoch * classes + action_dim, hidden, bias=False), nn.LayerNorm(hidden), ELU()
        )
        self.gru = nn.GRUCell(hidden, deter)
        self.prior_net = mlp(deter, stoch * classes, hidden, 1)
        self.post_h = nn.Linear(deter, hidden, bias=False)
        self.post_x = nn.Linear(post_in_dim, hidden, bias=False)
        self.post_out = nn.Sequential(nn.LayerNorm(hidden), ELU(), nn.Linear(hidden, stoch * classes))

    @property
    def feat_dim(self) -> int:
        """Size of :meth:`State.feat`: deterministic plus flattened one-hot stochastic state."""
        return self.deter_dim + self.stoch * self.classes

    def initial(self, batch: int, device: torch.device | str | None = None) -> State:
        """The all-zero state of ``batch`` sequences: deter (B, H), stoch (B, S, C)."""
        device = device or self.gru.weight_hh.device
        return State(
            torch.zeros(batch, self.deter_dim, device=device),
            torch.zeros(batch, self.stoch, self.classes, device=device),
        )

    def _logits(self, raw: torch.Tensor) -> torch.Tensor:
        """Log-probabilities with the uniform mix, (..., stoch * classes) -> (..., stoch, classes)."""
        probs = F.softmax(raw.float().unflatten(-1, (self.stoch, self.classes)), -1)  # float32 under autocast too
        if self.unimix > 0:
            probs = (1 - self.unimix) * probs + self.unimix / self.classes
        return probs.log()

    @staticmethod
    def sample(logits: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """One-hot sample (mode if ``deterministic``) with straight-through gradients."""
        probs = logits.exp()
        if deterministic:
            index = probs.argmax(-1)
        else:  # inverse CDF: one uniform per latent (multinomial draws one exponential per class: ~3x slower)
            uniform = torch.rand(*probs.shape[:-1], 1, dtype=probs.dtype, device=probs.device)
            index = (probs.cumsum(-1) < uniform * probs.sum(-1, keepdim=True)).sum(-1).clamp_(max=probs.shape[-1] - 1)
        one_hot = torch.zeros_like(probs).scatter_(-1, index.unsqueeze(-1), 1.0)
        return one_hot + probs - probs.detach()

    def project_posterior_input(self, x: torch.Tensor) -> torch.Tensor:
        """x-part of the posterior's first layer, for any leading dims: (..., post_in_dim) -> (..., hidden)."""
        return self.post_x(x)

    def img_step(self, prev: State, prev_action: torch.Tensor | None) -> torch.Tensor:
        """Sequence model: h_t from (h_{t-1}, z_{t-1}, a_{t-1}) -> (N, deter)."""
        x = prev.stoch.flatten(-2)
        if self.action_dim:
            x = torch.cat([x, prev_action], -1)
        return self.gru(self.img_in(x), prev.deter)

    def prior_logits(self, deter: torch.Tensor) -> torch.Tensor:
        """Logits of the prior p(z_t | h_t): (..., H) -> (..., S, C)."""
        return self._logits(self.prior_net(deter))

    def posterior_logits(self, deter: torch.Tensor, x_proj: torch.Tensor) -> torch.Tensor:
        """Logits of the posterior q(z_t | h_t, x_t) from the deterministic state and the projected input:
        (..., H), (..., hidden) -> (..., S, C)."""
        return self._logits(self.post_out(self.post_h(deter) + x_proj))

    def obs_step(
        self, prev: State, prev_action: torch.Tensor | None, x_proj: torch.Tensor, deterministic: bool = False
    ) -> tuple[State, torch.Tensor]:
        """One filtering step: returns the posterior state and its logits (N, stoch, classes)."""
        deter = self.img_step(prev, prev_action)
        logits = self.posterior_logits(deter, x_proj)
        return State(deter, self.sample(logits, deterministic)), logits

    def observe(
        self, x_proj: torch.Tensor, actions: torch.Tensor | None, start: State | None = None
    ) -> tuple[State, torch.Tensor, torch.Tensor]:
        """Filter a batch of sequences.

        :param x_proj: projected posterior inputs (B, T, hidden) from :meth:`project_posterior_input`.
        :param actions: (B, T, A), ``actions[:, t]`` being the action that led to step t (zeros at the
            first step); None for an action-free model.
        :param start: state before step 0 (zeros by default).
        :return: posterior states (B, T, ...), posterior logits and prior logits (B, T, stoch, classes).
        """
        batch, steps = x_proj.shape[:2]
        state = start if start is not None else self.initial(batch, x_proj.device)
        deters, stochs, post = [], [], []
        for t in range(steps):
            state, logits = self.obs_step(state, actions[:, t] if self.action_dim else None, x_proj[:, t])
            deters.append(state.deter)
            stochs.append(state.stoch)
            post.append(logits)
        states = State(torch.stack(deters, 1), torch.stack(stochs, 1))
        return states, torch.stack(post, 1), self.prior_logits(states.deter)

    def imagine_step(self, prev: State, action: torch.Tensor | None, deterministic: bool = False) -> State:
        """One step of the prior: h_t from the sequence model, z_t sampled from p(z_t | h_t) (its mode if
        ``deterministic``)."""
        deter = self.img_step(prev, action)
        return State(deter, self.sample(self.prior_logits(deter), deterministic))
