"""The world models of stages 2 and 3, over MAE tokens e_t (B, T, L, D).

- :class:`TaskAgnosticModel` (stage 2, eq. 3-4): action-free RSSM; posterior q(z_tf | h_tf, embed(e_t)).
- :class:`TaskConditionalModel` (stage 3, eq. 5): RSSM with actions whose posterior takes the
  task-agnostic state (h_tf, z_tf) (and optionally the embedding), plus reward and continuation heads.
- :class:`WorldModel`: the stack of the two with the loss of eq. 6, and the paper's ablations
  (``scratch``: the stack without pre-trained weights; ``naive_finetune``: one action-conditional model
  initialised from the task-agnostic one, no stack).

The paper's subscript ``tf`` (task-free) marks the task-agnostic model: its symbols h_tf, z_tf and the logged
``train/tf_*`` losses keep it; names in the code spell ``task_agnostic`` and ``task_conditional`` out.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn
from torch.profiler import record_function

from vmbrl3_sb3.agent.intrinsic import IntrinsicBonus
from vmbrl3_sb3.common.presets import VARIANTS, SizePreset
from vmbrl3_sb3.nets.common import mlp, sincos_2d, transformer
from vmbrl3_sb3.nets.rssm import RSSM, State, kl_balance_loss


def _grid(num_tokens: int) -> int:
    grid = math.isqrt(num_tokens)
    if grid * grid != num_tokens:
        raise ValueError(f"tokens must form a square grid, got {num_tokens}")
    return grid


class TokenEncoder(nn.Module):
    """The world model's 2-layer transformer over MAE tokens, mean-pooled: (..., L, D) -> (..., D)."""

    def __init__(self, token_dim: int, heads: int, layers: int) -> None:
        super().__init__()
        self.blocks = transformer(token_dim, heads, layers)
        self.norm = nn.LayerNorm(token_dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        lead = tokens.shape[:-2]
        x = self.blocks(tokens.reshape(-1, *tokens.shape[-2:]))
        return self.norm(x.mean(1)).view(*lead, -1)


class RepresentationPredictor(nn.Module):
    """p(e_t | h_t, z_t): a 2-layer transformer decoder from the latent feature to the L tokens.

    The feature is projected to a narrow code per token (L x ``code``), lifted to width D and added to L
    fixed sin-cos queries, so each token starts from its own function of the latent: (..., F) -> (..., L, D).
    Its negative log-likelihood is a unit-variance Gaussian's, 0.5 * squared error summed over (L, D).
    """

    def __init__(
        self, feat_dim: int, num_tokens: int, token_dim: int, heads: int, layers: int, code: int = 8
    ) -> None:
        super().__init__()
        self.code = code
        self.proj = nn.Linear(feat_dim, num_tokens * code)
        self.lift = nn.Linear(code, token_dim)
        self.register_buffer("queries", sincos_2d(_grid(num_tokens), token_dim), persistent=False)
        self.blocks = transformer(token_dim, heads, layers)
        self.out = nn.Sequential(nn.LayerNorm(token_dim), nn.Linear(token_dim, token_dim))

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        lead = feat.shape[:-1]
        codes = self.proj(feat.reshape(-1, feat.shape[-1])).view(-1, self.queries.shape[0], self.code)
        x = self.lift(codes) + self.queries
        return self.out(self.blocks(x)).view(*lead, *self.queries.shape)

    def nll(self, feat: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """Mean over the leading dims of 0.5 * sum of squared errors against (stop-gradient) tokens."""
        return 0.5 * (self(feat).float() - tokens.detach()).pow(2).sum((-2, -1)).mean()


class TaskAgnosticModel(nn.Module):
    """Stage 2 (eq. 3): token encoder, action-free RSSM and representation predictor.

    :param num_tokens: L, tokens per frame of the MAE.
    :param token_dim: D, token width.
    :param preset: widths.
    """

    def __init__(self, num_tokens: int, token_dim: int, preset: SizePreset) -> None:
        super().__init__()
        self.token_encoder = TokenEncoder(token_dim, preset.wm_heads, preset.wm_layers)
        self.rssm = RSSM(preset.deter, preset.hidden, preset.stoch, preset.classes, 0, token_dim)
        self.representation = RepresentationPredictor(
            self.rssm.feat_dim, num_tokens, token_dim, preset.wm_heads, preset.wm_layers
        )

    def observe(self, tokens: torch.Tensor) -> tuple[State, torch.Tensor, torch.Tensor, torch.Tensor]:
        """tokens (B, T, L, D) -> posterior states, posterior logits, prior logits, embeddings (B, T, D)."""
        embed = self.token_encoder(tokens)
        states, post, prior = self.rssm.observe(self.rssm.project_posterior_input(embed), None)
        return states, post, prior, embed

    def loss(
        self, tokens: torch.Tensor, kl_balance: float = 0.8, free_nats: float = 1.0, kl_scale: float = 1.0
    ) -> tuple[torch.Tensor, dict[str, float], State, torch.Tensor]:
        """Eq. 4: representation NLL + kl_scale * balanced KL. Returns loss, metrics, states, embed."""
        states, post, prior, embed = self.observe(tokens)
        rep = self.representation.nll(states.feat(), tokens)
        kl_loss, kl = kl_balance_loss(post, prior, kl_balance, free_nats)
        loss = rep + kl_scale * kl_loss
        return loss, {"tf_rep_loss": rep.item(), "tf_kl": kl.item(), "tf_loss": loss.item()}, states, embed

    @torch.no_grad()
    def open_loop(self, tokens: torch.Tensor, context: int, deterministic: bool = False) -> torch.Tensor:
        """Filter ``context`` frames, then predict the rest with the prior (sampled, or its mode when
        ``deterministic``): (B, T, L, D) -> (B, T-context, L, D)."""
        states, _, _, _ = self.observe(tokens[:, :context])
        state = State(states.deter[:, -1], states.stoch[:, -1])
        feats = []
        for _ in range(tokens.shape[1] - context):
            state = self.rssm.imagine_step(state, None, deterministic)
            feats.append(state.feat())
        return self.representation(torch.stack(feats, 1))


class TaskConditionalModel(nn.Module):
    """Stage 3 (eq. 5): action-conditional RSSM, representation, reward and continuation predictors.

    :param post_in_dim: size of the posterior input: the task-agnostic feature (h_tf, z_tf), plus the
        embedding when ``concat_embed``; or the embedding alone in the naive fine-tune ablation.
    :param action_dim: action size.
    :param num_tokens: L.
    :param token_dim: D.
    :param preset: widths.
    :param use_continuation: learn a continuation head, for tasks that terminate.
    """

    def __init__(
        self,
        post_in_dim: int,
        action_dim: int,
        num_tokens: int,
        token_dim: int,
        preset: SizePreset,
        use_continuation: bool,
    ) -> None:
        super().__init__()
        self.rssm = RSSM(preset.deter, preset.hidden, preset.stoch, preset.classes, action_dim, post_in_dim)
        feat = self.rssm.feat_dim
        self.representation = RepresentationPredictor(
            feat, num_tokens, token_dim, preset.wm_heads, preset.wm_layers
        )
        self.reward = mlp(feat, 1, preset.mlp_units, preset.mlp_layers)
        self.continuation = mlp(feat, 1, preset.mlp_units, preset.mlp_layers) if use_continuation else None

    def predict_reward(self, feat: torch.Tensor) -> torch.Tensor:
        """Predicted reward of a model state's features, (..., F) -> (...)."""
        return self.reward(feat).squeeze(-1)

    def predict_continuation(self, feat: torch.Tensor) -> torch.Tensor:
        """Probability that the episode goes on, (...)."""
        return torch.sigmoid(self.continuation(feat).squeeze(-1))


class Observation(NamedTuple):
    """What :meth:`WorldModel.observe` returns; task-agnostic fields are None in the naive ablation."""

    states: State
    post: torch.Tensor
    prior: torch.Tensor
    task_agnostic_states: State | None
    task_agnostic_post: torch.Tensor | None
    task_agnostic_prior: torch.Tensor | None
    embed: torch.Tensor


class WorldModel(nn.Module):
    """The stacked world model of stage 3 and its ablations.

    :param num_tokens: L.
    :param token_dim: D.
    :param action_dim: action size.
    :param preset: widths.
    :param variant: ``"vmbrl3"``, ``"scratch"`` or ``"naive_finetune"``.
    :param concat_embed: also feed the embedding to the task-conditional posterior (APV's ``concat_embed``).
    :param use_continuation: learn a continuation head.
    :param intrinsic_bonus: keep an :class:`~vmbrl3_sb3.agent.intrinsic.IntrinsicBonus` over the task-agnostic
        states (stacked variants only), added to the reward targets in :meth:`loss`.
    """

    def __init__(
        self,
        num_tokens: int,
        token_dim: int,
        action_dim: int,
        preset: SizePreset,
        *,
        variant: str,
        concat_embed: bool,
        use_continuation: bool,
        intrinsic_bonus: bool,
    ) -> None:
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"Unknown variant {variant!r}. Choose one of {list(VARIANTS)}.")
        self.variant, self.concat_embed = variant, concat_embed
        if variant == "naive_finetune":
            self.task_agnostic = None
            self.token_encoder = TokenEncoder(token_dim, preset.wm_heads, preset.wm_layers)
            post_in = token_dim
        else:
            self.task_agnostic = TaskAgnosticModel(num_tokens, token_dim, preset)
            self.token_encoder = None
            post_in = self.task_agnostic.rssm.feat_dim + (token_dim if concat_embed else 0)
        self.task_conditional = TaskConditionalModel(
            post_in, action_dim, num_tokens, token_dim, preset, use_continuation
        )
        if intrinsic_bonus and not self.stacked:
            raise ValueError("the intrinsic bonus reads the task-agnostic model's states: use a stacked variant "
                             "(vmbrl3 or scratch), or intrinsic_beta=0")
        self.intrinsic = IntrinsicBonus(self.task_agnostic.rssm.feat_dim) if intrinsic_bonus else None

    @property
    def stacked(self) -> bool:
        """Whether a task-agnostic model sits under this one (the VMBRL3 stack; False for ``naive_finetune``)."""
        return self.task_agnostic is not None

    def embed(self, tokens: torch.Tensor) -> torch.Tensor:
        """Encoder tokens (..., L, D) -> the posterior's embedding (..., E), by the task-agnostic model's token
        encoder when stacked (one token encoder for both models), else by this model's own."""
        encoder = self.task_agnostic.token_encoder if self.stacked else self.token_encoder
        return encoder(tokens)

    def posterior_input(self, embed: torch.Tensor, task_agnostic_states: State | None) -> torch.Tensor:
        """What the task-conditional posterior sees: the task-agnostic feature (h_tf, z_tf) (and the embedding
        with ``concat_embed``), or the embedding alone when not stacked."""
        if not self.stacked:
            return embed
        feat = task_agnostic_states.feat()
        return torch.cat([feat, embed], -1) if self.concat_embed else feat

    def observe(self, tokens: torch.Tensor, actions: torch.Tensor, frozen: bool = False) -> Observation:
        """Filter sequences: tokens (B, T, L, D), actions (B, T, A) -> both models' posteriors.

        With ``frozen`` the task-agnostic model runs without autograd (it is not trained).
        """
        task_agnostic_states = task_agnostic_post = task_agnostic_prior = None
        if self.stacked:
            with torch.set_grad_enabled(torch.is_grad_enabled() and not frozen), record_function("task_agnostic"):
                task_agnostic_states, task_agnostic_post, task_agnostic_prior, embed = self.task_agnostic.observe(
                    tokens)
        else:
            embed = self.embed(tokens)
        rssm = self.task_conditional.rssm
        x_proj = rssm.project_posterior_input(self.posterior_input(embed, task_agnostic_states))
        with record_function("task_conditional_scan"):
            states, post, prior = rssm.observe(x_proj, actions)
        return Observation(states, post, prior, task_agnostic_states, task_agnostic_post, task_agnostic_prior, embed)

    def loss(
        self,
        tokens: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        is_terminal: torch.Tensor,
        *,
        kl_balance: float = 0.8,
        free_nats: float = 1.0,
        kl_scale: float = 1.0,
        beta_pre: float = 0.0,
        frozen: bool = True,
        intrinsic_beta: float = 0.0,
    ) -> tuple[torch.Tensor, dict[str, float], Observation]:
        """Eq. 6 on a batch of sequences (B, T, ...).

        Representation NLL + reward NLL (+ continuation BCE) + kl_scale * balanced KL of the
        task-conditional model, plus ``beta_pre`` times the task-agnostic loss (eq. 4) when it is trained.
        With ``intrinsic_beta`` > 0 the reward head learns ``reward + intrinsic_beta * bonus`` (APV), on the
        first T - window + 1 steps (the bonus averages a window of task-agnostic states).
        """
        obs = self.observe(tokens, actions, frozen=frozen)
        task_conditional = self.task_conditional
        feat = obs.states.feat()
        rep = task_conditional.representation.nll(feat, tokens)
        metrics: dict[str, float] = {}
        predicted = task_conditional.predict_reward(feat).float()
        if intrinsic_beta > 0:
            if self.intrinsic is None:
                raise ValueError("intrinsic_beta > 0 needs a world model built with intrinsic_bonus=True")
            bonus = self.intrinsic(obs.task_agnostic_states.feat().detach())
            steps = bonus.shape[1]
            rewards, predicted = rewards[:, :steps] + intrinsic_beta * bonus, predicted[:, :steps]
            metrics["intrinsic_bonus"] = bonus.mean().item()
        reward = 0.5 * (predicted - rewards).pow(2).mean()
        kl_loss, kl = kl_balance_loss(obs.post, obs.prior, kl_balance, free_nats)
        loss = rep + reward + kl_scale * kl_loss
        metrics.update(rep_loss=rep.item(), reward_loss=reward.item(), kl=kl.item())
        if task_conditional.continuation is not None:
            cont = F.binary_cross_entropy_with_logits(
                task_conditional.continuation(feat).squeeze(-1).float(), 1.0 - is_terminal.float()
            )
            loss = loss + cont
            metrics["cont_loss"] = cont.item()
        if self.stacked and not frozen and beta_pre > 0:
            task_agnostic_rep = self.task_agnostic.representation.nll(obs.task_agnostic_states.feat(), tokens)
            task_agnostic_kl_loss, task_agnostic_kl = kl_balance_loss(
                obs.task_agnostic_post, obs.task_agnostic_prior, kl_balance, free_nats)
            loss = loss + beta_pre * (task_agnostic_rep + kl_scale * task_agnostic_kl_loss)
            metrics.update(tf_rep_loss=task_agnostic_rep.item(), tf_kl=task_agnostic_kl.item())  # train/tf_*: kept
        metrics["model_loss"] = loss.item()
        return loss, metrics, obs

    def imagine(
        self, policy: Callable[[torch.Tensor], torch.Tensor], start: State, horizon: int
    ) -> torch.Tensor:
        """Roll the task-conditional prior forward from ``start`` (N, ...) -> feats (horizon + 1, N, F).

        Only the task-conditional model imagines (the paper): ``policy(feat) -> action`` picks each action.
        """
        rssm = self.task_conditional.rssm
        state = start
        feats = [state.feat()]
        for _ in range(horizon):
            state = rssm.imagine_step(state, policy(feats[-1]))
            feats.append(state.feat())
        return torch.stack(feats, 0)

    @torch.no_grad()
    def open_loop(
        self, tokens: torch.Tensor, actions: torch.Tensor, context: int, deterministic: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Filter ``context`` frames, then predict the rest from the actions alone (the task-conditional prior).

        :param tokens: (B, T, L, D) tokens of the frames; only the first ``context`` are seen.
        :param actions: (B, T, A), ``actions[:, t]`` the action that led to frame t.
        :param context: frames filtered with the posterior, 1 <= context < T.
        :param deterministic: follow the prior's mode (else sample it).
        :return: predicted tokens (B, T - context, L, D) and rewards (B, T - context).
        """
        if not 1 <= context < tokens.shape[1]:
            raise ValueError(f"context must be in [1, {tokens.shape[1] - 1}], got {context}")
        obs = self.observe(tokens[:, :context], actions[:, :context], frozen=True)
        task_conditional = self.task_conditional
        rssm = task_conditional.rssm
        state = State(obs.states.deter[:, -1], obs.states.stoch[:, -1])
        feats = []
        for t in range(context, tokens.shape[1]):
            state = rssm.imagine_step(state, actions[:, t], deterministic)
            feats.append(state.feat())
        feat = torch.stack(feats, 1)
        return task_conditional.representation(feat), task_conditional.predict_reward(feat)

    def initial(self, batch: int, device: torch.device | str) -> tuple[State | None, State]:
        """Zero states of (task-agnostic, task-conditional) for acting."""
        task_agnostic = self.task_agnostic.rssm.initial(batch, device) if self.stacked else None
        return task_agnostic, self.task_conditional.rssm.initial(batch, device)

    def filter_step(
        self,
        tokens: torch.Tensor,
        prev_action: torch.Tensor,
        task_agnostic_state: State | None,
        state: State,
        deterministic: bool = False,
    ) -> tuple[State | None, State]:
        """One online step for acting: tokens (N, L, D) of the new frame and the previous action (N, A)."""
        embed = self.embed(tokens)
        if self.stacked:
            task_agnostic_rssm = self.task_agnostic.rssm
            embed_proj = task_agnostic_rssm.project_posterior_input(embed)
            task_agnostic_state, _ = task_agnostic_rssm.obs_step(task_agnostic_state, None, embed_proj, deterministic)
        rssm = self.task_conditional.rssm
        x_proj = rssm.project_posterior_input(self.posterior_input(embed, task_agnostic_state))
        state, _ = rssm.obs_step(state, prev_action, x_proj, deterministic)
        return task_agnostic_state, state

    def load_task_agnostic(self, pretrained: TaskAgnosticModel) -> None:
        """Take stage-2 weights: the stack copies them (and initialises the task-conditional
        representation predictor from the task-agnostic one); the naive ablation initialises its
        single model from them, the action columns of the sequence model's input starting at zero."""
        task_conditional = self.task_conditional
        task_conditional.representation.load_state_dict(pretrained.representation.state_dict())
        if self.stacked:
            self.task_agnostic.load_state_dict(pretrained.state_dict())
            return
        self.token_encoder.load_state_dict(pretrained.token_encoder.state_dict())
        src, dst = pretrained.rssm.state_dict(), task_conditional.rssm.state_dict()
        for key, value in src.items():
            if key == "img_in.0.weight":
                dst[key].zero_()
                dst[key][:, : value.shape[1]] = value
            elif dst[key].shape == value.shape:
                dst[key] = value.clone()
            else:
                raise ValueError(f"pre-trained task-agnostic model does not fit: {key} {tuple(value.shape)}")
        task_conditional.rssm.load_state_dict(dst)
