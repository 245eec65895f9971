"""Lock-step execution: many independent runs step together in one process.

An episode (``mpmlctl.episode``) is a generator. Wherever it needs a plant step, a nominal action or a
learner's action it yields a ``Call`` and receives the result. ``drive`` advances a list of such
generators in lock step: each round it gathers their pending calls, groups them by the target's class
and method, and makes one call per group, to the class's batch method where the plugin offers one
(``step_batch``, ``act_batch``; see ``mpmlctl.contracts``), else one call per target. A single run is a
batch of one. Anything else a run yields is a report for a driver that steps it by hand (the
Gymnasium environment, ``mpmlctl.gym``); ``drive`` resumes the run at once.

Each run keeps its own components and random generator, so the order in which runs are served within
a round cannot change a run's result.
"""

from __future__ import annotations

from collections.abc import Generator, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any, TypeVar

from mpmlctl import interrupts

T = TypeVar("T")
_UNGUARDED: AbstractContextManager[None] = nullcontext()


@dataclass(frozen=True, slots=True)
class Call:
    """``target.method(*args)``, to be made by the driver inside ``guard`` (which names the plugin on errors)."""

    target: Any
    method: str
    args: tuple[Any, ...]
    guard: AbstractContextManager[None] = _UNGUARDED


Steps = Generator[Any, Any, T]
"""A computation that yields the calls it needs (and reports, which ``drive`` passes over) and returns its result."""


@dataclass(frozen=True, slots=True)
class _Raised:
    """The error of one call of a group made one target at a time: it belongs to that call's run only."""

    error: Exception


def _execute(calls: Sequence[Call]) -> list[Any]:
    """Make calls of one class and method: one batch call if the class offers it (its error is every
    call's), else one call per target (each error, as ``_Raised``, its own call's)."""
    first = calls[0]
    batch = getattr(type(first.target), f"{first.method}_batch", None)
    if batch is not None:
        with first.guard:
            columns = list(zip(*(c.args for c in calls), strict=True))
            return list(batch([c.target for c in calls], *columns))
    results: list[Any] = []
    for c in calls:
        try:
            with c.guard:
                results.append(getattr(c.target, c.method)(*c.args))
        except Exception as exc:
            results.append(_Raised(exc))
    return results


def make_call(call: Call) -> Any:
    """Make one call exactly as ``drive`` makes it (a batch of one where the class has a batch method)."""
    (value,) = _execute([call])
    if isinstance(value, _Raised):
        raise value.error
    return value


def drive(runs: Sequence[Steps[T]]) -> list[T | Exception]:
    """Advance every run to its end; a run that raises an ``Exception`` is dropped with it as its result.

    A ``BaseException`` that is not an ``Exception`` (KeyboardInterrupt, SystemExit) stops every run and
    propagates; a signal is raised between two rounds (``mpmlctl.interrupts.deferred``). An error raised
    by a batch call is thrown into each run of that batch; an error of a call made on its own, into its
    run only.
    """
    results: list[T | Exception | None] = [None] * len(runs)
    pending: dict[int, Call] = {}

    def advance(i: int, value: Any = None, error: Exception | None = None) -> None:
        try:
            item = runs[i].throw(error) if error is not None else runs[i].send(value)
            while not isinstance(item, Call):  # a report, for a driver stepping the run by hand
                item = runs[i].send(None)
            pending[i] = item
        except StopIteration as stop:
            pending.pop(i, None)
            results[i] = stop.value
        except Exception as exc:
            pending.pop(i, None)
            results[i] = exc

    with interrupts.deferred():
        for i in range(len(runs)):
            advance(i)
        while pending:
            interrupts.raise_pending()
            groups: dict[tuple[type, str], list[int]] = {}
            for i, call in pending.items():
                groups.setdefault((type(call.target), call.method), []).append(i)
            for members in groups.values():
                try:
                    values = _execute([pending[i] for i in members])
                except Exception as exc:
                    for i in members:
                        advance(i, error=exc)
                    continue
                for i, value in zip(members, values, strict=True):
                    if isinstance(value, _Raised):
                        advance(i, error=value.error)
                    else:
                        advance(i, value)
    return results  # type: ignore[return-value]


def run_alone(steps: Steps[T]) -> T:
    """Drive one run; its error is raised here."""
    (result,) = drive([steps])
    if isinstance(result, Exception):
        raise result
    return result
