"""vmbrl3-sb3: visual model-based RL with unsupervised pre-training, Stable-Baselines3 style."""

import wrappers  # noqa: F401  (registers the DMC-* and MW-* ids)

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "VMBRL3":
        from vmbrl3_sb3.agent.vmbrl3 import VMBRL3

        return VMBRL3
    raise AttributeError(name)


__all__ = ["VMBRL3", "__version__"]
