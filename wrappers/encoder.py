"""Observation wrappers that turn 64x64 frames into features of a pre-trained MAE (stage 1).

So any agent can learn on pre-trained visual features, e.g. SB3's SAC with ``MlpPolicy``::

    env = MAEFeatures(gym.make("DMC-cheetah-run"), "metaworld-small")
    venv = VecMAEFeatures(DummyVecEnv([...] * 4), "metaworld-small", device="cuda")

``output="pooled"`` gives the mean of the L tokens, shape (D,); ``output="tokens"`` all of them, (L, D).
This is the one module of ``wrappers`` that imports ``vmbrl3_sb3``: it needs the encoder.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

OUTPUTS = ("pooled", "tokens")


class FeatureEncoder:
    """A frozen pre-trained encoder: uint8 frames (N, H, W, 3) or (N, 3, H, W) -> float32 features.

    :param checkpoint: a name of ``zoo_configs/pretrained.yml`` or a path to a ``.safetensors`` checkpoint.
    :param output: ``"pooled"`` (N, D) or ``"tokens"`` (N, L, D).
    :param device: ``"auto"`` (CUDA when present), ``"cpu"`` or ``"cuda"``.
    """

    def __init__(self, checkpoint: str | Path, output: str = "pooled", device: str = "auto") -> None:
        from vmbrl3_sb3.common.checkpoint import load_pretrained
        from vmbrl3_sb3.common.presets import get_preset
        from vmbrl3_sb3.common.zoo import resolve_pretrained
        from vmbrl3_sb3.nets import make_encoder

        if output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, got {output!r}")
        ckpt = load_pretrained(resolve_pretrained(checkpoint))
        cfg = ckpt.config
        self.encoder = make_encoder(cfg["encoder"], get_preset(cfg["size"]), cfg["image_size"])
        self.encoder.load_state_dict(ckpt.encoder)
        self.device = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                                   "cpu" if device == "auto" else device)
        self.encoder.to(self.device).eval().requires_grad_(False)
        self.output, self.image_size = output, cfg["image_size"]
        dim = self.encoder.token_dim
        shape = (dim,) if output == "pooled" else (self.encoder.num_tokens, dim)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape, np.float32)

    def check_frames(self, space: spaces.Space) -> None:
        """Raise a clear error unless ``space`` holds uint8 frames of the checkpoint's size."""
        shape = getattr(space, "shape", None) or ()
        size = self.image_size
        if not (isinstance(space, spaces.Box) and space.dtype == np.uint8 and shape in
                ((size, size, 3), (3, size, size))):
            raise ValueError(f"the encoder was pre-trained on ({size}, {size}, 3) uint8 frames, the env gives "
                             f"{space}; make the env with size={size}")

    @torch.no_grad()
    def __call__(self, frames: np.ndarray) -> np.ndarray:
        images = torch.as_tensor(np.ascontiguousarray(frames), device=self.device)
        if images.shape[-1] == 3:
            images = images.permute(0, 3, 1, 2)
        tokens = self.encoder.features(images)
        out = tokens.mean(1) if self.output == "pooled" else tokens
        return out.float().cpu().numpy()


class MAEFeatures(gym.ObservationWrapper):
    """One env's frames -> pre-trained MAE features (see :class:`FeatureEncoder` for the arguments)."""

    def __init__(self, env: gym.Env, checkpoint: str | Path, output: str = "pooled", device: str = "auto"):
        super().__init__(env)
        self.features = FeatureEncoder(checkpoint, output, device)
        self.features.check_frames(env.observation_space)
        self.observation_space = self.features.observation_space

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return self.features(observation[None])[0]


class VecMAEFeatures(VecEnvWrapper):
    """A VecEnv's frames -> features, all envs in one batch (see :class:`FeatureEncoder`)."""

    def __init__(self, venv: VecEnv, checkpoint: str | Path, output: str = "pooled", device: str = "auto"):
        self.features = FeatureEncoder(checkpoint, output, device)
        self.features.check_frames(venv.observation_space)
        super().__init__(venv, observation_space=self.features.observation_space)

    def reset(self) -> np.ndarray:
        return self.features(self.venv.reset())

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            if "terminal_observation" in info:
                info["terminal_observation"] = self.features(info["terminal_observation"][None])[0]
        return self.features(obs), rewards, dones, infos


__all__ = ["FeatureEncoder", "MAEFeatures", "VecMAEFeatures"]
