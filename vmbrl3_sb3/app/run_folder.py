"""A ``vmbrl3 train`` run folder: its name, and what makes it safe to share and to resume (its env is never
imported on its own, and one writer at a time holds it).

- :func:`run_name`, :func:`next_run_dir`: the first run of ``(env, variant, seed)`` is
  ``LOG_DIR/<env>_<variant>_s<seed>/`` (the name ``--resume`` and the benchmarks' study runner look for);
  another one with the same flags goes to ``<name>_2``, then ``<name>_3``, as rl-zoo numbers its runs: a new
  run never refuses, nor overwrites, an existing one.

- :func:`run_env`: a run folder may come from anyone, and an import path in its ``config.yml``
  (``pkg.mod:Env``) would import, and so run, code the folder names; it resolves only to registered ids unless
  the user passes ``--env`` (which also keeps ``--env pkg.mod:Env`` working for one's own runs).
- :class:`RunLock`: an exclusive ``fcntl.flock`` on ``RUN/.vmbrl3.lock``, which holds the holder's pid, so that a
  second ``vmbrl3 train`` on the same folder stops at once with one line naming it instead of overwriting its
  checkpoints. The kernel releases the lock when the process ends, however it ends (SIGKILL included).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shlex
import shutil
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

import yaml

RUN_FORMAT = "vmbrl3-run-1"
CONFIG = "config.yml"
LOCK = ".vmbrl3.lock"


def read_config(run_dir: str | Path) -> dict[str, Any]:
    """The ``config.yml`` of a run folder."""
    path = Path(run_dir) / CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a vmbrl3 train run folder (no {CONFIG} in it)")
    try:
        with open(path) as f:
            config = yaml.safe_load(f)
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        detail = " ".join(str(err).split())
        raise ValueError(f"{path} is not valid YAML ({detail}); restore it (every run writes it atomically, so "
                         "someone edited it) or start another run") from err
    if not isinstance(config, dict) or config.get("format") != RUN_FORMAT:
        raise ValueError(f"{path} is not a vmbrl3 run config (format {RUN_FORMAT})")
    resumed = config.setdefault("resumed", [])
    if "env" not in config or not isinstance(config.get("settings"), dict) or not isinstance(resumed, list):
        raise ValueError(f"{path} lacks its env, settings or resume list: restore it or start another run")
    return config


def run_name(env_id: str, variant: str, seed: int) -> str:
    """``<env>_<variant>_s<seed>``, the env made file-name safe (``tests.envs:DotEnv`` -> ``tests.envs-DotEnv``)."""
    return f"{re.sub(r'[^A-Za-z0-9._-]+', '-', env_id)}_{variant}_s{seed}"


def run_number(folder: Path, name: str) -> int | None:
    """``n`` of a folder called ``<name>_<n>`` (1 for ``<name>`` itself), None for any other folder."""
    if folder.name == name:
        return 1
    match = re.fullmatch(re.escape(name) + r"_(\d+)", folder.name)
    return int(match.group(1)) if match else None


def next_run_dir(log_dir: str | Path, name: str) -> Path:
    """The folder of a new run called ``name`` in ``log_dir``: ``name``, else ``name_<highest number + 1>``."""
    log_dir = Path(log_dir)
    folders = [p for p in log_dir.iterdir() if p.is_dir()] if log_dir.is_dir() else []
    numbers = [n for n in (run_number(p, name) for p in folders) if n is not None]
    return log_dir / (name if not numbers else f"{name}_{max(numbers) + 1}")


def run_env(stored: Any, run_dir: str | Path, given: str | None) -> str:
    """The env id of a run: ``given`` (the user's ``--env``) if any, else ``stored`` (the run's), which must then be
    a registered id (no ``module:attr`` import path)."""
    if given:
        return str(given)
    config = Path(run_dir) / CONFIG
    if not isinstance(stored, str) or not stored:
        raise ValueError(f"{config} names no env; pass --env")
    if ":" in stored:
        raise ValueError(f"{config} names the env {stored!r}, an import path: importing it would run code the run "
                         f"folder names, so vmbrl3 never does on its own; if you trust it, pass --env {stored}")
    return stored


def resume_command(run_dir: str | Path) -> str:
    """The command that resumes the run in ``run_dir``: with ``--env`` when its env is an import path (which a
    resume imports only when the user names it)."""
    try:
        env = yaml.safe_load((Path(run_dir) / CONFIG).read_text()).get("env")
    except (OSError, yaml.YAMLError, AttributeError):
        env = None
    extra = ["--env", env] if isinstance(env, str) and ":" in env else []
    return shlex.join(["vmbrl3", "train", "--resume", str(run_dir), *extra])


class RunFolderBusy(ValueError):
    """Another process holds the run folder's lock."""


class RunLock:
    """``with RunLock(run_dir):`` holds ``run_dir``'s exclusive lock (the folder must exist) or raises
    :class:`RunFolderBusy` naming the holder's pid at once (it never waits)."""

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock and write this process' pid into the lock file."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunFolderBusy(
                f"run folder {self.run_dir} is in use by another vmbrl3 train (pid {holder}); wait for it to end or "
                f"stop it (kill {holder}), or use another --log-dir/--seed: two writers would overwrite each other's "
                "checkpoints"
            ) from err
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        """Clear the pid and drop the lock (a no-op when not held)."""
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
        except OSError:
            pass  # e.g. the folder was removed meanwhile: the lock goes with the descriptor anyway
        finally:
            os.close(self._fd)  # closing the last descriptor releases the flock
            self._fd = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None) -> None:
        self.release()


@contextlib.contextmanager
def holding(run_dir: Path, config_name: str = CONFIG) -> Iterator[RunLock]:
    """Create ``run_dir`` if needed and hold its :class:`RunLock` for the ``with`` block; when the block fails
    before the run wrote ``config_name`` into a folder it created, the folders it created are removed (no empty
    run folder, nor log folder, is left behind). A folder that cannot be written (read-only) is a ValueError
    saying so, before any work."""
    created = next((p for p in reversed([run_dir, *run_dir.parents]) if not p.exists()), None)  # the topmost new one
    lock = RunLock(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        lock.acquire()
    except RunFolderBusy:
        raise
    except OSError as err:
        raise ValueError(f"cannot write the run folder {run_dir} ({err.strerror}): pass a writable --log-dir (to "
                         "resume a run kept on a read-only disk, copy its folder somewhere writable)") from err
    try:
        yield lock
    except BaseException:
        if created is not None and not (run_dir / config_name).is_file():
            shutil.rmtree(created, ignore_errors=True)
        raise
    finally:
        lock.release()


__all__ = ["CONFIG", "LOCK", "RUN_FORMAT", "RunFolderBusy", "RunLock", "holding",
           "next_run_dir", "read_config", "resume_command", "run_env", "run_name", "run_number"]
