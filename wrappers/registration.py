"""Gymnasium ids for the pixel envs: ``DMC-<domain>-<task>`` and ``MW-<task>``."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from dm_control import suite

from wrappers.common import unknown
from wrappers.metaworld_env import METAWORLD_TASKS

DMC_IDS: list[str] = [f"DMC-{domain}-{task}" for domain, task in suite.ALL_TASKS]
"""One id per ``dm_control.suite.ALL_TASKS`` entry, e.g. ``"DMC-cheetah-run"``."""

MW_IDS: list[str] = [f"MW-{task}" for task in METAWORLD_TASKS]
"""One id per Meta-world v3 task, e.g. ``"MW-drawer-open"``."""


def register_envs() -> None:
    """Register :data:`DMC_IDS` and :data:`MW_IDS` with Gymnasium (again is harmless).

    The envs count their own frame limit, so no ``TimeLimit`` is added (``max_episode_steps=None``).
    """
    for env_id, (domain, task) in zip(DMC_IDS, suite.ALL_TASKS, strict=True):
        if env_id not in gym.registry:
            gym.register(env_id, "wrappers.dmc:DMCPixelEnv", kwargs={"domain": domain, "task": task})
    for env_id, task in zip(MW_IDS, METAWORLD_TASKS, strict=True):
        if env_id not in gym.registry:
            gym.register(env_id, "wrappers.metaworld_env:MetaWorldPixelEnv", kwargs={"task": task})


def make(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id, **kwargs)``, with an error naming the nearest ids for an unknown one.

    Args:
        env_id: a registered id, e.g. ``"DMC-cheetah-run"`` or ``"MW-drawer-open"``.
        **kwargs: passed to the env, e.g. ``size=84, camera=..., action_repeat=4, render_mode=...``.

    Raises:
        UnknownEnvError: (a ``ValueError`` and ``gymnasium.error.NameNotFound``) for an unknown id.
    """
    if env_id not in gym.registry:
        raise unknown("env id", env_id, list(gym.registry), " (see wrappers.DMC_IDS and wrappers.MW_IDS)")
    return gym.make(env_id, **kwargs)
