"""Learner micro-benchmark: one act() + update() pair, the learner's share of a training step."""

from __future__ import annotations

from typing import Any

import numpy as np

from mpmlctl.bench import BenchContext, Figure, benchmark
from mpmlctl.contracts import Observation, Transition
from mpmlctl.leo import params
from mpmlctl.registry import load_plugin

PAIRS_PER_CALL = 500
PREFILLED_TILES = 100_000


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
    touched = float(learner.core.touched)
    return [
        Figure("learner.update_us", float(np.median(per_pair_us)), "us", per_pair_us),
        Figure("learner.touched_tiles", touched, "tiles"),
    ]
