"""Gymnasium ids for the pixel envs: ``DMC-<domain>-<task>`` and ``MW-<task>``.

Registration reads the static task lists of :mod:`wrappers.ids` and points each id at its env class
by entry point, so registering imports no simulator: dm_control or Meta-world load when an env is made.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from wrappers.common import unknown
from wrappers.ids import DMC_IDS, DMC_TASKS, METAWORLD_TASKS, MW_IDS


def register_envs() -> None:
    """Register :data:`~wrappers.ids.DMC_IDS` and :data:`~wrappers.ids.MW_IDS` with Gymnasium (again is harmless).

    The envs count their own frame limit, so no ``TimeLimit`` is added (``max_episode_steps=None``).
    """
    for env_id, (domain, task) in zip(DMC_IDS, DMC_TASKS, strict=True):
        if env_id not in gym.registry:
            gym.register(env_id, "wrappers.dmc:DMCPixelEnv", kwargs={"domain": domain, "task": task})
    for env_id, task in zip(MW_IDS, METAWORLD_TASKS, strict=True):
        if env_id not in gym.registry:
            gym.register(env_id, "wrappers.metaworld_env:MetaWorldPixelEnv", kwargs={"task": task})


def make(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id, **kwargs)``, with an error naming the nearest ids for an unknown one.

    :param env_id: a registered id, e.g. ``"DMC-cheetah-run"`` or ``"MW-drawer-open"``.
    :param kwargs: passed to the env, e.g. ``size=84, camera=..., action_repeat=4, render_mode=...``.

    :raises UnknownEnvError: (a ``ValueError`` and ``gymnasium.error.NameNotFound``) for an unknown id.
    """
    if env_id not in gym.registry:
        raise unknown("env id", env_id, list(gym.registry), " (see wrappers.DMC_IDS and wrappers.MW_IDS)")
    return gym.make(env_id, **kwargs)
