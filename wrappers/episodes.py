"""Episode wrappers for training and evaluation: env errors named, Meta-world success, per-episode seeds.

:func:`vmbrl3_sb3.app.envs.monitored_env` stacks them under SB3's ``Monitor``.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np


class EnvError(ValueError):
    """An exception the env itself raised in ``reset`` or ``step``, named with the env and where it raised."""


class EnvErrors(gym.Wrapper):
    """Re-raises any exception of the env's ``reset``/``step`` as :class:`EnvError` (a user error: one line from
    the CLI) naming the env, the exception and the file and line it came from."""

    def __init__(self, env: gym.Env, env_id: str) -> None:
        super().__init__(env)
        self.env_id = env_id

    def _call(self, name: str, method: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        try:
            return method(*args, **kwargs)
        except EnvError:
            raise
        except Exception as err:  # whatever the env raises is the env's to fix
            frames = traceback.extract_tb(err.__traceback__)
            where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else ""
            raise EnvError(f"the env {self.env_id} raised {type(err).__name__}: {err} in {name}(){where}; "
                           "fix the env") from err

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        return self._call("reset", self.env.reset, **kwargs)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict]:
        return self._call("step", self.env.step, action)


class AnySuccess(gym.Wrapper):
    """``info["is_success"]``: whether ``info["success"]`` (Meta-world) was true at any step of the episode.

    SB3's ``EvalCallback`` reads ``is_success`` at the episode's end and records a success rate.
    """

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        self._success = False
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "success" in info:
            self._success = self._success or bool(info["success"])
            info = {**info, "is_success": self._success}
        return obs, reward, terminated, truncated, info


class SeededEpisodes(gym.Wrapper):
    """Seeds every reset from ``(seed, index, episode)``, ignoring the seed passed to ``reset``.

    ``next_episode`` is the index of the episode the next reset starts; a checkpoint stores it, so a resumed
    run resets its envs as the uninterrupted run did (SB3's ``DummyVecEnv`` auto-resets without a seed).
    """

    def __init__(self, env: gym.Env, seed: int, index: int) -> None:
        super().__init__(env)
        self.base_seed, self.index, self.next_episode = int(seed), int(index), 0

    def episode_seed(self, episode: int) -> int:
        """The reset seed of episode ``episode``."""
        return int(np.random.SeedSequence([self.base_seed, self.index, episode]).generate_state(1)[0])

    def set_next_episode(self, episode: int) -> None:
        """Make the next reset start episode ``episode``."""
        self.next_episode = int(episode)

    def get_next_episode(self) -> int:
        """The index of the episode the next reset starts."""
        return self.next_episode

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        seed = self.episode_seed(self.next_episode)
        self.next_episode += 1
        return self.env.reset(seed=seed, options=options)


__all__ = ["AnySuccess", "EnvError", "EnvErrors", "SeededEpisodes"]
