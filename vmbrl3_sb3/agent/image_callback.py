"""Pictures in tensorboard from the Python API: the imagination strip and the MAE reconstructions, during ``learn``.

``model.learn(..., callback=ImageLogCallback(log_freq=10_000))`` with ``VMBRL3(..., tensorboard_log=DIR)``
writes, every ``log_freq`` env steps and at the end of training, ``images/imagination`` (truth / model / error
rows of a replay window: :func:`vmbrl3_sb3.agent.imagine.make_strip`) and ``images/mae_reconstruction``
(:func:`vmbrl3_sb3.nets.mae_image.mae_reconstruction`) to the run's tensorboard events, and with ``save_dir`` also as
PNGs. The window comes from the replay buffer, so no env is stepped; the pictures draw from their own RNGs
(torch's global state and the buffer's sampler are left as they were), so training runs as it would without it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import TensorBoardOutputFormat

from vmbrl3_sb3.agent.imagine import imagine, make_strip
from vmbrl3_sb3.common.images import write_png
from vmbrl3_sb3.nets.mae_image import mae_reconstruction

__all__ = ["ImageLogCallback"]


class ImageLogCallback(BaseCallback):
    """Log the imagination strip and the MAE reconstructions to tensorboard every ``log_freq`` env steps.

    :param log_freq: env steps between pictures (counted over all envs); the end of training adds one.
    :param context: replay frames the world model filters before it imagines.
    :param horizon: frames it then imagines from the recorded actions alone.
    :param n_frames: frames in the MAE picture.
    :param save_dir: also write ``imagination.png`` and ``mae_reconstruction.png`` there (overwritten each time).
    :param seed: seed of the pictures' own RNGs (replay window, latent samples, MAE masks).
    """

    def __init__(self, log_freq: int = 10_000, context: int = 5, horizon: int = 15, n_frames: int = 8,
                 save_dir: str | Path | None = None, seed: int = 0, verbose: int = 0) -> None:
        super().__init__(verbose)
        if log_freq < 1 or context < 1 or horizon < 1 or n_frames < 1:
            raise ValueError(f"log_freq, context, horizon and n_frames must be positive, got {log_freq}, {context}, "
                             f"{horizon}, {n_frames}")
        self.log_freq, self.context, self.horizon, self.n_frames = log_freq, context, horizon, n_frames
        self.save_dir = Path(save_dir) if save_dir is not None else None
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.logged_at: list[int] = []
        self._next = log_freq

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next = (self.num_timesteps // self.log_freq + 1) * self.log_freq
            self.log_images()
        return True

    def _on_training_end(self) -> None:
        if not self.logged_at or self.logged_at[-1] != self.num_timesteps:
            self.log_images()

    def _window(self) -> tuple[torch.Tensor, np.ndarray] | None:
        """One replay window of ``context + horizon`` frames (T, 3, H, W) and the actions after each (T, A)."""
        buffer = self.model.replay_buffer
        steps = self.context + self.horizon
        if buffer is None or not buffer.can_sample(steps):
            return None
        kept, buffer.rng = buffer.rng, self.rng  # the training sampler's stream stays untouched
        try:
            batch = buffer.sample(1, steps)
        finally:
            buffer.rng = kept
        led_to = batch.action[0].cpu().numpy()  # action t led to frame t
        after = np.concatenate([led_to[1:], np.zeros_like(led_to[:1])])  # action t followed frame t
        return batch.obs[0], after

    def pictures(self) -> dict[str, np.ndarray]:
        """``{"imagination": strip, "mae_reconstruction": grid}`` (HWC uint8) now; {} while replay is too short."""
        window = self._window()
        if window is None:
            return {}
        frames, actions = window
        policy = self.model.policy
        cuda = [policy.device.index or 0] if policy.device.type == "cuda" else []
        with torch.random.fork_rng(devices=cuda):
            torch.manual_seed(self.seed + len(self.logged_at))
            imagined = imagine(self.model, frames.cpu().numpy(), actions, self.context)
            picks = frames[np.linspace(0, len(frames) - 1, min(self.n_frames, len(frames))).round().astype(int)]
            recon = mae_reconstruction(policy.encoder, picks.to(policy.device), self.model.mask_ratio)
        return {"imagination": make_strip(frames.cpu().numpy(), imagined, self.context), "mae_reconstruction": recon}

    def log_images(self) -> dict[str, np.ndarray]:
        """Draw the pictures and write them to tensorboard (and ``save_dir``); returns them ({} if too early)."""
        images = self.pictures()
        if not images:
            return images
        step = int(self.num_timesteps)
        for fmt in self.logger.output_formats:
            if isinstance(fmt, TensorBoardOutputFormat):
                for name, image in images.items():
                    fmt.writer.add_image(f"images/{name}", image, step, dataformats="HWC")
                fmt.writer.flush()
        if self.save_dir is not None:
            for name, image in images.items():
                write_png(self.save_dir / f"{name}.png", image)
        self.logged_at.append(step)
        return images
