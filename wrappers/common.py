"""What the DMC and Meta-world pixel envs share: action repeat, frame limit, frames, rendering.

The envs make their GL contexts at the first frame, not when they are built: ``gym.make_vec(id, n,
vectorization_mode="async")`` builds one env in the parent to read its spaces and then forks the workers
(multiprocessing's default ``fork`` on Linux), and Mesa's EGL hangs forever in a child forked after its
parent created a context. A child forked after that raises :class:`ForkAfterGLError` at its first frame
instead of hanging.
"""

from __future__ import annotations

import difflib
import os
import sys
from collections.abc import Iterable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from wrappers.rendering import FrameRenderer, check_gl, find_camera

_FORKED_AFTER_EGL_CONTEXT = False
"""Whether this process was forked from one that had created an EGL context (MuJoCo's ``mujoco.egl``)."""


def _after_fork_in_child() -> None:
    global _FORKED_AFTER_EGL_CONTEXT
    egl = sys.modules.get("mujoco.egl")
    _FORKED_AFTER_EGL_CONTEXT |= egl is not None and getattr(egl, "EGL_DISPLAY", None) is not None


os.register_at_fork(after_in_child=_after_fork_in_child)


class ForkAfterGLError(RuntimeError):
    """This process was forked after its parent made an EGL context: Mesa cannot make one here (it would hang)."""


class UnknownEnvError(gym.error.NameNotFound, ValueError):
    """An env id, task or domain that does not exist; the message names the nearest valid ones."""


def unknown(what: str, name: str, valid: Iterable[str], hint: str = "") -> UnknownEnvError:
    """The error for an unknown name, naming the nearest valid ones (``difflib``).

    :param what: what the name is, e.g. ``"env id"``.
    :param name: the unknown name.
    :param valid: the valid names.
    :param hint: text appended to the message.
    """
    valid = list(valid)
    nearest = difflib.get_close_matches(name, valid, n=5, cutoff=0.4)
    suggestion = f" Did you mean: {', '.join(nearest)}?" if nearest else f" Valid: {', '.join(valid[:10])}, ..."
    return UnknownEnvError(f"Unknown {what} {name!r}.{suggestion}{hint}")


