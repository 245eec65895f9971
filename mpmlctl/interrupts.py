"""The signals that stop a command, raised where stopping is safe.

While ``signals_interrupt`` is active, SIGINT, SIGTERM and SIGHUP raise ``Interrupted``. A handler that
raises lands on whatever bytecode runs at that moment, and inside a call into an extension (CasADi's
``DM.__array__``, NumPy's protocol lookups) the exception is turned into a SystemError or silently
dropped. So inside ``deferred`` (``mpmlctl.lockstep.drive``) a signal is only noted, and
``raise_pending`` raises it at the next safe point, between two rounds of calls. A second signal while
one is pending raises at once as well: a call that hangs can still be stopped.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

INTERRUPTING = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Ctrl-C, ``kill``/systemd/Ray, and a closed terminal."""


class Interrupted(KeyboardInterrupt):
    """One of INTERRUPTING, raised as a KeyboardInterrupt so that every interrupt path runs unchanged:
    training saves its checkpoint, ``finally: plant.close()`` switches torque off."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def interrupting_signal(exc: KeyboardInterrupt) -> signal.Signals:
    """The signal behind ``exc`` (SIGINT for a plain KeyboardInterrupt)."""
    return signal.Signals(exc.signum) if isinstance(exc, Interrupted) else signal.SIGINT


def interrupt_exit_code(exc: KeyboardInterrupt) -> int:
    """128 + the signal's number, the shell's convention: 130 for SIGINT, 143 for SIGTERM, 129 for SIGHUP."""
    return 128 + interrupting_signal(exc)


class _State:
    deferring = False
    pending: int | None = None


def _interrupt(signum: int, frame: FrameType | None) -> None:
    if _State.deferring and _State.pending is None:
        _State.pending = signum
        return
    raise Interrupted(signum)  # still pending: should the call swallow this one, the next safe point raises


@contextlib.contextmanager
def signals_interrupt() -> Iterator[None]:
    """While active, each of INTERRUPTING that is not ignored raises Interrupted (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {
        signum: signal.signal(signum, _interrupt)
        for signum in INTERRUPTING
        if signal.getsignal(signum) is not signal.SIG_IGN  # nohup: a closed terminal must not stop the run
    }
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        _State.pending = None


def raise_pending() -> None:
    """Raise the signal noted inside ``deferred``, if there is one."""
    signum, _State.pending = _State.pending, None
    if signum is not None:
        raise Interrupted(signum)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """While active, a first signal waits for ``raise_pending``; one still pending at a normal exit is raised."""
    outer = _State.deferring
    _State.deferring = True
    try:
        yield
    finally:
        _State.deferring = outer
    if not outer:
        raise_pending()


@contextlib.contextmanager
def immediate() -> Iterator[None]:
    """Inside ``deferred``, signals raise at once again: for a long call of plain Python that may stop
    anywhere (driving a robot to a pose, waiting for an operator). One noted before is raised on entry."""
    outer = _State.deferring
    _State.deferring = False
    try:
        raise_pending()
        yield
    finally:
        _State.deferring = outer
