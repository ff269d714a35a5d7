"""vmbrl3-sb3: visual model-based RL with unsupervised pre-training, Stable-Baselines3 style."""

import wrappers  # noqa: F401  (registers the DMC-* and MW-* ids)
from vmbrl3_sb3 import _old_paths
from vmbrl3_sb3.common import __version__

_old_paths.install()  # vmbrl3_sb3.vmbrl3, vmbrl3_sb3.cli, ...: the paths before the layers


def __getattr__(name: str):
    if name == "VMBRL3":
        from vmbrl3_sb3.agent.vmbrl3 import VMBRL3

        return VMBRL3
    raise AttributeError(name)


__all__ = ["VMBRL3", "__version__"]
