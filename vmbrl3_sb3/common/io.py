"""Atomic file writing (a reader sees the old file or the complete new one, never a partial write), and YAML-safe
copies of what a run records."""

from __future__ import annotations

import errno
import os
import secrets
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

__all__ = ["NOT_WRITABLE", "atomic_save_npz", "atomic_write", "atomic_write_bytes", "check_writable", "yaml_safe"]

#: errnos of a place that cannot be written: a read-only file system, permissions, an immutable folder.
NOT_WRITABLE = (errno.EROFS, errno.EACCES, errno.EPERM)


def _fsync_dir(folder: Path) -> None:
    """Make a rename inside ``folder`` durable (POSIX only; a no-op elsewhere)."""
    if os.name != "posix":
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], writer: Callable[[BinaryIO], None]) -> Path:
    """Write ``path`` atomically: ``writer(f)`` fills a temp file beside it, then flush, fsync, rename.

    The parent folder is created if needed and fsynced after the rename. The temp file gets the usual
    permissions (0o666 minus the umask). On any error the temp file is removed and ``path`` is left as it
    was. Returns ``path`` as a ``Path``.
    """
    path = Path(path)
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = folder / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
            break
        except FileExistsError:
            continue
        except OSError as err:  # name the file asked for, not the temp file
            raise OSError(err.errno, err.strerror, str(path)) from err
    try:
        with os.fdopen(fd, "wb") as f:
            writer(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if err.filename is None:  # e.g. ENOSPC from a write: name the file, for the message
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(folder)
    return path


def check_writable(path: str | os.PathLike[str], flag: str, folder: bool = False) -> Path:
    """Fail before the work, not after it, when ``path`` cannot be written: creates the folder ``path`` is in (with
    ``folder``: ``path`` itself) and a temp file there. Returns that folder.

    :param flag: the option that named ``path`` (``--json``), for the message.
    :raises ValueError: naming ``path``, why, and that another place is needed.
    """
    target = Path(path) if folder else Path(path).parent
    try:
        target.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=target):
            pass
    except OSError as err:
        raise ValueError(f"{flag} {path}: cannot write into {target} ({err.strerror}); pass a writable place "
                         "(or fix its permissions)") from err
    return target


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Atomically replace ``path`` with ``data``."""
    return atomic_write(path, lambda f: f.write(data))


def atomic_save_npz(path: str | os.PathLike[str], *, compress: bool = False, **arrays: np.ndarray) -> Path:
    """Atomically write ``arrays`` as an ``.npz`` at exactly ``path`` (no ``.npz`` suffix is added).

    Object arrays are refused so that the file always loads with ``np.load(..., allow_pickle=False)``.
    ``compress`` selects zip deflate (smaller, much slower for large frame arrays).
    """
    for name, arr in arrays.items():
        if np.asarray(arr).dtype.hasobject:
            raise TypeError(f"array {name!r} has dtype object; it would need pickle to load")
    save = np.savez_compressed if compress else np.savez
    return atomic_write(path, lambda f: save(f, **arrays))


def yaml_safe(value: Any) -> Any:
    """A YAML-safe copy (tuples to lists, subclasses of plain types to them, anything else to its string)."""
    if isinstance(value, dict):
        return {str(k): yaml_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [yaml_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if value is None:
        return None
    for kind in (bool, int, float, str):
        if isinstance(value, kind):
            return kind(value)
    return str(value)
