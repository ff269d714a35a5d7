"""Shared by the benchmarks: what machine ran them, how much CPU the host stole, atomic JSON, figures without pyplot."""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import psutil

from vmbrl3_sb3.common.io import atomic_write
from vmbrl3_sb3.common.machine import cpu_model, package_versions

if TYPE_CHECKING:
    from matplotlib.figure import Figure

ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "MUJOCO_GL", "PYOPENGL_PLATFORM", "LP_NUM_THREADS")
"""Environment variables that change benchmark results; recorded when set."""


def machine_info(packages: tuple[str, ...] = ("torch", "numpy", "mujoco", "gymnasium")) -> dict[str, Any]:
    """The machine and software a benchmark ran on.

    :param packages: distributions whose installed versions to record (missing ones are ``None``).

    :return: CPU model, logical cores (all and usable by this process), memory, Python, OS, the package
        versions, the set :data:`ENV_VARS` and the time.
    """
    versions = package_versions(packages)
    memory_gib = round(psutil.virtual_memory().total / 2**30, 1)
    return {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "memory_gib": memory_gib,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": versions,
        "env": {name: os.environ[name] for name in ENV_VARS if name in os.environ},
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def git_commit() -> str | None:
    """The commit of the checkout the benchmark runs from (``+dirty`` when files differ from it), or None."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty else "")


def command_line() -> str:
    """The command that ran this process, with the :data:`ENV_VARS` that were set, e.g. for a JSON report."""
    env = " ".join(f"{name}={shlex.quote(os.environ[name])}" for name in ENV_VARS if name in os.environ)
    main = sys.modules["__main__"]
    spec = getattr(main, "__spec__", None)
    args = ["-m", spec.name, *sys.argv[1:]] if spec is not None and spec.name else sys.argv
    return " ".join(part for part in (env, "python", shlex.join(args)) if part)


def _cpu_times() -> list[float] | None:
    """All CPUs' seconds of user, nice, system, idle, iowait, irq, softirq and steal time (psutil), or ``None``
    where the system does not count steal time (it is Linux's)."""
    times = psutil.cpu_times()
    fields = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
    return [float(getattr(times, f)) for f in fields] if all(hasattr(times, f) for f in fields) else None


def _own_cpu_seconds() -> float:
    """CPU seconds of this process and of its children that have been waited for (a study's training runs)."""
    times = os.times()
    return times.user + times.system + times.children_user + times.children_system


class StealMeter:
    """Measures how much of the machine's CPU time was not ours while the ``with`` block ran.

    ``fraction``: share of all CPUs' time stolen by the hypervisor (a virtual CPU wanted to run,
    the host ran something else; it slows timings without showing in ``ps``), 0..1 (0.5 on 2 cores
    is one core's worth). ``seconds``: the stolen CPU-seconds. ``others_fraction``: share of all
    CPUs' time that other processes of this machine used (not this one, nor its children that ended and
    were waited for inside the block). All are ``None`` where the system counts no steal time.

    Example::

        with StealMeter() as steal:
            run()
        print(steal.fraction, steal.others_fraction)
    """

    def __init__(self) -> None:
        self.fraction: float | None = None
        self.seconds: float | None = None
        self.others_fraction: float | None = None
        self._start: list[int] | None = None
        self._own_start = 0.0

    def __enter__(self) -> StealMeter:
        self._start, self._own_start = _cpu_times(), _own_cpu_seconds()
        return self

    def __exit__(self, *exc: object) -> None:
        end, own = _cpu_times(), _own_cpu_seconds() - self._own_start
        if self._start is None or end is None:
            return
        user, nice, system, idle, iowait, irq, softirq, steal = (b - a for a, b in zip(self._start, end, strict=True))
        total = user + nice + system + idle + iowait + irq + softirq + steal
        busy = user + nice + system + irq + softirq
        self.seconds = steal
        self.fraction = steal / total if total else 0.0
        self.others_fraction = max(0.0, busy - own) / total if total else 0.0

    def as_dict(self) -> dict[str, float | None]:
        """``steal_fraction``, ``steal_cpu_seconds`` and ``others_cpu_fraction`` for a JSON report."""
        return {"steal_fraction": self.fraction, "steal_cpu_seconds": self.seconds,
                "others_cpu_fraction": self.others_fraction}


def _to_json(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy arrays and scalars, torch tensors
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write ``data`` as indented JSON to ``path`` atomically (a reader sees the old or the new file).

    :param path: the output file; missing parent folders are created.
    :param data: JSON-able data; numpy values and paths are converted.

    :return: The path written.
    """
    text = json.dumps(data, indent=2, default=_to_json) + "\n"  # fails before any file is touched
    return atomic_write(path, lambda f: f.write(text.encode()))


def subplots(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float], dpi: float = 110,
             **kwargs: Any) -> tuple[Figure, Any]:
    """``plt.subplots`` without pyplot: a figure laid out tight when drawn, of no GUI backend and no global figure
    list, so a benchmark needs no ``matplotlib.use("Agg")`` and nothing to close (write it with
    ``vmbrl3_sb3.app.plotting.save_figure``); ``kwargs`` go to ``Figure.subplots``."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi, layout="tight")
    return fig, fig.subplots(nrows, ncols, **kwargs)
