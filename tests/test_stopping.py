"""How commands stop (vmbrl3_sb3.common.stopping, through the CLI): a SIGTERM at start-up, a swallowed one, one held
while torch imports."""

import pytest


def test_a_sigterm_during_start_up_imports_exits_143(capsys):
    """A SIGTERM whose handler fires inside a class body's ``__set_name__`` (torch's compiler imports at start-up)
    reaches ``_run`` wrapped in a RuntimeError: it still ends as a stop (143), not as a failure."""
    import argparse

    from vmbrl3_sb3.app.cli import Terminated, _run

    class Field:
        def __set_name__(self, owner, name):
            raise Terminated  # what cli._on_sigterm raises, at this moment

    def start_up(args):
        type("VecISA", (), {"field": Field()})

    with pytest.raises(RuntimeError) as wrapped:
        start_up(None)
    assert isinstance(wrapped.value.__cause__, Terminated)
    assert _run(argparse.Namespace(func=start_up, debug=False)) == 143
    assert "terminated (SIGTERM)" in capsys.readouterr().err

    def broken(args):
        raise RuntimeError("a real failure")

    with pytest.raises(RuntimeError, match="a real failure"):
        _run(argparse.Namespace(func=broken, debug=False))


def test_a_swallowed_sigterm_still_stops_at_the_next_checkpoint():
    """A SIGTERM whose exception some library swallowed during start-up (a bare ``except`` while importing) is not
    lost: the training's StopRequest starts out requested, so the run checkpoints and stops at its next episode end."""
    import signal

    from vmbrl3_sb3.common.stopping import StopRequest, Terminated, stop_now

    try:
        stop_now(signal.SIGTERM, None)
    except BaseException as err:  # what the swallowing library does
        assert isinstance(err, Terminated)
    with StopRequest(lambda name: name) as request:
        assert request.requested and request.signum == signal.SIGTERM
        with pytest.raises(Terminated):
            request.stop()
    with StopRequest(lambda name: name) as later:  # taken over once: the next request starts clean
        assert not later.requested


def test_a_stop_during_start_up_imports_is_held_until_they_end():
    """``signals_held`` (around the commands' torch imports, where a raising handler inside torch's C++ start-up
    aborts the process with SIGABRT): a SIGTERM sent inside the block is handled right after it, not in it."""
    import os
    import signal

    from vmbrl3_sb3.common import stopping

    previous = signal.signal(signal.SIGTERM, stopping.stop_now)
    steps = 0
    try:
        with pytest.raises(stopping.Terminated):
            with stopping.signals_held():
                os.kill(os.getpid(), signal.SIGTERM)
                while steps < 10_000:  # bytecode boundaries, where an unheld handler would have run
                    steps += 1
        assert steps == 10_000
        assert signal.getsignal(signal.SIGTERM) is stopping.stop_now  # the handler is as it was
    finally:
        signal.signal(signal.SIGTERM, previous)
        stopping._RECEIVED.clear()  # the stop was handled here: later requests of this process start clean
