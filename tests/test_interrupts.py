"""A signal during lock-step driving stops every run between two rounds, never inside a call."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Generator

import pytest

from mpmlctl.interrupts import Interrupted, signals_interrupt
from mpmlctl.lockstep import Call, drive


class Extension:
    """A call into compiled code that swallows any exception raised while it runs (as CasADi's
    ``DM.__array__`` and NumPy's protocol lookups can), and sends itself signals on chosen calls."""

    def __init__(self, signals_on: dict[int, list[signal.Signals]]) -> None:
        self.signals_on = signals_on
        self.calls = 0
        self.swallowed: list[BaseException] = []

    def compute(self) -> int:
        self.calls += 1
        try:  # the handlers run in here, inside the call
            for signum in self.signals_on.get(self.calls, []):
                os.kill(os.getpid(), signum)
            time.sleep(0.02)
        except BaseException as exc:
            self.swallowed.append(exc)
        return self.calls


def run(target: Extension, calls: int) -> Generator[Call, int, int]:
    total = 0
    for _ in range(calls):
        total += yield Call(target, "compute", ())
    return total


def test_a_signal_inside_a_call_stops_every_run_after_that_round() -> None:
    first, second = Extension({3: [signal.SIGTERM]}), Extension({})
    with signals_interrupt(), pytest.raises(Interrupted) as stopped:
        drive([run(first, 10), run(second, 10)])
    assert stopped.value.signum == signal.SIGTERM
    assert first.swallowed == [] and second.swallowed == []
    assert (first.calls, second.calls) == (3, 3)  # the round finished, the next one never began


def test_a_second_signal_raises_at_once_inside_the_call() -> None:
    target = Extension({2: [signal.SIGINT, signal.SIGTERM]})  # two kinds: the kernel merges a repeated one
    with signals_interrupt(), pytest.raises(Interrupted) as stopped:
        drive([run(target, 10)])
    assert [type(exc) for exc in target.swallowed] == [Interrupted] and target.calls == 2
    assert stopped.value.signum == signal.SIGINT  # and once swallowed, the safe point still stops


def test_a_signal_in_the_last_round_is_raised_when_the_runs_end() -> None:
    target = Extension({4: [signal.SIGINT]})
    with signals_interrupt(), pytest.raises(Interrupted):
        drive([run(target, 4)])
    assert target.swallowed == [] and target.calls == 4


def test_a_signal_noted_in_one_command_does_not_reach_the_next() -> None:
    def exits(target: Extension) -> Generator[Call, int, int]:
        yield Call(target, "compute", ())
        raise SystemExit(2)  # leaves drive with the signal still noted

    with signals_interrupt(), pytest.raises(SystemExit):
        drive([exits(Extension({1: [signal.SIGINT]}))])
    with signals_interrupt():
        assert drive([run(Extension({}), 3)]) == [6]
