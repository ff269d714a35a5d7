"""Behavior learning in imagination: DreamerV2's actor-critic for continuous actions.

The actor is trained by backpropagating lambda-returns through the learned dynamics
(``actor_grad="dynamics"``), the critic regresses the same returns, computed with a slow target
critic that is hard-copied every ``target_update_interval`` updates.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn
from torch.profiler import record_function

from vmbrl3_sb3.agent.health import NumericalGuard
from vmbrl3_sb3.nets.common import autocast, mlp
from vmbrl3_sb3.nets.distributions import ACTION_DISTS, ActionDistribution, make_action_dist
from vmbrl3_sb3.nets.optim import adam

PolicyFn = Callable[[Tensor], Tensor]
ImagineFn = Callable[[PolicyFn, Any, int], Tensor]
HeadFn = Callable[[Tensor], Tensor]


def lambda_return(reward: Tensor, value: Tensor, discount: Tensor, bootstrap: Tensor, lambda_: float) -> Tensor:
    """TD(lambda) returns, DreamerV2's ``lambda_return`` along axis 0.

    R_t = r_t + d_t * ((1 - lambda) * v_{t+1} + lambda * R_{t+1}), with v_H = R_H = bootstrap.
    lambda = 1 gives discounted Monte Carlo returns plus the bootstrap, lambda = 0 one-step TD.

    :param reward: (H, N) rewards r_t.
    :param value: (H, N) values v_t (only v_1 .. v_{H-1} are used).
    :param discount: (H, N) discounts d_t.
    :param bootstrap: (N,) value of the state after the last step.
    :return: (H, N) returns R_t.
    """
    next_value = torch.cat([value[1:], bootstrap[None]], 0)
    inputs = reward + discount * (1.0 - lambda_) * next_value
    last = bootstrap
    returns = []
    for t in reversed(range(reward.shape[0])):
        last = inputs[t] + discount[t] * lambda_ * last
        returns.append(last)
    return torch.stack(returns[::-1], 0)


class ActorCritic(nn.Module):
    """DreamerV2's actor-critic, trained on imagined rollouts of a world model.

    Its settings have no defaults here: :class:`~vmbrl3_sb3.agent.vmbrl3.VMBRL3`'s signature holds them.

    :param feat_dim: F, width of the model state features.
    :param action_dim: A, continuous actions in [-1, 1].
    :param units: width of the actor and critic MLPs.
    :param layers: hidden layers of those MLPs.
    :param actor_dist: ``"trunc_normal"`` (DreamerV2's default) or ``"tanh_normal"``.
    :param actor_lr: Adam learning rate of the actor.
    :param critic_lr: Adam learning rate of the critic.
    :param eps: Adam epsilon of both.
    :param grad_clip: global gradient-norm clip of each.
    :param gamma: discount factor.
    :param lambda_: lambda of the returns.
    :param entropy_coef: scale of the actor's entropy bonus.
    :param target_update_interval: updates between hard copies of the critic into the target.
    :param horizon: imagination horizon H.
    :param norm: LayerNorm in the MLPs' hidden layers.
    """

    def __init__(
        self,
        feat_dim: int,
        action_dim: int,
        units: int,
        layers: int,
        *,
        actor_dist: str,
        actor_lr: float,
        critic_lr: float,
        eps: float,
        grad_clip: float,
        gamma: float,
        lambda_: float,
        entropy_coef: float,
        target_update_interval: int,
        horizon: int,
        norm: bool = True,
    ):
        super().__init__()
        if actor_dist not in ACTION_DISTS:
            raise ValueError(f"Unknown actor_dist {actor_dist!r}. Choose one of {list(ACTION_DISTS)}.")
        self.actor_dist = actor_dist
        self.grad_clip = grad_clip
        self.gamma = gamma
        self.lambda_ = lambda_
        self.entropy_coef = entropy_coef
        self.target_update_interval = target_update_interval
        self.horizon = horizon
        self.actor = mlp(feat_dim, 2 * action_dim, units, layers, norm=norm)
        self.critic = mlp(feat_dim, 1, units, layers, norm=norm)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.parameters(), lr=actor_lr, eps=eps)
        self.critic_optimizer = adam(self.critic.parameters(), lr=critic_lr, eps=eps)
        self.updates = 0
        self._guard = NumericalGuard()

    def policy(self, feat: Tensor) -> ActionDistribution:
        """Action distribution for features (..., F), over actions (..., A)."""
        return make_action_dist(self.actor_dist, self.actor(feat))

    @torch.no_grad()
    def act(self, feat: Tensor, deterministic: bool) -> Tensor:
        """Actions (N, A) in [-1, 1] for features (N, F): the mode, or a sample."""
        dist = self.policy(feat)
        return dist.mode() if deterministic else dist.sample()

    def value(self, feat: Tensor) -> Tensor:
        """Critic's value (...) of features (..., F)."""
        return self.critic(feat).squeeze(-1)

    def train_step(
        self,
        start: Any,
        imagine: ImagineFn,
        reward_fn: HeadFn,
        cont_fn: HeadFn | None,
        guard: NumericalGuard | None = None,
        autocast_dtype: torch.dtype | None = None,
    ) -> dict[str, float]:
        """One actor and one critic update on rollouts imagined from ``start``.

        :param start: N detached start states, passed through to ``imagine``.
        :param imagine: ``imagine(policy_fn, start, horizon)`` returns feats (H+1, N, F), index 0
            the start, differentiable w.r.t. the actions that ``policy_fn(feat) -> (N, A)`` gave.
        :param reward_fn: feats (H+1, N, F) -> rewards (H+1, N).
        :param cont_fn: feats (H+1, N, F) -> continuation probabilities (H+1, N); ``None``
            means no terminations. To use the replay's true ``1 - is_terminal`` for the start
            states (DreamerV2), let ``cont_fn`` put it at index 0.
        :param guard: skips the actor or critic step when its loss or gradients are not finite
            (and counts it); a private one by default.
        :param autocast_dtype: run the forward passes under ``torch.autocast`` with this dtype (e.g.
            bfloat16 on a GPU); rewards, values and returns are computed in float32, backward passes outside.
        :return: scalar metrics.
        """
        guard = guard if guard is not None else self._guard
        entropies: list[Tensor] = []
        device = next(self.parameters()).device.type

        def amp() -> torch.autocast:
            return autocast(device, autocast_dtype)

        def policy_fn(feat: Tensor) -> Tensor:
            dist = self.policy(feat.detach())
            entropies.append(dist.entropy())
            return dist.rsample()

        with record_function("imagine"), amp():
            feats = imagine(policy_fn, start, self.horizon)
        if len(entropies) != feats.shape[0] - 1:
            raise RuntimeError(f"imagine made {len(entropies)} policy calls for {feats.shape[0] - 1} steps")
        with amp():
            reward = reward_fn(feats).float()
            cont = torch.ones_like(reward) if cont_fn is None else cont_fn(feats).float()
            target_value = self.target_critic(feats).squeeze(-1).float()
        discount = self.gamma * cont
        # weight_t = prod_{k<t} discount_k: the chance that imagined step t is still reached.
        weight = torch.cumprod(torch.cat([torch.ones_like(discount[:1]), discount[:-1]], 0), 0).detach()
        target = lambda_return(
            reward[:-1], target_value[:-1], discount[:-1], bootstrap=target_value[-1], lambda_=self.lambda_
        )

        # Dynamics backprop: the gradient of the returns flows through the world model into the
        # actions. backward(inputs=...) accumulates it into the actor's parameters only, so the
        # world model's and the critics' .grad stay untouched.
        entropy = torch.stack(entropies, 0).float()
        actor_loss = -(weight[:-1] * (target + self.entropy_coef * entropy)).mean()
        with record_function("actor_update"):
            actor_grad_norm = guard.step(
                "actor", self.actor_optimizer, actor_loss, self.actor.parameters(), self.grad_clip, inputs_only=True
            )

        # The critic's value head is a unit-variance normal: -log_prob = 0.5 * error^2 + const.
        with record_function("critic_update"):
            with amp():
                value = self.value(feats[:-1].detach()).float()
            critic_loss = (weight[:-1] * 0.5 * (value - target.detach()).square()).mean()
            critic_grad_norm = guard.step(
                "critic", self.critic_optimizer, critic_loss, self.critic.parameters(), self.grad_clip, inputs_only=True
            )

        self.updates += 1
        if self.updates % self.target_update_interval == 0:
            self.update_target()

        names = ("actor_loss", "critic_loss", "actor_entropy", "imagined_reward_mean", "value_mean", "target_mean")
        values = torch.stack(
            [actor_loss, critic_loss, entropy.mean(), reward.mean(), value.mean(), target.mean()]
        ).detach()
        metrics = dict(zip(names, values.tolist(), strict=True))
        metrics.update(actor_grad_norm=actor_grad_norm, critic_grad_norm=critic_grad_norm)
        return metrics

    @torch.no_grad()
    def update_target(self) -> None:
        """Hard-copy the critic into the target critic (DreamerV2's slow target, fraction 1)."""
        self.target_critic.load_state_dict(self.critic.state_dict())

    def get_extra_state(self) -> dict[str, int]:
        return {"updates": self.updates}

    def set_extra_state(self, state: dict[str, int]) -> None:
        self.updates = int(state["updates"])


__all__ = ["ActorCritic", "lambda_return"]
