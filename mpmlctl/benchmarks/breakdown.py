"""Where a control step's time goes: microseconds per step in each part of one training run.

Each part is timed by wrapping the call that does it; "bookkeeping" is what remains of the whole step
(the episode loop, transitions, metrics, checkpoints). Timing adds about a microsecond per wrapped call.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from mpmlctl import lockstep
from mpmlctl.bench import BenchContext, Figure, benchmark
from mpmlctl.lockstep import Call, run_alone
from mpmlctl.profiles import load_profile
from mpmlctl.runs import RunFolder
from mpmlctl.training import Trainer, build_loop

PROFILES = ("coulomb-mpml", "sim-mpml")
CALL_PARTS = {"plant": "plant", "controller": "nominal controller", "learner": "learner act"}
"""The parts the lock-step driver calls, by the kind of plugin called."""


class Stopwatch:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def timed(self, part: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any) -> Any:
            start = time.perf_counter()
            try:
                return fn(*args)
            finally:
                self.seconds[part] = self.seconds.get(part, 0.0) + time.perf_counter() - start

        return call


@contextmanager
def _timed_driver(watch: Stopwatch) -> Iterator[None]:
    """Time the driver's calls (plant steps, nominal and learner actions) by the kind of plugin they call."""
    real = lockstep._execute

    def execute(calls: Sequence[Call]) -> list[Any]:
        kind = getattr(calls[0].guard, "kind", calls[0].method)
        return watch.timed(CALL_PARTS.get(kind, kind), real)(calls)  # type: ignore[no-any-return]

    lockstep._execute = execute
    try:
        yield
    finally:
        lockstep._execute = real


def breakdown(name: str, episodes: int) -> dict[str, float]:
    """Microseconds per control step of each part, over ``episodes`` learning episodes of profile ``name``."""
    profile = load_profile(name)
    loop = build_loop(profile)
    watch = Stopwatch()
    with tempfile.TemporaryDirectory() as tmp:
        run = RunFolder.create(Path(tmp) / "run", profile.to_toml(), {"profile": name, "seed": 0})
        trainer = Trainer(profile, loop, run, seed=0, total_steps=10**9)
        run_alone(trainer.learning_episode())  # warm-up: compiled functions loaded, memory touched
        loop.predict = watch.timed("idealized prediction", loop.predict)
        task_step = loop.task.step
        loop.task.step = watch.timed("task (cost, switches, falls)", task_step)  # type: ignore[method-assign]
        if loop.learner is not None:
            learner = loop.learner
            learner.update = watch.timed("learner update", learner.update)  # type: ignore[method-assign]
        steps = 0
        start = time.perf_counter()
        with _timed_driver(watch):
            for _ in range(episodes):
                steps += run_alone(trainer.learning_episode()).steps
                trainer.save(trainer.checkpoint())
        total = time.perf_counter() - start
    loop.plant.close()
    parts = {part: 1e6 * seconds / steps for part, seconds in watch.seconds.items()}
    parts["bookkeeping"] = 1e6 * total / steps - sum(parts.values())
    parts["total"] = 1e6 * total / steps
    return parts


@benchmark("breakdown")
def bench_breakdown(ctx: BenchContext) -> list[Figure]:
    """Microseconds per control step in each part of a training run (one run, one process)."""
    figures = []
    for name in PROFILES:
        for part, us in breakdown(name, 2 if ctx.quick else 10).items():
            figures.append(Figure(f"breakdown.{name}.{part}", us, "us/step", (us,)))
    return figures
