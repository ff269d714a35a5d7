"""Gymnasium pixel envs for visual model-based RL: DeepMind Control and Meta-world.

Importing this package picks a headless OpenGL backend (before MuJoCo is imported) and registers
``DMC-<domain>-<task>`` and ``MW-<task>`` ids::

    import wrappers
    env = wrappers.make("DMC-cheetah-run")  # or gym.make(...): obs (64, 64, 3) uint8, actions in [-1, 1]
"""

from wrappers.rendering import configure_gl

GL_BACKEND = configure_gl()  # must run before anything imports mujoco or dm_control

from wrappers.common import PixelEnv, UnknownEnvError  # noqa: E402
from wrappers.dmc import DMCPixelEnv  # noqa: E402
from wrappers.metaworld_env import METAWORLD_TASKS, MetaWorldPixelEnv  # noqa: E402
from wrappers.registration import DMC_IDS, MW_IDS, make, register_envs  # noqa: E402

register_envs()

__all__ = [
    "DMC_IDS",
    "GL_BACKEND",
    "METAWORLD_TASKS",
    "MW_IDS",
    "DMCPixelEnv",
    "MetaWorldPixelEnv",
    "PixelEnv",
    "UnknownEnvError",
    "make",
    "register_envs",
]

_LAZY = {"FeatureEncoder": "wrappers.encoder", "MAEFeatures": "wrappers.encoder", "VecMAEFeatures": "wrappers.encoder"}


def __getattr__(name: str) -> object:
    """``wrappers.MAEFeatures`` and the other encoder wrappers, imported at first use (they need torch)."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'wrappers' has no attribute {name!r}")
