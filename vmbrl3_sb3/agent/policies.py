"""The VMBRL3 policy: every network of the agent, their optimizers, and recurrent acting.

Like SB3's ``SACPolicy`` it holds the networks and optimizers while the algorithm
(:mod:`vmbrl3_sb3.agent.vmbrl3`) holds the training loop. Acting follows sb3-contrib's RecurrentPPO:
``predict(obs, state, episode_start, deterministic) -> (action, state)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule

from vmbrl3_sb3.agent.behavior import ActorCritic
from vmbrl3_sb3.agent.world_model import WorldModel
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.nets import make_encoder
from vmbrl3_sb3.nets.optim import adam
from vmbrl3_sb3.nets.rssm import State

#: The recurrent state handed back by :meth:`VMBRL3Policy.predict`, numpy arrays with a leading env dim:
#: (task-agnostic deter, task-agnostic stoch, task-conditional deter, task-conditional stoch, previous action).
RecurrentState = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def check_finite_observation(observation: Any) -> None:
    """A ValueError for an observation holding NaN or inf (a float frame): it would turn the recurrent state and
    every later action into NaN. Integer frames (the uint8 VMBRL3 takes) are never checked: they cannot be."""
    values = observation.values() if isinstance(observation, dict) else [observation]
    for value in values:
        array = np.asarray(value)
        if array.dtype.kind in "fc" and not np.isfinite(array).all():
            bad = int(array.size - np.isfinite(array).sum())
            raise ValueError(f"the observation holds {bad} NaN/inf value(s) of {array.size}: VMBRL3 takes uint8 frames "
                             "in [0, 255]; fix the env (or its wrappers) that made it")


class VMBRL3Policy(BasePolicy):
    """Encoder (stage 1), stacked world model (stages 2-3) and actor-critic.

    Built by :class:`~vmbrl3_sb3.agent.vmbrl3.VMBRL3`, whose signature holds the defaults of these settings.

    :param observation_space: channel-first uint8 image space (3, H, W).
    :param action_space: continuous Box action space.
    :param lr_schedule: world-model learning rate schedule (SB3's ``learning_rate``).
    :param size: size preset name (``"tiny"``, ``"small"``, ``"paper"``).
    :param encoder: ``"conv_mae"``, ``"mae"`` or ``"cnn"``.
    :param variant: ``"vmbrl3"``, ``"scratch"`` or ``"naive_finetune"``.
    :param concat_embed: feed the embedding to the task-conditional posterior too.
    :param use_continuation: learn a continuation head (tasks that terminate).
    :param freeze_task_agnostic: keep the task-agnostic model fixed (not in any optimizer).
    :param train_embedding: with a frozen task-agnostic model, its token encoder (the embedding) still learns.
    :param intrinsic_bonus: build the world model's :class:`~vmbrl3_sb3.agent.intrinsic.IntrinsicBonus`.
    :param encoder_lr: learning rate of the MAE fine-tuning on replay.
    :param actor_lr: actor learning rate.
    :param critic_lr: critic learning rate.
    :param adam_eps: Adam epsilon of every optimizer.
    :param behavior_kwargs: remaining :class:`~vmbrl3_sb3.agent.behavior.ActorCritic` arguments.
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        *,
        size: str,
        encoder: str,
        variant: str,
        concat_embed: bool,
        use_continuation: bool,
        freeze_task_agnostic: bool,
        train_embedding: bool,
        intrinsic_bonus: bool,
        encoder_lr: float,
        actor_lr: float,
        critic_lr: float,
        adam_eps: float,
        behavior_kwargs: dict[str, Any],
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=True, normalize_images=False)
        self.size, self.encoder_kind, self.variant = size, encoder, variant
        self.concat_embed, self.use_continuation = concat_embed, use_continuation
        self.freeze_task_agnostic = freeze_task_agnostic
        self.train_embedding, self.intrinsic_bonus = train_embedding, intrinsic_bonus
        self.encoder_lr, self.actor_lr, self.critic_lr, self.adam_eps = encoder_lr, actor_lr, critic_lr, adam_eps
        self.behavior_kwargs = dict(behavior_kwargs)
        preset = get_preset(size)
        action_dim = int(np.prod(action_space.shape))
        self.encoder = make_encoder(encoder, preset, image_size=observation_space.shape[-1])
        self.world_model = WorldModel(
            self.encoder.num_tokens,
            self.encoder.token_dim,
            action_dim,
            preset,
            variant=variant,
            concat_embed=concat_embed,
            use_continuation=use_continuation,
            intrinsic_bonus=intrinsic_bonus,
        )
        self.behavior = ActorCritic(
            self.world_model.task_conditional.rssm.feat_dim,
            action_dim,
            preset.mlp_units,
            preset.mlp_layers,
            actor_lr=actor_lr,
            critic_lr=critic_lr,
            eps=adam_eps,
            **self.behavior_kwargs,
        )
        if freeze_task_agnostic and self.world_model.stacked:
            self.world_model.task_agnostic.requires_grad_(False)
            self.world_model.task_agnostic.token_encoder.requires_grad_(train_embedding)
        self.encoder_optimizer = adam(self.encoder.parameters(), lr=encoder_lr, eps=adam_eps)
        self.model_optimizer = adam(self.model_parameters(), lr=lr_schedule(1), eps=adam_eps)

    def model_parameters(self) -> list[torch.nn.Parameter]:
        """World-model parameters that learn (the frozen task-agnostic model excluded)."""
        return [p for p in self.world_model.parameters() if p.requires_grad]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            size=self.size,
            encoder=self.encoder_kind,
            variant=self.variant,
            concat_embed=self.concat_embed,
            use_continuation=self.use_continuation,
            freeze_task_agnostic=self.freeze_task_agnostic,
            train_embedding=self.train_embedding,
            intrinsic_bonus=self.intrinsic_bonus,
            encoder_lr=self.encoder_lr,
            actor_lr=self.actor_lr,
            critic_lr=self.critic_lr,
            adam_eps=self.adam_eps,
            behavior_kwargs=self.behavior_kwargs,
        )
        return data

    def initial_state(self, n_envs: int) -> RecurrentState:
        """Zero recurrent state for ``n_envs`` environments."""
        task_agnostic, task_conditional = self.world_model.initial(n_envs, "cpu")
        task_agnostic = task_agnostic or State(torch.zeros(n_envs, 0), torch.zeros(n_envs, 0, 0))
        action = np.zeros((n_envs, *self.action_space.shape), dtype=np.float32)
        return (task_agnostic.deter.numpy(), task_agnostic.stoch.numpy(), task_conditional.deter.numpy(),
                task_conditional.stoch.numpy(), action)

    def _predict(self, observation: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        raise NotImplementedError("VMBRL3Policy is recurrent: call predict(obs, state, episode_start).")

    @torch.no_grad()
    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: RecurrentState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, RecurrentState]:
        """Filter the new frame into the latent state and pick an action.

        :param observation: (3, H, W) or (n_envs, 3, H, W) uint8 frames (channel-last is transposed).
        :param state: the state returned by the previous call; None starts from zeros.
        :param episode_start: (n_envs,) bools; True resets that env's state before this frame.
        :param deterministic: take the mode of the actor (and of the latents) instead of sampling.
        :return: actions rescaled to the action space, (n_envs, *action_shape) or unbatched, and the new state.
        """
        if self.training:  # walking every module each step costs ~1 ms
            self.set_training_mode(False)
        check_finite_observation(observation)
        obs, vectorized = self.obs_to_tensor(observation)
        n_envs = obs.shape[0]
        if state is None:
            state = self.initial_state(n_envs)
        keep = np.ones(n_envs, dtype=bool)
        if episode_start is not None:
            keep = ~np.asarray(episode_start, dtype=bool).reshape(n_envs)
        device = self.device

        def to_torch(array: np.ndarray) -> torch.Tensor:
            # where, not a product with the mask: a reset must clear the state even if it holds NaN (NaN * 0 = NaN)
            mask = torch.as_tensor(keep, device=device).view(-1, *([1] * (array.ndim - 1)))
            value = torch.as_tensor(array, device=device, dtype=torch.float32)
            return torch.where(mask, value, torch.zeros((), device=device))

        task_agnostic_deter, task_agnostic_stoch, task_conditional_deter, task_conditional_stoch, prev_action = map(
            to_torch, state)
        task_agnostic = State(task_agnostic_deter, task_agnostic_stoch) if self.world_model.stacked else None
        tokens = self.encoder.features(obs)
        task_agnostic, task_conditional = self.world_model.filter_step(
            tokens, prev_action, task_agnostic, State(task_conditional_deter, task_conditional_stoch), deterministic)
        action = self.behavior.act(task_conditional.feat(), deterministic)
        new_task_agnostic = (state[:2] if task_agnostic is None else
                             (task_agnostic.deter.cpu().numpy(), task_agnostic.stoch.cpu().numpy()))
        action_np = action.cpu().numpy()
        new_state = (*new_task_agnostic, task_conditional.deter.cpu().numpy(), task_conditional.stoch.cpu().numpy(),
                     action_np)
        actions = self.unscale_action(action_np.reshape((-1, *self.action_space.shape)))
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, new_state
