"""Gymnasium pixel envs for visual model-based RL: DeepMind Control and Meta-world.

Importing this package registers ``DMC-<domain>-<task>`` and ``MW-<task>`` ids and loads no simulator:
dm_control, Meta-world and MuJoCo (and, with EGL, Mesa) load when the first env is made, after the
headless OpenGL backend is chosen and ``triton`` (where installed) is imported::

    import wrappers
    env = wrappers.make("DMC-cheetah-run")  # or gym.make(...): obs (64, 64, 3) uint8, actions in [-1, 1]
"""

from __future__ import annotations

import importlib
from typing import Any

from wrappers.common import PixelEnv, UnknownEnvError
from wrappers.episodes import AnySuccess, EnvError, EnvErrors, SeededEpisodes
from wrappers.ids import DMC_IDS, METAWORLD_TASKS, MW_IDS
from wrappers.registration import make, register_envs

register_envs()

_LAZY = {
    "DMCPixelEnv": "wrappers.dmc",
    "MetaWorldPixelEnv": "wrappers.metaworld_env",
    "FeatureEncoder": "wrappers.encoder",
    "MAEFeatures": "wrappers.encoder",
    "VecMAEFeatures": "wrappers.encoder",
}


def __getattr__(name: str) -> Any:
    """Imported at first use: the env classes (they load their simulator) and the encoder wrappers (they need
    torch and the agent); ``GL_BACKEND`` is chosen when first read."""
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name == "GL_BACKEND":
        from wrappers.rendering import prepare_simulator

        return prepare_simulator()
    raise AttributeError(f"module 'wrappers' has no attribute {name!r}")


__all__ = [
    "AnySuccess",
    "EnvError",
    "EnvErrors",
    "SeededEpisodes",
    "DMC_IDS",
    "GL_BACKEND",
    "METAWORLD_TASKS",
    "MW_IDS",
    "DMCPixelEnv",
    "FeatureEncoder",
    "MAEFeatures",
    "MetaWorldPixelEnv",
    "PixelEnv",
    "UnknownEnvError",
    "VecMAEFeatures",
    "make",
    "register_envs",
]
