"""How a command stops on Ctrl-C (SIGINT) or SIGTERM (a job scheduler's stop, ``kill``).

By default both stop a command where it is: SIGINT raises ``KeyboardInterrupt`` and the CLI's SIGTERM handler
raises :class:`Terminated` (exit codes 130 and 143). While :class:`StopRequest` is active, the *first* signal
only records itself, so that a training loop can go on to a point where it writes an exact checkpoint and then
stop (:meth:`StopRequest.stop`); a second signal stops at once, as without it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType, TracebackType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C: the command stops (``train --resume`` goes on from its newest checkpoint)."""


def interrupt(signum: int) -> KeyboardInterrupt:
    """The exception a stop by ``signum`` raises: :class:`Terminated` for SIGTERM, ``KeyboardInterrupt`` otherwise."""
    return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


_RECEIVED: list[int] = []
"""Signals :func:`stop_now` handled that no :class:`StopRequest` has taken over yet."""


def stop_now(signum: int, frame: FrameType | None) -> None:
    """A handler that stops where the program is (raises :func:`interrupt`) and records the signal: a library that
    swallows the exception (a bare ``except`` while torch imports its compiler at start-up) cannot lose the stop,
    since the next :class:`StopRequest` starts out requested."""
    _RECEIVED.append(signum)
    raise interrupt(signum)


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while the block runs and handle them after it, as the handlers before it would.

    For start-up imports: a Python handler that raises inside torch's C++ initialisers cannot unwind there and
    aborts the process (SIGABRT, a C++ stack dump) instead of stopping it; held, the signal is only recorded and
    is handled at the first Python line after the imports, as any other stop. Outside the main thread (where
    Python handles no signals) it holds nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: came.append(signum)) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if came:
            handler = previous[came[0]]
            if callable(handler):
                handler(came[0], None)  # e.g. stop_now or Python's Ctrl-C handler: raises the stop here
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), came[0])


class StopRequest:
    """Within ``with StopRequest(notice):`` the first SIGINT/SIGTERM sets :attr:`signum` and writes ``notice()`` to
    stderr; a second one raises :func:`interrupt` at once. Outside the main thread it installs nothing (Python
    handles signals there only) and :attr:`signum` stays None.

    :param notice: the line to print on the first signal (say what the loop does now and how to stop at once).
    """

    def __init__(self, notice: Callable[[str], str]) -> None:
        self.notice = notice
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    @property
    def requested(self) -> bool:
        """Whether a first signal came."""
        return self.signum is not None

    def stop(self) -> None:
        """Stop now, as the first signal asked (raises :func:`interrupt`)."""
        assert self.signum is not None, "no stop was requested"
        raise interrupt(self.signum)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is not None:
            raise interrupt(signum)
        self.signum = signum
        # os.write, not print: a handler may run while Python is inside a print to the same stream.
        os.write(2, f"\n{self.notice(signal.Signals(signum).name)}\n".encode())

    def __enter__(self) -> StopRequest:
        if _RECEIVED and self.signum is None:  # a stop came before and was swallowed: honour it at the next point
            self.signum = _RECEIVED[-1]
            _RECEIVED.clear()
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self._handle) for sig in STOP_SIGNALS}
        return self

    def __exit__(self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
        self._previous = {}


__all__ = ["STOP_SIGNALS", "StopRequest", "Terminated", "interrupt", "signals_held", "stop_now"]