class PixelEnv(gym.Env[np.ndarray, np.ndarray]):
    """Base of the pixel envs: ``size x size x 3`` uint8 frames, actions in [-1, 1].

    One agent step repeats the action ``action_repeat`` times (rewards summed) and renders once,
    after the last frame. The episode is truncated when ``time_limit`` simulator frames have run.
    ``info`` holds ``frames`` (simulator frames so far) and ``state`` (the low-dimensional state).

    Subclasses set ``self.model``/``self.data`` (MuJoCo) and implement :meth:`_reset_sim`,
    :meth:`_step_sim` and :meth:`_state` (and :meth:`_sim_action` when actions need rescaling).

    :param action_dim: number of action dimensions.
    :param camera: camera id or name to render.
    :param size: frame height and width of the observation.
    :param action_repeat: simulator frames per agent step.
    :param time_limit: simulator frames per episode.
    :param fast_render: render the observation without shadows, reflections and anti-aliasing.
    :param render_mode: ``"rgb_array"`` makes :meth:`render` return a ``render_size`` frame for people.
    :param render_size: frame size of :meth:`render`.
    :param frame_rate: simulator frames per simulated second (sets ``metadata["render_fps"]``).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 50}
    model: Any
    data: Any

    def __init__(
        self,
        action_dim: int,
        camera: int | str,
        size: int,
        action_repeat: int,
        time_limit: int,
        fast_render: bool,
        render_mode: str | None,
        render_size: int,
        frame_rate: float,
    ) -> None:
        if size < 1 or render_size < 1 or action_repeat < 1 or time_limit < 1:
            raise ValueError("size, render_size, action_repeat and time_limit must be positive")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}")
        self.size, self.camera, self.action_repeat, self.time_limit = size, camera, action_repeat, time_limit
        self.fast_render, self.render_mode, self.render_size = fast_render, render_mode, render_size
        self.metadata = {**self.metadata, "render_fps": max(1, round(frame_rate / action_repeat))}
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        check_gl()  # no headless backend: say what to install now, not at the first frame
        find_camera(self.model, camera)
        self._renderer: FrameRenderer | None = None  # made at the first frame (see the module docstring)
        self._human_renderer: FrameRenderer | None = None
        self._frames = 0

    def _reset_sim(self, seed: int) -> dict[str, Any]:
        """Start a simulator episode seeded by ``seed``; return extra info."""
        raise NotImplementedError

    def _step_sim(self, action: np.ndarray) -> tuple[float, bool, dict[str, Any]]:
        """Advance one simulator frame; return reward, terminated and extra info."""
        raise NotImplementedError

    def _sim_action(self, action: np.ndarray) -> np.ndarray:
        """The simulator's action for a clipped agent action (once per agent step; default: itself)."""
        return action

    def _state(self) -> np.ndarray:
        """The low-dimensional state now, as a flat float64 array."""
        raise NotImplementedError

    def _merge_info(self, infos: list[dict[str, Any]]) -> dict[str, Any]:
        """Combine the extra info of the frames of one agent step (default: the last frame's)."""
        return infos[-1]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode; ``reset(seed=s)`` makes it, frames included, reproducible.

        :param seed: seeds the episode and the ones after it (until the next seed).
        :param options: unused.
        """
        super().reset(seed=seed)
        self._frames = 0
        info = self._reset_sim(int(self.np_random.integers(2**31)))
        return self._observe(), {**info, "frames": 0, "state": self._state()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict]:
        """Repeat ``action`` for ``action_repeat`` frames (or up to the frame limit), render once.

        :param action: in [-1, 1] (clipped), shape ``action_space.shape``.
        """
        action = self._sim_action(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        reward, terminated, infos = 0.0, False, []
        for _ in range(self.action_repeat):
            frame_reward, terminated, info = self._step_sim(action)
            reward += frame_reward
            infos.append(info)
            self._frames += 1
            if terminated or self._frames >= self.time_limit:
                break
        truncated = not terminated and self._frames >= self.time_limit
        info = {**self._merge_info(infos), "frames": self._frames, "state": self._state()}
        return self._observe(), reward, terminated, truncated, info

    def _observe(self) -> np.ndarray:
        """The observation frame; its renderer (a GL context) is made at the first one, not in ``__init__``."""
        if self._renderer is None:
            self._renderer = _new_renderer(self.model, self.size, self.camera, self.fast_render)
        return self._renderer.render(self.data)

    def render(self) -> np.ndarray | None:
        """A ``render_size`` frame of the current state with full render quality (for videos).

        Returns ``None`` unless the env was made with ``render_mode="rgb_array"``.
        """
        if self.render_mode != "rgb_array":
            return None
        if self._human_renderer is None:
            self._human_renderer = _new_renderer(self.model, self.render_size, self.camera, fast=False)
        return self._human_renderer.render(self.data)

    def close(self) -> None:
        """Free the render contexts."""
        for renderer in (getattr(self, "_renderer", None), getattr(self, "_human_renderer", None)):
            if renderer is not None:
                renderer.close()
        super().close()


def _new_renderer(model: Any, size: int, camera: int | str, fast: bool) -> FrameRenderer:
    """A :class:`FrameRenderer`, or :class:`ForkAfterGLError` where making its context would hang."""
    if _FORKED_AFTER_EGL_CONTEXT:
        raise ForkAfterGLError(
            "this process was forked (multiprocessing's 'fork' start method) after its parent had made an EGL "
            "context, and Mesa's EGL hangs making one in such a child. Make and render the envs only in the "
            "workers, or start them with 'forkserver' or 'spawn': gym.make_vec(id, n, vectorization_mode='async', "
            "vector_kwargs={'context': 'forkserver'}), SubprocVecEnv(fns, start_method='forkserver')."
        )
    return FrameRenderer(model, size, camera, fast=fast)
