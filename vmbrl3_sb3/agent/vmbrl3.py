"""VMBRL3: visual model-based RL on a stacked, pre-trained world model (SB3 ``OffPolicyAlgorithm``).

Per training update (:meth:`VMBRL3.train`), on a batch of ``batch_size`` sequences of
``batch_length`` frames from the :class:`~vmbrl3_sb3.agent.buffers.SequenceReplayBuffer`:

1. the MAE keeps fine-tuning on replay frames (masked reconstruction, mask ``mask_ratio``), unless
   ``finetune_encoder=False``; ``encoder_warmup_steps`` MAE-only steps on the prefill data come first;
2. the frames' mask-0 tokens are computed once and feed both stacked models;
3. the world model takes a step on eq. 6 (task-agnostic model frozen by default), the reward target
   optionally raised by APV's intrinsic bonus;
4. the actor-critic learns in imagination from every posterior state (DreamerV2).

The stage-3 choices, and what the paper and the public VMBRL3 (TensorFlow) code do:

- ``freeze_pretrained``: the paper's implementation details freeze the task-agnostic model; its overview
  fine-tunes "the autoencoder and world model" online, as the public code does (``freeze_pretrained=False``).
- ``beta_pre``: eq. 6's weight of the task-agnostic model's own loss; the paper and the public code
  (``loss_scales.af_kl: 0``) use 0, so a fine-tuned task-agnostic model learns through the task-conditional
  loss alone.
- ``train_embedding``: with a frozen task-agnostic model, its token encoder (the embedding) still learns
  (the public code trains it together with the task-agnostic RSSM).
- ``finetune_encoder``, ``encoder_warmup_steps``, ``encoder_lr_warmup``: the public code adapts the MAE for
  5,000 steps on the prefill data (learning rate warmed up over 2,500) and keeps fine-tuning it on replay
  while the models reading its tokens train too; held fixed (``finetune_encoder=False``) it stays consistent
  with frozen readers. The defaults (1,000 steps, warmed up over 500, then fine-tuned) won the stage-3 RL
  screen (``benchmarks/results/screening_30k.json``); every variant warms up, ``scratch``'s random MAE too, so
  that the variants differ only in their initial weights.
- ``intrinsic_beta``: APV's video-based intrinsic bonus (:mod:`vmbrl3_sb3.agent.intrinsic`): the public code uses
  0.1 on DMC and 1.0 on Meta-world; the paper does not mention it.

SB3 supplies the rest: the rollout loop, callbacks, logger, progress bar and the zip format.
"""

from __future__ import annotations

import inspect
import io
import sys
import warnings
from abc import ABCMeta
from collections.abc import Iterable
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.logger import HumanOutputFormat, Logger
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from torch.profiler import record_function

import wrappers
from vmbrl3_sb3.agent import safe_zip
from vmbrl3_sb3.agent.allocator import keep_freed_memory
from vmbrl3_sb3.agent.buffers import SequenceBatch, SequenceReplayBuffer
from vmbrl3_sb3.agent.health import NumericalGuard
from vmbrl3_sb3.agent.policies import VMBRL3Policy, check_finite_observation
from vmbrl3_sb3.agent.world_model import VARIANTS, Observation, TaskAgnosticModel
from vmbrl3_sb3.common.checkpoint import check_config, load_pretrained, model_config
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.common.validation import check_env_spaces, check_pretrained_fits, check_settings, resolve_device
from vmbrl3_sb3.common.zoo import no_pretrained_warning, resolve_pretrained, zoo_arguments
from vmbrl3_sb3.nets.common import autocast, native_bf16

SelfVMBRL3 = TypeVar("SelfVMBRL3", bound="VMBRL3")
AUTOCAST = ("auto", "bf16", "off")
WARMUP_REPORT_EVERY = 250  # MAE warm-up updates between two progress lines


class _ZooForIds(ABCMeta):
    """``VMBRL3("DMC-cheetah-run", ...)`` takes the zoo's checkpoint and hyperparameters for the id.

    The arguments given are bound to the signature and merged over the zoo's by
    :func:`~vmbrl3_sb3.common.zoo.zoo_arguments` (the one merge ``from_zoo`` and the CLI use); they win.
    """

    def __call__(cls, *args: Any, **kwargs: Any) -> Any:
        arguments = inspect.signature(cls.__init__).bind(None, *args, **kwargs).arguments
        arguments.pop(next(iter(arguments)))  # self
        if isinstance(arguments.get("env"), str) and arguments.get("_init_setup_model", True):
            arguments = zoo_arguments(arguments["env"], arguments, cls.defaults())
        return super().__call__(**arguments)


