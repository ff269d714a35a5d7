"""Keep freed memory inside the process (glibc malloc), so big tensors reuse pages instead of faulting in new ones.

A training update frees its activations and allocates them again at the next update. glibc serves every block
over its mmap threshold (32 MiB at most) with a fresh ``mmap`` that is unmapped on ``free``, so each update
page-faults, and the kernel zeroes, all of its big activations again (the ``paper`` preset's are 50-200 MB).
With mmap off and no trimming the heap keeps those pages. The cost: the process does not hand memory back to the
OS between updates, and fragmentation of the heap can raise the peak RSS. What it saves and costs on a machine:
``python -m benchmarks.train_throughput --malloc-compare paper`` (the README's Benchmarks).

``VMBRL3_KEEP_FREED_MEMORY=0`` in the environment leaves malloc as it is.

With mmap off, ``np.zeros`` of a big array is served from the heap too and zeroed at once, all its pages
committed: arrays that must stay lazy (the replay buffer) come from :func:`lazy_zeros` instead.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import platform

import numpy as np
from numpy.typing import DTypeLike

ENV_VAR = "VMBRL3_KEEP_FREED_MEMORY"
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
_NEVER = -1  # man mallopt: M_TRIM_THRESHOLD -1 disables trimming completely

_state: bool | None = None

LAZY_MIN_BYTES = 1 << 20
"""Arrays of at least this many bytes get their own mapping in :func:`lazy_zeros`; smaller ones ``np.zeros``."""


def keep_freed_memory() -> bool:
    """Serve big blocks from the heap and never trim it (glibc ``mallopt``), once per process.

    Called by :class:`~vmbrl3_sb3.VMBRL3` and the pre-trainer when they run on the CPU.

    :return: whether it is in effect: False on non-glibc systems, when mallopt refuses, or when
        ``VMBRL3_KEEP_FREED_MEMORY`` is ``0``.
    """
    global _state
    if _state is None:
        _state = _apply()
    return _state


def _apply() -> bool:
    if os.environ.get(ENV_VAR, "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, _NEVER))


def lazy_zeros(shape: tuple[int, ...], dtype: DTypeLike) -> np.ndarray:
    """A zeroed array whose pages are committed only when written, whatever malloc's settings.

    A private anonymous mmap (copy-on-write in a forked child, like heap memory), unmapped when the array is
    freed: without it, an agent made after :func:`keep_freed_memory` (a second agent in the process, a
    ``reset`` buffer) would zero and commit its whole replay buffer at once and keep the pages after it is freed.
    Raises MemoryError where the mapping cannot be made.
    """
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if nbytes < LAZY_MIN_BYTES or not hasattr(mmap, "MAP_PRIVATE"):  # Windows: no flags (and no mallopt)
        return np.zeros(shape, dtype)
    try:
        mapping = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE)
    except OSError as err:
        raise MemoryError(f"cannot map {nbytes} bytes: {err}") from err
    return np.frombuffer(mapping, dtype=dtype).reshape(shape)


__all__ = ["ENV_VAR", "LAZY_MIN_BYTES", "keep_freed_memory", "lazy_zeros"]
