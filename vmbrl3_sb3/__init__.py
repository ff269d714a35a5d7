"""vmbrl3-sb3: visual model-based RL with unsupervised pre-training, Stable-Baselines3 style."""

import os

import wrappers  # noqa: F401  (registers the DMC-* and MW-* ids)

# PyTorch's CPU allocator backs allocations of 2 MiB and more with transparent huge pages: the large
# activations of an update then fault in 2 MiB pages, not 4 KiB ones (read at the first large allocation;
# THP_MEM_ALLOC_ENABLE=0 turns it off).
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "VMBRL3":
        from vmbrl3_sb3.vmbrl3 import VMBRL3

        return VMBRL3
    raise AttributeError(name)


__all__ = ["VMBRL3", "__version__"]
