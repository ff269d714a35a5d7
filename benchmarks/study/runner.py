"""The runner of a training study: up to N ``vmbrl3 train --resume`` subprocesses at a time, stoppable, resumable.

A study is a plan of runs (:class:`PlannedRun`: a run folder and the command that trains it there). The
:class:`Study` trains every unfinished run of the plan, in plan order, up to ``workers`` at a time, each with
``OMP_NUM_THREADS=threads``, starting the next one whenever one ends; a finished run is skipped, an unfinished one
goes on from its newest checkpoint (``--resume``). A stop (a time limit, Ctrl-C, SIGTERM) reaches every running
run once (SIGINT for Ctrl-C, SIGTERM otherwise); each trains on to its next episode boundary to write an exact
checkpoint, and gets SIGKILL on a second Ctrl-C / SIGTERM or ``STOP_GRACE_S`` after. ``RUNS_DIR/ledger.json``
keeps each subprocess' commit (the code that ran it), wall time, exit code and why it stopped,
``RUNS_DIR/logs/<run>.log`` its output, and
``RUNS_DIR/.study.lock`` (:class:`StudyLock`) keeps two studies out of one runs dir.

What the runs mean (arms, aggregation) is the study's own: :mod:`benchmarks.study.sample_efficiency`.
``benchmarks/study/README.md`` describes both, the ledger's format and how a study resumes.
"""

from __future__ import annotations

import ctypes
import datetime
import fcntl
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from benchmarks.common import StealMeter, git_commit, write_json
from vmbrl3_sb3.app.run import Run

ROOT = Path(__file__).resolve().parents[2]  # the repository (on the runs' PYTHONPATH)
LEDGER = "ledger.json"
LOGS = "logs"
LOCK = ".study.lock"
#: A finished run's record where its folder lacks the final model and checkpoints (restored from git).
FINISHED = "finished.json"
POLL_S = 0.5
TAIL_LINES = 30
STOPPED_CODES = (130, 143, -signal.SIGINT, -signal.SIGTERM)
PR_SET_PDEATHSIG = 1
# On its first SIGINT / SIGTERM ``vmbrl3 train`` trains on to the next episode boundary (at most one episode:
# minutes on one core at the small preset, longer when runs share the cores) to write an exact checkpoint, then
# exits (143 for SIGTERM, 130 for SIGINT); a run still alive this long after its signal gets SIGKILL.
STOP_GRACE_S = 900.0


@dataclass(frozen=True)
class PlannedRun:
    """One run of a study: its labels in the ledger, its folder, and the ``vmbrl3 train --resume`` command
    (argv) that trains it there.

    :param arm: the study's label of the run when it is not the variant's (the ledger then records it too).
    """

    task: str
    variant: str
    seed: int
    run_dir: Path
    command: list[str]
    arm: str | None = None