class VMBRL3(OffPolicyAlgorithm, metaclass=_ZooForIds):
    """Visual model-based RL with unsupervised pre-training (stacked world model + DreamerV2 behavior).

    Given a registered id, the agent takes the zoo's checkpoint and hyperparameters for it
    (``zoo_configs/vmbrl3.yml``), and the arguments passed win; given a ``gym.Env`` or VecEnv it takes
    only what is passed. A ``vmbrl3`` agent left without pre-trained weights warns and is recorded as
    ``scratch``. The signature holds every default, and is the one place they are written
    (:meth:`defaults`); the zoo holds only what differs per env.

    :param env: a registered id (``"DMC-cheetah-run"``), a ``gym.Env`` or a VecEnv with uint8 image
        observations and continuous actions.
    :param size: size preset: ``"tiny"`` (tests), ``"small"`` (CPU), ``"paper"`` (GPU).
    :param pretrained: a stage-1+2 checkpoint (``vmbrl3 pretrain``): a path or a name of
        ``zoo_configs/pretrained.yml``; None trains from scratch (for an id: the zoo's checkpoint of ``size``,
        unless ``None`` is passed).
    :param variant: ``"vmbrl3"`` (stacked, pre-trained), ``"scratch"`` (stacked, no pre-trained weights)
        or ``"naive_finetune"`` (one model initialised from the task-agnostic one, no stack).
    :param encoder: ``"conv_mae"``, ``"mae"`` or ``"cnn"``.
    :param learning_rate: world-model learning rate.
    :param encoder_lr: learning rate of the MAE fine-tuning on replay.
    :param actor_lr: actor learning rate.
    :param critic_lr: critic learning rate.
    :param adam_eps: Adam epsilon.
    :param grad_clip: gradient-norm clip of every optimizer.
    :param buffer_size: replay capacity in frames (12.3 kB per 64x64 frame, allocated lazily).
    :param learning_starts: random-action prefill steps before training.
    :param batch_size: sequences per update.
    :param batch_length: frames per sequence.
    :param train_freq: env steps between updates.
    :param gradient_steps: updates per ``train_freq`` steps.
    :param pretrain_gradient_steps: updates done at once when training first starts (DreamerV2).
    :param gamma: discount.
    :param lambda_: lambda of the lambda-returns.
    :param imagination_horizon: imagined steps.
    :param kl_balance: KL balancing, weight of training the prior.
    :param free_nats: free nats of the KL.
    :param kl_scale: beta, weight of the task-conditional KL.
    :param beta_pre: weight of the task-agnostic model's own loss (eq. 4) when that model trains (the paper's and
        the public code's beta_tf during fine-tuning is 0: it then learns through the task-conditional loss
        only; ignored while frozen). ``scratch`` trains its task-agnostic model the same way, so that it differs
        from a fine-tuned ``vmbrl3`` only in the initial weights.
    :param freeze_pretrained: keep the pre-trained task-agnostic model frozen (the paper);
        False fine-tunes it (the public TensorFlow code). Without pre-trained weights it always trains.
    :param train_embedding: with a frozen task-agnostic model, still train its token encoder (the embedding the
        posteriors read) through the task-conditional loss.
    :param finetune_encoder: keep fine-tuning the MAE on replay every update; False holds it fixed after the
        warm-up.
    :param encoder_warmup_steps: MAE-only updates on the prefill data before the first world-model update, for
        every variant (the public code: 5000; 0: none).
    :param encoder_lr_warmup: MAE updates over which its learning rate rises linearly from 0 to ``encoder_lr``
        (0: none; the public code: 2500).
    :param intrinsic_beta: weight of APV's video-based intrinsic bonus added to the reward targets (0: off; the
        public code: 0.1 on DMC, 1.0 on Meta-world). Needs a stacked variant and ``batch_length`` >= 5.
    :param concat_embed: the task-conditional posterior also sees the embedding (the zoo turns it off for
        Meta-world).
    :param use_continuation: learn a continuation head, for tasks that terminate.
    :param entropy_coef: actor entropy bonus.
    :param target_update_interval: updates between copies of the critic into its slow target.
    :param actor_dist: ``"trunc_normal"`` (DreamerV2 DMC) or ``"tanh_normal"``.
    :param mask_ratio: mask ratio of the MAE fine-tuning on replay (0 for the ``cnn`` encoder).
    :param mae_batch_size: frames of each batch used for the MAE fine-tuning step.
    :param autocast: ``"auto"`` runs the updates' forward passes in bfloat16 autocast where the device has native
        bf16 matmuls (CUDA; CPUs with AVX512-BF16 or AMX: faster, and the transfer benchmark learns the same,
        README: Benchmarks), else in float32; ``"bf16"`` forces autocast, ``"off"``
        never (float32 everywhere). Losses, returns and the categorical and action distributions stay float32.
    :param policy_kwargs: extra arguments of :class:`~vmbrl3_sb3.agent.policies.VMBRL3Policy`.
    :param tensorboard_log: tensorboard log folder.
    :param verbose: 0 silent, 1 info, 2 debug.
    :param seed: seed of torch, numpy, the env and the replay sampling.
    :param device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``. On the CPU the process keeps freed
        memory (:mod:`vmbrl3_sb3.agent.allocator`; ``VMBRL3_KEEP_FREED_MEMORY=0`` turns it off).
    :param policy: the policy class or its alias (``"VMBRL3Policy"``, the only one).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"VMBRL3Policy": VMBRL3Policy}
    policy: VMBRL3Policy
    replay_buffer: SequenceReplayBuffer

    def __init__(
        self,
        env: GymEnv | str,
        size: str = "small",
        pretrained: str | Path | None = None,
        variant: str = "vmbrl3",
        encoder: str = "conv_mae",
        *,
        learning_rate: float | Schedule = 3e-4,
        encoder_lr: float = 3e-4,
        actor_lr: float = 8e-5,
        critic_lr: float = 8e-5,
        adam_eps: float = 1e-5,
        grad_clip: float = 100.0,
        buffer_size: int = 1_000_000,
        learning_starts: int = 1000,
        batch_size: int = 16,
        batch_length: int = 50,
        train_freq: int = 5,
        gradient_steps: int = 1,
        pretrain_gradient_steps: int = 100,
        gamma: float = 0.99,
        lambda_: float = 0.95,
        imagination_horizon: int = 15,
        kl_balance: float = 0.8,
        free_nats: float = 1.0,
        kl_scale: float = 1.0,
        beta_pre: float = 0.0,
        freeze_pretrained: bool = True,
        train_embedding: bool = False,
        finetune_encoder: bool = True,
        encoder_warmup_steps: int = 1000,
        encoder_lr_warmup: int = 500,
        intrinsic_beta: float = 0.0,
        concat_embed: bool = True,
        use_continuation: bool = False,
        entropy_coef: float = 1e-4,
        target_update_interval: int = 100,
        actor_dist: str = "trunc_normal",
        mask_ratio: float = 0.75,
        mae_batch_size: int = 256,
        autocast: str = "auto",
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: torch.device | str = "auto",
        policy: str | type[VMBRL3Policy] = "VMBRL3Policy",
        _init_setup_model: bool = True,
    ) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"Unknown variant {variant!r}. Choose one of {list(VARIANTS)}.")
        if variant == "scratch" and pretrained is not None:
            raise ValueError("variant='scratch' trains without pre-trained weights: drop pretrained=... or "
                             "use variant='vmbrl3'.")
        if variant == "naive_finetune" and pretrained is None and _init_setup_model:
            warnings.warn("variant='naive_finetune' without pretrained weights starts from random ones.",
                          stacklevel=2)
        if variant == "vmbrl3" and pretrained is None and _init_setup_model:
            warnings.warn(no_pretrained_warning(f"this {type(env).__name__}"), stacklevel=3)
            variant = "scratch"
        check_settings(VMBRL3.defaults(), batch_size=batch_size, batch_length=batch_length, train_freq=train_freq,
                       gradient_steps=gradient_steps, pretrain_gradient_steps=pretrain_gradient_steps,
                       learning_starts=learning_starts, imagination_horizon=imagination_horizon,
                       mae_batch_size=mae_batch_size, target_update_interval=target_update_interval, gamma=gamma,
                       lambda_=lambda_, kl_balance=kl_balance, free_nats=free_nats, mask_ratio=mask_ratio,
                       grad_clip=grad_clip, encoder_lr=encoder_lr, actor_lr=actor_lr, critic_lr=critic_lr,
                       beta_pre=beta_pre, intrinsic_beta=intrinsic_beta, encoder_warmup_steps=encoder_warmup_steps,
                       encoder_lr_warmup=encoder_lr_warmup)
        if intrinsic_beta > 0 and variant == "naive_finetune":
            raise ValueError("intrinsic_beta reads the task-agnostic model's states, which variant='naive_finetune' "
                             "does not have: use intrinsic_beta=0 or a stacked variant")
        if intrinsic_beta > 0 and batch_length < 5:
            raise ValueError(f"intrinsic_beta averages 5 frames: batch_length={batch_length} is too short (use >= 5)")
        resolve_device(device)  # SB3 would train on the CPU silently when the GPU asked for is not there
        if isinstance(env, str):
            env = wrappers.make(env)
        if env is not None:
            check_env_spaces(env.observation_space, env.action_space)
        self.size, self.variant, self.encoder_kind = size, variant, encoder
        self.pretrained = str(pretrained) if pretrained is not None else None
        self.frozen = bool(freeze_pretrained and pretrained is not None and variant == "vmbrl3")
        self.grad_clip, self.batch_length = grad_clip, batch_length
        self.pretrain_gradient_steps = pretrain_gradient_steps
        self.kl_balance, self.free_nats, self.kl_scale, self.beta_pre = kl_balance, free_nats, kl_scale, beta_pre
        self.mask_ratio = 0.0 if encoder == "cnn" else mask_ratio
        self.mae_batch_size = mae_batch_size
        self.train_embedding = bool(train_embedding and self.frozen)
        self.finetune_encoder = finetune_encoder
        self.encoder_warmup_steps, self.encoder_lr_warmup = encoder_warmup_steps, encoder_lr_warmup
        self.encoder_lr = encoder_lr
        self.intrinsic_beta = intrinsic_beta
        self._encoder_updates = 0
        if autocast not in AUTOCAST:
            raise ValueError(f"autocast must be one of {list(AUTOCAST)}, got {autocast!r}")
        self.autocast = autocast
        behavior_kwargs = {
            "actor_dist": actor_dist,
            "grad_clip": grad_clip,
            "gamma": gamma,
            "lambda_": lambda_,
            "entropy_coef": entropy_coef,
            "target_update_interval": target_update_interval,
            "horizon": imagination_horizon,
        }
        kwargs = {
            "size": size,
            "encoder": encoder,
            "variant": variant,
            "concat_embed": concat_embed,
            "use_continuation": use_continuation,
            "freeze_task_agnostic": self.frozen,
            "train_embedding": self.train_embedding,
            "intrinsic_bonus": intrinsic_beta > 0,
            "encoder_lr": encoder_lr,
            "actor_lr": actor_lr,
            "critic_lr": critic_lr,
            "adam_eps": adam_eps,
            "behavior_kwargs": behavior_kwargs,
        }
        kwargs.update(policy_kwargs or {})
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=SequenceReplayBuffer,
            replay_buffer_kwargs={"seed": seed},
            policy_kwargs=kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            support_multi_env=True,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
        )
        self._rollout_state: tuple[np.ndarray, ...] | None = None
        self._rollout_starts: np.ndarray | None = None
        self.guard = NumericalGuard()
        if _init_setup_model:
            file = None
            if self.pretrained is not None:  # resolved once (a zoo name's sha256 checked), before the replay buffer
                file = resolve_pretrained(self.pretrained)
                check_pretrained_fits(self.pretrained, size, encoder, self.observation_space.shape[-1], file=file)
            self._setup_model()
            if file is not None:
                self.load_pretrained(self.pretrained, file=file)

    def _setup_model(self) -> None:
        # agents saved before the stage-3 choices existed train neither the embedding nor a bonus
        self.policy_kwargs = {"train_embedding": False, "intrinsic_bonus": False, **self.policy_kwargs}
        super()._setup_model()
        if self.device.type == "cpu":
            keep_freed_memory()  # updates reuse their activations' pages (vmbrl3_sb3.agent.allocator)

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        """Each argument's default, by name: the one place the agent's defaults are written (its signature)."""
        return {name: p.default for name, p in inspect.signature(cls.__init__).parameters.items()
                if p.default is not inspect.Parameter.empty}

    @classmethod
    def from_zoo(cls: type[SelfVMBRL3], env_id: str, env: GymEnv | None = None, **overrides: Any) -> SelfVMBRL3:
        """An agent for ``env_id`` with the zoo's checkpoint and hyperparameters (``overrides`` win), on ``env``.

        ``env`` (a ``gym.Env`` or VecEnv) is what the agent trains on; by default the env ``env_id`` names.
        ``pretrained=None`` (or ``"none"``, or ``variant="scratch"``) trains without pre-trained weights.
        """
        if env is None:
            return cls(env_id, **overrides)  # an id: the metaclass makes the one merge
        return cls(env, **zoo_arguments(env_id, overrides, cls.defaults()))

    # -- set-up ---------------------------------------------------------------------------------------
    def load_pretrained(self, path: str | Path, file: Path | None = None) -> None:
        """Load a stage-1+2 checkpoint into the encoder and the (task-agnostic part of the) world model.

        :param path: a path or a zoo name (``zoo_configs/pretrained.yml``), named in the messages.
        :param file: the file ``path`` resolves to, when the caller has resolved it already (it is not again).
        """
        ckpt = load_pretrained(file if file is not None else resolve_pretrained(path))
        wm = self.policy.world_model
        task_agnostic = wm.task_agnostic
        expected = model_config(self.size, self.policy.encoder, task_agnostic)
        if not wm.stacked:
            rssm = wm.task_conditional.rssm
            expected.update(deter=rssm.deter_dim, stoch=rssm.stoch, classes=rssm.classes)
        check_config(ckpt.config, expected, str(path))
        self.policy.encoder.load_state_dict(ckpt.encoder)
        if not ckpt.task_agnostic:
            raise ValueError(f"{path} holds only a stage-1 encoder; pre-train stage 2 too (--stage all).")
        source = task_agnostic if wm.stacked else None
        if source is None:
            source = TaskAgnosticModel(self.policy.encoder.num_tokens, self.policy.encoder.token_dim,
                                       get_preset(self.size))
        source.load_state_dict(ckpt.task_agnostic)
        wm.load_task_agnostic(source)
        self.policy.world_model.to(self.device)
        self.policy.encoder.to(self.device)

    def _action_repeat(self) -> int:
        try:
            return int(self.env.get_attr("action_repeat")[0])
        except (AttributeError, TypeError):
            return 1

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_rollout_state", "_rollout_starts", "guard"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return [
            "policy",
            "policy.encoder_optimizer",
            "policy.model_optimizer",
            "policy.behavior.actor_optimizer",
            "policy.behavior.critic_optimizer",
        ], []

    # -- acting ---------------------------------------------------------------------------------------
    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """RecurrentPPO semantics: pass back the returned state and the episode starts each step."""
        return self.policy.predict(observation, state, episode_start, deterministic)

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """Random actions while prefilling, then the actor, carrying the latent state across steps.

        The env gets ``unscale_action(scaled)``, the action the replay stores (as SB3's ``_sample_action``), so the
        stored actions replay the episodes exactly (:mod:`vmbrl3_sb3.app.portable` renders frames again from them).
        """
        if self.num_timesteps < learning_starts:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        action, self._rollout_state = self.predict(
            self._last_obs, self._rollout_state, self._rollout_starts, deterministic=False
        )
        scaled = self.policy.scale_action(action)  # VMBRL3 acts in Box spaces only
        return self.policy.unscale_action(scaled), scaled

    def _store_transition(self, replay_buffer, buffer_action, new_obs, reward, dones, infos) -> None:  # type: ignore[override]
        bad = ~np.isfinite(reward)
        if bad.any():
            raise ValueError(
                f"the environment returned a non-finite reward {reward[bad]} at step {self.num_timesteps}; "
                "fix the env's reward (VMBRL3 refuses to train on NaN/inf)."
            )
        check_finite_observation(new_obs)  # before it reaches the replay buffer or the recurrent state
        self._rollout_starts = np.asarray(dones, dtype=bool).copy()
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def _on_step(self) -> None:
        self.logger.record("time/env_frames", self.num_timesteps * self._action_repeat())

    # -- training -------------------------------------------------------------------------------------
    def train(self, gradient_steps: int, batch_size: int) -> None:
        """``gradient_steps`` updates of encoder, world model and actor-critic (more on the first call)."""
        if not self.replay_buffer.can_sample(self.batch_length):
            # e.g. right after loading a model without its replay buffer: collect first.
            return
        self.policy.set_training_mode(True)
        if self._n_updates == 0:
            gradient_steps = max(gradient_steps, self.pretrain_gradient_steps)
            warm_up_loss = self.warm_up_encoder()
            if warm_up_loss is not None:
                self.logger.record("train/encoder_warmup_mae_loss", warm_up_loss)
        totals: dict[str, float] = {}
        for _ in range(gradient_steps):
            for key, value in self._update(batch_size).items():
                totals[key] = totals.get(key, 0.0) + value
            self._n_updates += 1
            self.guard.end_update(self.logger)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, value in totals.items():
            self.logger.record(f"train/{key}", value / gradient_steps)

    def _update(self, batch_size: int) -> dict[str, float]:
        """One update of every part on one batch; each part is labelled for ``torch.profiler``."""
        with record_function("sample"):
            batch = self.replay_buffer.sample(batch_size, self.batch_length)
        metrics, obs = self.update_world_model(batch)
        wm = self.policy.world_model
        task_conditional = wm.task_conditional
        with record_function("behavior_update"):
            behavior_metrics = self.policy.behavior.train_step(
                obs.states.flatten().detach(),
                wm.imagine,
                task_conditional.predict_reward,
                task_conditional.predict_continuation if task_conditional.continuation is not None else None,
                guard=self.guard,
                autocast_dtype=self.autocast_dtype,
            )
        metrics.update(behavior_metrics)
        return metrics

    @property
    def autocast_dtype(self) -> torch.dtype | None:
        """bfloat16 where the updates run under autocast (``autocast``: bf16, or auto with native bf16), else None."""
        on = self.autocast == "bf16" or (self.autocast == "auto" and native_bf16(self.device))
        return torch.bfloat16 if on else None

    def _amp(self) -> torch.autocast:
        return autocast(self.device.type, self.autocast_dtype)

    def warm_up_encoder(self) -> float | None:
        """The MAE-only updates of ``encoder_warmup_steps`` on replay (the prefill data), once, before RL.

        Returns the last update's MAE loss, or None when there was nothing left to do.
        """
        todo = self.encoder_warmup_steps - self._encoder_updates
        loss = None
        if todo > 0:  # minutes of MAE updates before the first world-model update: said where the logger prints
            self._say(f"encoder warm-up: {todo} MAE-only updates on the prefill data")
        for step in range(todo):
            batch = self.replay_buffer.sample(self.batch_size, self.batch_length)
            loss = self.encoder_step(batch.obs.flatten(0, 1))["mae_loss"]
            if (step + 1) % WARMUP_REPORT_EVERY == 0 or step + 1 == todo:
                self._say(f"encoder warm-up: {step + 1}/{todo} MAE updates, mae_loss {loss:.4f}")
        return loss

    def _say(self, text: str) -> None:
        """A progress line through the SB3 logger (printed where it prints: ``vmbrl3 train``, ``verbose>=1``);
        before any ``learn`` (no logger yet, e.g. a benchmark calling the warm-up itself) printed if verbose."""
        if hasattr(self, "_logger"):
            self.logger.info(text)
        elif self.verbose >= 1:
            print(text)

    def encoder_step(self, frames: torch.Tensor) -> dict[str, float]:
        """One MAE update on ``mae_batch_size`` of ``frames`` (N, 3, H, W), its learning rate warmed up over
        ``encoder_lr_warmup`` MAE updates."""
        policy = self.policy
        if self.encoder_lr_warmup:
            scale = min(1.0, (self._encoder_updates + 1) / self.encoder_lr_warmup)
            for group in policy.encoder_optimizer.param_groups:
                group["lr"] = self.encoder_lr * scale
        pick = torch.randperm(frames.shape[0], device=frames.device)[: self.mae_batch_size]
        with self._amp():
            encoder_loss, metrics = policy.encoder.loss(frames[pick], self.mask_ratio)
        metrics["encoder_grad_norm"] = self.guard.step(
            "encoder", policy.encoder_optimizer, encoder_loss, policy.encoder.parameters(), self.grad_clip
        )
        self._encoder_updates += 1
        return metrics

    def update_world_model(self, batch: SequenceBatch) -> tuple[dict[str, float], Observation]:
        """The encoder's MAE step (unless ``finetune_encoder=False``), then the world model's (eq. 6), on a batch
        of sequences (B, T, ...).

        The frames' tokens are computed once, after the encoder step, and feed both stacked models.
        Returns the metrics and the posterior :class:`~vmbrl3_sb3.agent.world_model.Observation` of the batch
        (imagination starts from its states).
        """
        policy = self.policy
        metrics: dict[str, float] = {}
        if self.finetune_encoder:
            with record_function("encoder_update"):
                metrics.update(self.encoder_step(batch.obs.flatten(0, 1)))
        with torch.no_grad(), record_function("features"), self._amp():
            tokens = policy.encoder.features(batch.obs).float()

        wm = policy.world_model
        with record_function("world_model_update"):
            with self._amp():
                model_loss, model_metrics, obs = wm.loss(
                    tokens,
                    batch.action,
                    batch.reward,
                    batch.is_terminal,
                    kl_balance=self.kl_balance,
                    free_nats=self.free_nats,
                    kl_scale=self.kl_scale,
                    beta_pre=0.0 if self.frozen else self.beta_pre,
                    frozen=self.frozen and not self.train_embedding,
                    intrinsic_beta=self.intrinsic_beta,
                )
            metrics.update(model_metrics)
            metrics["model_grad_norm"] = self.guard.step(
                "world_model", policy.model_optimizer, model_loss, policy.model_parameters(), self.grad_clip
            )
        return metrics, obs

    def learn(
        self: SelfVMBRL3,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "VMBRL3",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfVMBRL3:
        """Prefill ``learning_starts`` random steps, then train every ``train_freq`` steps (SB3's loop)."""
        if not isinstance(total_timesteps, (int, np.integer)) or total_timesteps <= 0:
            raise ValueError(f"total_timesteps must be a positive integer, got {total_timesteps!r}")
        self._rollout_state, self._rollout_starts = None, None
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps,
                             progress_bar)

    def _setup_learn(self, total_timesteps: int, callback: MaybeCallback = None, reset_num_timesteps: bool = True,
                     tb_log_name: str = "run", progress_bar: bool = False) -> tuple[int, Any]:
        """SB3's setup; without a log dir (no ``tensorboard_log``, no :meth:`set_logger`) the logger writes to
        stdout only (``verbose`` >= 1) or nowhere, where SB3 would leave an empty ``SB3-<date>`` folder in the
        temp dir on every ``learn``."""
        custom = self._custom_logger
        if not custom and self.tensorboard_log is None:
            self._logger = Logger(None, [HumanOutputFormat(sys.stdout)] if self.verbose >= 1 else [])
            self._custom_logger = True
        try:
            return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        finally:
            self._custom_logger = custom

    # -- saving and loading ---------------------------------------------------------------------------
    def save(self, path: safe_zip.PathOrFile, exclude: Iterable[str] | None = None,  # type: ignore[override]
             include: Iterable[str] | None = None) -> None:
        """SB3's zip plus a pickle-free copy of every pickled value, written atomically."""
        buffer = io.BytesIO()
        super().save(buffer, exclude, include)
        safe_zip.write_safe_zip(path, buffer.getvalue(), self)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfVMBRL3],
        path: safe_zip.PathOrFile,
        env: GymEnv | None = None,
        device: torch.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfVMBRL3:
        """SB3's load with every pickled value rebuilt from JSON: loading a zip never runs code in it."""
        buffer, objects = safe_zip.prepare_load(path, custom_objects)
        return super().load(buffer, env, device, objects, print_system_info, force_reset, **kwargs)

    # -- replay buffer --------------------------------------------------------------------------------
    def save_replay_buffer(self, path: str | Path) -> None:  # type: ignore[override]
        """Save the replay buffer as ``.npz`` (no pickle), atomically."""
        self.replay_buffer.save(path)

    def load_replay_buffer(self, path: str | Path, truncate_last_traj: bool = True) -> None:  # type: ignore[override]
        """Load a buffer saved by :meth:`save_replay_buffer`."""
        self.replay_buffer = SequenceReplayBuffer.load(path, device=self.device)


__all__ = ["VMBRL3", "check_env_spaces"]
