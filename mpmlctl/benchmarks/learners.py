"""Learner micro-benchmark: one act() + update() pair, the learner's share of a training step.

``learner.update_us`` is the mean over a block of 500 pairs (median over blocks); ``learner.step_us``
times every pair alone and reports the median pair, which a busy machine disturbs less.
"""

from __future__ import annotations

import itertools
import time
from typing import Any

import numpy as np

from mpmlctl.bench import BenchContext, Figure, benchmark
from mpmlctl.contracts import FloatArray, Observation, Transition
from mpmlctl.leo import params
from mpmlctl.registry import load_plugin

PAIRS_PER_CALL = 500
PREFILLED_TILES = 100_000
TIMED_STEPS = 20_000


def _trajectory(rng: np.random.Generator, steps: int, start: int) -> list[Observation]:
    """A squat-like path through state space with small noise (revisits tiles as a run does)."""
    dt = params.CONTROL_PERIOD
    k = np.arange(start, start + steps)[:, None]
    phase = 0.02 * k + np.arange(4)
    q = params.STANDING + 0.3 * np.sin(phase) + 0.02 * rng.standard_normal((steps, 4))
    qdot = 2.0 * np.cos(phase) + 0.2 * rng.standard_normal((steps, 4))
    return [
        Observation(q=q[i], qdot=qdot[i], temperature=params.AMBIENT_TEMPERATURE, time=dt * i) for i in range(steps)
    ]


@benchmark("learner.mpml")
def bench_mpml(ctx: BenchContext) -> list[Figure]:
    cls: Any = load_plugin("learners", "mpml")
    learner = cls(cls.Config())
    rng = np.random.default_rng(0)
    zero = np.zeros(4)
    # Touch ~10^5 tiles first: updates at scattered states (16 new tiles each).
    scatter = params.STANDING + rng.uniform(-1.5, 1.5, (PREFILLED_TILES // 16, 4))
    for q in scatter:
        obs = Observation(q=q, qdot=rng.uniform(-10, 10, 4), temperature=params.AMBIENT_TEMPERATURE, time=0.0)
        learner.update(Transition(obs, params.H_LOW, zero, zero, obs, params.H_LOW, zero, 0.1, 0.01, False))
    repeats = ctx.repeats(40)
    path = _trajectory(rng, PAIRS_PER_CALL * (repeats + 1) + 1, 0)
    state = {"k": 0, "action": learner.act(path[0], params.H_LOW, zero, rng)}

    def pairs() -> None:
        k, action = state["k"], state["action"]
        for _ in range(PAIRS_PER_CALL):
            obs, nxt = path[k], path[k + 1]
            next_action = learner.act(nxt, params.H_LOW, zero, rng)
            mismatch = float(np.linalg.norm(action - 1.0)) * 1e-3
            learner.update(Transition(obs, params.H_LOW, action, zero, nxt, params.H_LOW, next_action, 0.1,
                                      mismatch, False))  # fmt: skip
            k, action = k + 1, next_action
        state["k"], state["action"] = k, action

    seconds = ctx.repeat(pairs, repeats=repeats)
    per_pair_us = tuple(1e6 * s / PAIRS_PER_CALL for s in seconds)
    step_us = _timed_steps(learner, rng, _trajectory(rng, ctx.repeats(TIMED_STEPS) + 1, state["k"]), state["action"])
    touched = float(learner.core.touched)
    return [
        Figure("learner.update_us", float(np.median(per_pair_us)), "us", per_pair_us),
        Figure("learner.step_us", float(np.median(step_us)), "us", count=len(step_us)),
        Figure("learner.touched_tiles", touched, "tiles"),
    ]


def _timed_steps(learner: Any, rng: np.random.Generator, path: list[Observation], action: FloatArray) -> list[float]:
    """Microseconds of each act() at s' plus update() of (s, a, s', a') as the loop calls them (not the Transition)."""
    zero = np.zeros(4)
    clock = time.perf_counter
    samples = []
    for obs, nxt in itertools.pairwise(path):
        mismatch = float(np.linalg.norm(action - 1.0)) * 1e-3
        start = clock()
        next_action = learner.act(nxt, params.H_LOW, zero, rng)
        acted = clock()
        transition = Transition(obs, params.H_LOW, action, zero, nxt, params.H_LOW, next_action, 0.1, mismatch, False)
        built = clock()
        learner.update(transition)
        samples.append(1e6 * (clock() - built + acted - start))
        action = next_action
    return samples