def finished_step(run_dir: Path) -> int | None:
    """The step in the run folder's ``finished.json`` (a finished run restored without its checkpoints and final
    model: :mod:`benchmarks.study.restore_runs`), or None."""
    try:
        return int(json.loads((run_dir / FINISHED).read_text())["num_timesteps"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def run_folders(runs_dir: Path) -> list[Path]:
    """The run folders of a study's runs dir (those with a ``config.yml``), by name; a FileNotFoundError that
    names the fix when ``runs_dir`` is no folder."""
    if not runs_dir.is_dir():
        raise FileNotFoundError(f"--runs-dir {runs_dir} is not a folder: pass the study's --runs-dir")
    return sorted(p for p in runs_dir.iterdir() if (p / "config.yml").is_file())


def steps_done(run_dir: Path) -> int:
    """The step of the run's newest complete checkpoint, else of its ``finished.json`` (0 when neither is there or
    readable)."""
    try:
        step = Run(run_dir).latest_step()
    except (OSError, ValueError, KeyError):
        step = None
    return int(step if step is not None else finished_step(run_dir) or 0)


def run_finished(run_dir: Path, steps: int) -> bool:
    """Whether a run reached ``steps``: its final model and a checkpoint there or later, or a ``finished.json``."""
    if (finished_step(run_dir) or 0) >= steps:
        return True
    return Run(run_dir).final_model.is_file() and steps_done(run_dir) >= steps


def _now() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


def failed_exit(code: int | None, stopped_by: str | None) -> bool:
    """Whether a run's exit code is a failure: not 0, not a stop by SIGINT/SIGTERM, not our own SIGKILL."""
    if code is None:
        return False
    return not (code == 0 or code in STOPPED_CODES or (stopped_by is not None and code == -signal.SIGKILL))


#: The commit of an invocation recorded before the ledger carried one.
UNKNOWN_COMMIT = "unknown"


def run_commits(entry: dict[str, Any]) -> list[str]:
    """The distinct commits (in order) of the code that trained a run: its ledger entry's invocations' (those
    recorded before invocations carried a commit count as ``"unknown"``)."""
    commits: list[str] = []
    for invocation in entry.get("invocations", []):
        commit = invocation.get("commit") or UNKNOWN_COMMIT
        if commit not in commits:
            commits.append(commit)
    return commits


def read_ledger(runs_dir: Path) -> dict[str, Any]:
    """``RUNS_DIR/ledger.json``: the study's sessions and every run's subprocess invocations (empty if none)."""
    path = Path(runs_dir) / LEDGER
    if path.is_file():
        try:
            ledger = json.loads(path.read_text())
            if isinstance(ledger, dict):
                ledger.setdefault("sessions", [])
                ledger.setdefault("runs", {})
                return ledger
        except ValueError:
            pass
    return {"format": "sample-efficiency-ledger-1", "sessions": [], "runs": {}}


def _log_tail(path: Path, offset: int, lines: int = TAIL_LINES) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            text = f.read().decode(errors="replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


def _libc() -> Any:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc if hasattr(libc, "prctl") else None
    except OSError:
        return None


# ------------------------------------------------------------------------------------------ the study


class StudyLocked(RuntimeError):
    """Another study holds the runs dir's lock."""


class StudyLock:
    """An exclusive ``flock`` on ``RUNS_DIR/.study.lock``: two studies in one runs dir would overwrite each
    other's ledger. Non-blocking (:class:`StudyLocked` if held); the file says who holds it (pid, command).
    Released on exit, or when the process and the training runs it started (they inherit it) are gone."""

    def __init__(self, runs_dir: Path, command: str) -> None:
        self.runs_dir, self.command = Path(runs_dir), command
        self.path = self.runs_dir / LOCK
        self.fd: int | None = None

    def acquire(self) -> StudyLock:
        """Take the lock and write this process' pid and command into the file; :class:`StudyLocked` if held."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StudyLocked(f"--runs-dir {self.runs_dir} is in use by another study ({self._holder()}; lock "
                              f"{self.path}): wait for it, stop it, or use another --runs-dir") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n{self.command}\n".encode())
        self.fd = fd
        return self

    def _holder(self) -> str:
        try:
            pid_line, _, command = self.path.read_text().partition("\n")
            pid = int(pid_line)
        except (OSError, ValueError):
            return "pid unknown"
        try:
            os.kill(pid, 0)
            gone = ""
        except ProcessLookupError:
            gone = ", no longer running: the training runs it started hold the lock until they stop"
        except PermissionError:
            gone = ""
        return f"pid {pid}{gone}" + (f": {command.strip()}" if command.strip() else "")

    def release(self) -> None:
        """Close the file, which releases the lock (the file stays)."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def __enter__(self) -> StudyLock:
        return self if self.fd is not None else self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


@dataclass(eq=False)
class _Run:
    """One training subprocess: what its ledger record needs, and how far its stop has gone."""

    planned: PlannedRun
    log: Path
    offset: int
    shown: str
    steps_before: int
    started: str
    start: float
    out: IO[bytes]
    process: subprocess.Popen[bytes]
    stopped_by: str | None = None
    signalled_at: float | None = None
    killed: bool = False


class Study:
    """Trains the plan's unfinished runs, up to ``workers`` subprocesses at a time, stopping at ``time_limit``
    minutes, Ctrl-C or SIGTERM.

    :param plan: the runs, in the order they start.
    :param runs_dir: where the ledger and the logs go (the runs' folders are their own ``run_dir``).
    :param steps: agent steps of a finished run (one with its final model and a checkpoint at ``steps``).
    :param workers: runs training at the same time.
    :param threads: ``OMP_NUM_THREADS`` of each run.
    :param time_limit: minutes after which the running runs are stopped and no new one starts (None: no limit).
    :param min_left: with ``time_limit``, no run starts with fewer minutes than this left, except in the first
        fill of the worker slots: a run started late spends its last minutes on prefill and the MAE warm-up and
        stops with no checkpoint, so the work is lost; the next invocation starts it instead.
    :param command: this study's command line, for the ledger and the lock.
    :param machine: :func:`benchmarks.common.machine_info` of this machine, for the ledger.
    :param report: called with the ledger after every run that ends (``final=False``) and by :meth:`write`.
    :param lock: the held :class:`StudyLock` of ``runs_dir``, which the runs inherit.
    """

    def __init__(self, plan: list[PlannedRun], runs_dir: Path, steps: int, workers: int, threads: int,
                 time_limit: float | None, command: str, machine: dict[str, Any],
                 report: Callable[[dict[str, Any], bool], dict[str, Any]],
                 lock: StudyLock | None = None, min_left: float = 0.0) -> None:
        self.plan, self.runs_dir, self.steps = plan, Path(runs_dir), steps
        self.workers, self.threads, self.command, self.report = workers, threads, command, report
        self.ledger = read_ledger(self.runs_dir)
        self.started = time.monotonic()
        self.deadline = None if time_limit is None else self.started + 60.0 * time_limit
        self.min_left_s = 60.0 * min_left
        self.filled = False  # the first fill of the worker slots is done: min_left holds from then on
        self.held_back: str | None = None  # the run min_left kept from starting
        self.stop_reason: str | None = None
        self.signal_code = 0
        self.signals = 0
        self.running: list[_Run] = []
        self.failed_now = 0
        self.lock = lock
        self.session: dict[str, Any] = {"started": _now(), "command": command, "cpu_model": machine["cpu_model"],
                                        "cpu_count": machine["cpu_count"],
                                        "torch": machine["packages"].get("torch"), "threads": threads,
                                        "workers": workers, "seconds": None, "stopped_by": None,
                                        "runs_started": 0, "commit": git_commit()}
        self._libc = _libc()

    def _on_signal(self, signum: int, frame: Any) -> None:
        """Ctrl-C / SIGTERM: note it; :meth:`_stop_running` forwards the first to the runs, kills them on a
        second."""
        self.signals += 1
        if self.signals == 1:
            self.stop_reason = signal.Signals(signum).name
            self.signal_code = 130 if signum == signal.SIGINT else 143

    def _child_setup(self) -> None:
        os.setpgrp()  # Ctrl-C in the terminal reaches this script only, which forwards it once
        if self._libc is not None:
            self._libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)  # the run stops (resumable) if this script dies

    def _time_up(self) -> bool:
        return self.deadline is not None and time.monotonic() >= self.deadline

    def run(self) -> None:
        """Train every unfinished run of the plan, in plan order, up to ``workers`` at a time, reporting after
        each; on a stop start no new run and stop the running ones."""
        handlers = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            with StealMeter() as steal:
                todo = iter(self.plan)
                while True:
                    for run in [r for r in self.running if r.process.poll() is not None]:
                        self._finish(run)
                        self.write(final=False)
                    if self.stop_reason is None and self._time_up():
                        self.stop_reason = "time limit"
                    if self.stop_reason is None:
                        self._fill(todo)
                    else:
                        self._stop_running()
                    if not self.running:
                        if self.held_back is not None and self.stop_reason is None:
                            self.stop_reason = "time limit"  # the next run would start too late
                        break
                    time.sleep(POLL_S)
            self.session["steal"] = steal.as_dict()
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
            for run in self.running:
                if run.process.poll() is None:
                    run.process.kill()
                    run.process.wait()
                run.out.close()

    def _fill(self, todo: Iterator[PlannedRun]) -> None:
        """Start the next unfinished runs of the plan while a worker slot is free (none once one was held back)."""
        while len(self.running) < self.workers and self.held_back is None:
            planned = next(todo, None)
            if planned is None:
                break
            if run_finished(planned.run_dir, self.steps):
                continue
            left = None if self.deadline is None else self.deadline - time.monotonic()
            if self.filled and left is not None and left < self.min_left_s:
                self.held_back = planned.run_dir.name
                print(f"[{_now()}] {self.held_back}: not started, {left / 60:.1f} min of the time limit left "
                      f"(--min-left {self.min_left_s / 60:g}); the next invocation starts it", flush=True)
                break
            self.running.append(self._start(planned))
        self.filled = True

    def _start(self, planned: PlannedRun) -> _Run:
        run_dir, cmd = planned.run_dir, planned.command
        name = run_dir.name
        log = self.runs_dir / LOGS / f"{name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
        env = {**os.environ, "OMP_NUM_THREADS": str(self.threads), "PYTHONPATH": path}
        shown = f"OMP_NUM_THREADS={self.threads} python {shlex.join(cmd[1:])}"
        before, started = steps_done(run_dir), _now()
        offset = log.stat().st_size if log.is_file() else 0
        print(f"[{_now()}] {name}: from step {before} to {self.steps} (log {log})", flush=True)
        # the runs inherit the lock: if this script dies, no other study starts in the runs dir before they stop
        inherit = () if self.lock is None or self.lock.fd is None else (self.lock.fd,)
        start = time.monotonic()
        out = open(log, "ab")  # closed in _finish, or in run's finally
        try:
            out.write(f"\n=== {_now()} {shown}\n".encode())
            out.flush()
            process = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       preexec_fn=self._child_setup, pass_fds=inherit)
        except BaseException:
            out.close()
            raise
        self.session["runs_started"] += 1
        return _Run(planned, log, offset, shown, before, started, start, out, process)

    def _finish(self, run: _Run) -> None:
        """Record an ended run's invocation in the ledger."""
        self.running.remove(run)
        run.out.close()
        code = run.process.returncode
        wall = time.monotonic() - run.start
        planned, stopped_by = run.planned, run.stopped_by
        name, done = planned.run_dir.name, steps_done(planned.run_dir)
        failed = failed_exit(code, stopped_by)
        record = {"started": run.started, "command": run.shown, "commit": self.session["commit"],
                  "wall_seconds": round(wall, 1), "exit_code": code,
                  "stopped_by": stopped_by, "steps_before": run.steps_before, "steps_after": done,
                  "error_tail": _log_tail(run.log, run.offset) if failed else None}
        labels = {"task": planned.task, "variant": planned.variant, "seed": planned.seed}
        if planned.arm is not None and planned.arm != planned.variant:
            labels["arm"] = planned.arm  # only then: a study of variants keeps the ledger entries it always had
        entry = self.ledger["runs"].setdefault(name, labels)
        entry.setdefault("invocations", [])
        entry["invocations"].append(record)
        status = "failed" if failed else "stopped" if stopped_by else "done"
        print(f"[{_now()}] {name}: {status} (exit {code}) at step {record['steps_after']}, {wall:.0f} s", flush=True)
        if failed:
            self.failed_now += 1
            print(record["error_tail"], file=sys.stderr, flush=True)
        self._save_ledger()

    def _stop_running(self) -> None:
        """Forward the stop to every running run once (SIGINT for SIGINT, SIGTERM otherwise); SIGKILL on a second
        signal to this script or ``STOP_GRACE_S`` after."""
        now = time.monotonic()
        for run in self.running:
            if run.signalled_at is None:
                run.process.send_signal(signal.SIGINT if self.stop_reason == "SIGINT" else signal.SIGTERM)
                run.signalled_at, run.stopped_by = now, self.stop_reason
            elif not run.killed and (self.signals > 1 or now - run.signalled_at > STOP_GRACE_S):
                run.process.kill()
                run.killed = True

    def _save_ledger(self) -> None:
        self.session["seconds"] = round(time.monotonic() - self.started, 1)
        self.session["stopped_by"] = self.stop_reason
        sessions = self.ledger["sessions"]
        if not sessions or sessions[-1] is not self.session:
            sessions.append(self.session)
        write_json(self.runs_dir / LEDGER, self.ledger)

    def write(self, final: bool) -> dict[str, Any]:
        """Save the ledger, then report it (the study's JSON and PNG)."""
        self._save_ledger()
        return self.report(self.ledger, final)


