"""Tiny pixel environments for fast agent tests (thousands of steps per second, no MuJoCo)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class DotEnv(gym.Env):
    """A bright dot on a 64x64 frame moves left/right with the action; reward is its position.

    Position x in [-1, 1] starts near 0 and moves by ``0.25 * action`` per step; the reward is x, so the
    best policy pushes right and stays at the edge (return close to ``episode_length``) while a random
    policy's return stays near 0. Episodes are truncated after ``episode_length`` steps.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, episode_length: int = 50, size: int = 64) -> None:
        self.episode_length, self.size = episode_length, size
        self.observation_space = spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.action_repeat = 1
        self._x, self._t = 0.0, 0

    def _frame(self) -> np.ndarray:
        frame = np.zeros((self.size, self.size, 3), np.uint8)
        col = int(round((self._x + 1) / 2 * (self.size - 8)))
        frame[self.size // 2 - 4 : self.size // 2 + 4, col : col + 8] = (255, 200, 50)
        frame[:, :, 2] = 40
        return frame

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._x, self._t = float(self.np_random.uniform(-0.2, 0.2)), 0
        return self._frame(), {}

    def step(self, action):
        self._x = float(np.clip(self._x + 0.25 * float(np.asarray(action).reshape(-1)[0]), -1.0, 1.0))
        self._t += 1
        return self._frame(), self._x, False, self._t >= self.episode_length, {}

    def render(self) -> np.ndarray:
        return self._frame()
