"""Reading zip members within size limits, so that a zip bomb cannot exhaust memory.

A member's declared size is checked against its limit before anything is inflated
(:func:`check_member_sizes`), and :func:`read_member` counts the bytes while inflating and refuses a member as
soon as it passes its declared size or its limit (the declared sizes are not trusted alone); the CRC is checked
at the member's end. For ``.npz`` members, :class:`SmallArrays` and :func:`read_array_into` also check that a
member holds exactly the bytes its ``.npy`` header declares before reading its data. Agent zips
(:mod:`vmbrl3_sb3.agent.safe_zip`) and replay buffers (:mod:`vmbrl3_sb3.agent.buffers`) use it.
"""

from __future__ import annotations

import io
import math
import zipfile
import zlib
from collections.abc import Callable
from typing import Any

import numpy as np

CHUNK = 1 << 22


def too_large(name: str, what: str, size: int, limit: int) -> ValueError:
    """The error for ``what`` of file ``name`` being ``size`` bytes, over ``limit``."""
    return ValueError(f"{name}: {what} is {size} bytes, over the limit of {limit}; refusing to read it "
                      "(a zip bomb, or not a file vmbrl3 wrote)")


def check_member_sizes(archive: zipfile.ZipFile, name: str, limit_of: Callable[[str], int], total: int,
                       members: int) -> None:
    """Refuse ``archive`` (file ``name``) when it has more than ``members`` entries, an entry declares more than
    ``limit_of(entry)`` bytes, or all of them more than ``total``; reads only the zip's directory."""
    infos = archive.infolist()
    if len(infos) > members:
        raise ValueError(f"{name} has {len(infos)} entries, over the limit of {members}; refusing to read it")
    for info in infos:
        if info.file_size > limit_of(info.filename):
            raise too_large(name, f"entry {info.filename!r}", info.file_size, limit_of(info.filename))
    declared = sum(info.file_size for info in infos)
    if declared > total:
        raise too_large(name, "the sum of its entries", declared, total)


def read_member(archive: zipfile.ZipFile, entry: str, name: str, limit: int, keep: bool = True) -> bytes:
    """Inflate ``entry`` of ``archive`` (file ``name``) in chunks, refusing it as soon as it passes its declared
    size or ``limit``; its CRC is checked at its end. With ``keep=False`` it is only checked (returns b"")."""
    info = archive.getinfo(entry)
    data, size = bytearray(), 0
    try:
        with archive.open(info) as f:
            while chunk := f.read(CHUNK):
                size += len(chunk)
                if size > info.file_size:
                    raise ValueError(f"{name}: entry {entry!r} inflates past its declared {info.file_size} bytes; "
                                     "refusing it (a zip bomb, or a corrupted file)")
                if size > limit:
                    raise too_large(name, f"entry {entry!r}", info.file_size, limit)
                if keep:
                    data += chunk
    except zipfile.BadZipFile as err:
        raise ValueError(f"{name} is corrupted: entry {entry!r} fails its checksum ({err}); "
                         "write it again or copy it again") from err
    except (zlib.error, EOFError, OSError, NotImplementedError) as err:
        raise ValueError(f"{name} is corrupted: entry {entry!r} cannot be inflated ({type(err).__name__}: {err}); "
                         "write it again or copy it again") from err
    return bytes(data)


#: Largest small member of an npz (a replay buffer's meta, counters, space bounds), checked before it is read.
MAX_SMALL_MEMBER_BYTES = 16 << 20


def _read_header(f: Any, name: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """The (shape, fortran order, dtype) of an ``.npy`` stream positioned at its start."""
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(f)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(f)
    raise ValueError(f"{name}: unsupported .npy version {version}")


class SmallArrays:
    """``npz[name]`` for the small members of an open npz, read without pickle, each within
    :data:`MAX_SMALL_MEMBER_BYTES` and holding exactly the bytes its header declares."""

    def __init__(self, zf: zipfile.ZipFile) -> None:
        self.zf = zf

    def __getitem__(self, name: str) -> np.ndarray:
        declared = self.zf.getinfo(f"{name}.npy").file_size
        if declared > MAX_SMALL_MEMBER_BYTES:
            raise too_large(name, f"entry '{name}.npy'", declared, MAX_SMALL_MEMBER_BYTES)
        raw = read_member(self.zf, f"{name}.npy", name, MAX_SMALL_MEMBER_BYTES)
        f = io.BytesIO(raw)
        shape, _, dtype = _read_header(f, name)
        if dtype.hasobject or math.prod(shape) * dtype.itemsize != len(raw) - f.tell():
            raise ValueError(f"{name}: its header ({shape} {dtype}) does not match its {len(raw)} bytes")
        f.seek(0)
        return np.lib.format.read_array(f, allow_pickle=False)


def read_array_into(zf: zipfile.ZipFile, name: str, target: np.ndarray) -> None:
    """Read member ``name`` of an open npz straight into C-contiguous ``target`` (one copy, no temp array).

    Checks shape and dtype against ``target``; the zip CRC is checked when the last byte is read.
    """
    with zf.open(f"{name}.npy") as f:
        shape, fortran, dtype = _read_header(f, name)
        declared = zf.getinfo(f"{name}.npy").file_size - f.tell()
        if declared != target.nbytes:  # checked before the data is read: no member inflates past its array
            raise ValueError(f"{name} declares {declared} bytes of data, expected {target.nbytes}")
        if shape != target.shape or dtype != target.dtype or (fortran and target.ndim > 1):
            raise ValueError(f"{name} has shape {shape} {dtype}, expected {target.shape} {target.dtype}")
        if not target.flags.c_contiguous:
            raise TypeError(f"{name}: the target array must be C-contiguous")
        view = memoryview(target.reshape(-1).view(np.uint8))
        done = 0
        while done < len(view):
            got = f.readinto(view[done : done + (1 << 24)])
            if not got:
                raise EOFError(f"{name} ends after {done} of {len(view)} bytes")
            done += got
        if f.read(1):
            raise ValueError(f"{name} has trailing bytes")


__all__ = ["CHUNK", "MAX_SMALL_MEMBER_BYTES", "SmallArrays", "check_member_sizes", "read_array_into", "read_member",
           "too_large"]
