"""The compiled COPDAC-Q step against the numpy expressions it replaced: equal bit for bit."""

from __future__ import annotations

import numpy as np
from mpmlctl_plugins.learners.dpg_core import DpgCoreConfig
from mpmlctl_plugins.learners.kernels import copdac_step, mean_of_rows

LIMIT = 10.7745
ACTIONS = 4


def numpy_mean(weights: np.ndarray, slots: np.ndarray) -> np.ndarray:
    total: np.ndarray = np.add.reduce(weights.take(slots, axis=0), axis=0)
    return total / len(slots)


def numpy_step(
    cfg: DpgCoreConfig, weights: np.ndarray, trace: np.ndarray, active: np.ndarray, slots: np.ndarray,
    a: np.ndarray, r: float, there: np.ndarray, a_next: np.ndarray, terminal: bool,
) -> tuple[float, np.ndarray]:  # fmt: skip
    """The numpy core's update of 2026-12-21 (dpg_core.py at d49f36f), for the finite case."""

    def clip(v: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(v, -LIMIT), LIMIT)

    q_, mu_ = slice(1, 1 + ACTIONS), slice(1 + ACTIONS, 1 + 2 * ACTIONS)
    here = numpy_mean(weights, slots)
    q = here[q_]
    deviation = a - clip(here[mu_])
    delta = r - (here[0] + float(q @ deviation))
    if not terminal:
        delta += cfg.gamma * (there[0] + float(there[q_] @ (a_next - clip(there[mu_]))))
    block = weights[slots, 1:]
    block[:, :ACTIONS] += (cfg.alpha * delta) * deviation
    actor = block[:, ACTIONS:]
    actor += cfg.beta_a * q
    np.minimum(np.maximum(actor, -LIMIT, out=actor), LIMIT, out=actor)
    weights[slots, 1:] = block
    if active.size:
        decayed = trace[active] * (cfg.gamma * cfg.trace_decay)
        trace[active] = decayed
        faded = decayed < cfg.trace_cutoff
        if faded.any():
            trace[active[faded]] = 0.0
            active = active[~faded]
    fresh = slots[trace[slots] == 0.0]
    trace[slots] = 1.0
    active = np.concatenate((active, fresh)) if fresh.size else active
    weights[active, 0] += (cfg.beta_v * delta) * trace[active]
    return float(delta), active


def test_a_thousand_steps_leave_weights_traces_and_td_errors_bit_identical() -> None:
    rng = np.random.default_rng(7)
    cfg = DpgCoreConfig(trace_cutoff=0.05)  # traces fade within a few steps: the dropping path runs
    rates = np.array([cfg.alpha, cfg.beta_a, cfg.beta_v, cfg.gamma, cfg.gamma * cfg.trace_decay, cfg.trace_cutoff])
    tiles = 400
    weights = rng.normal(0.0, 3.0, (tiles, 1 + 2 * ACTIONS))
    weights[:, 1 + ACTIONS :] = np.clip(weights[:, 1 + ACTIONS :], -LIMIT, LIMIT)
    weights[0] = 0.0  # the zero row of untouched tiles
    reference_weights, trace, reference_trace = weights.copy(), np.zeros(tiles), np.zeros(tiles)
    traced, n_traced, reference_active = np.zeros(tiles, dtype=np.intp), 0, np.empty(0, dtype=np.intp)
    for k in range(1000):
        slots = rng.choice(np.arange(1, tiles), 16, replace=False).astype(np.intp)
        next_slots = rng.choice(np.arange(1, tiles), 16, replace=False).astype(np.intp)
        a, a_next = rng.normal(0.0, 5.0, ACTIONS), rng.normal(0.0, 5.0, ACTIONS)
        r, terminal = float(rng.normal()), bool(k % 17 == 0)
        there = mean_of_rows(weights, next_slots)
        assert np.array_equal(there, numpy_mean(reference_weights, next_slots))
        delta, n_traced = copdac_step(
            weights, trace, traced, n_traced, slots, there, a, r, a_next, terminal, rates, LIMIT
        )
        expected, reference_active = numpy_step(
            cfg, reference_weights, reference_trace, reference_active, slots, a, r, there, a_next, terminal
        )
        assert delta == expected
        assert np.array_equal(weights, reference_weights) and np.array_equal(trace, reference_trace)
        assert np.array_equal(traced[:n_traced], reference_active)  # the same slots in the same order


def test_a_non_finite_td_error_changes_nothing() -> None:
    rates = np.array([0.01, 0.01, 0.1, 0.97, 0.97 * 0.65, 1e-4])
    weights, trace, traced = np.ones((20, 9)), np.zeros(20), np.zeros(20, dtype=np.intp)
    slots = np.arange(1, 17, dtype=np.intp)
    before = weights.copy()
    delta, n = copdac_step(weights, trace, traced, 0, slots, weights[0], np.zeros(4), np.nan, np.zeros(4), False,
                           rates, LIMIT)  # fmt: skip
    assert np.isnan(delta) and n == 0
    assert np.array_equal(weights, before) and not trace.any()
