"""The DPG core's per-step arithmetic as compiled loops (numba), one call per read or update.

Each kernel does exactly the floating-point operations of the numpy expressions it replaced, in the
same order (sums of rows accumulate row by row, dot products left to right, scalars multiplied before
they scale a vector), so a run's weights, traces and files are bit-identical to the numpy core's
(tested against a plain-numpy reference, ``tests/.../test_kernels.py``). What the kernels save is
the per-call cost of some forty small numpy operations per step.

Compiled on first use and cached on disk next to this module (numba's ``cache=True``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba  # type: ignore[import-untyped, unused-ignore]
import numpy as np

from mpmlctl.contracts import FloatArray
from mpmlctl_plugins.learners.tiles import COORD_LIMIT

F = TypeVar("F", bound=Callable[..., Any])


def _compiled(fn: F) -> F:
    return cast(F, numba.njit(cache=True, nogil=True)(fn))


@_compiled
def tile_names(x: FloatArray, inverse: FloatArray, offsets: FloatArray, multipliers: Any, key_mask: Any) -> Any:
    """(coords, keys, ok): ``TileCoding.coordinates(x)`` and ``TileCoding.keys`` of them in one call.

    ``ok`` is false when an input is not finite or out of range (the coordinates are then incomplete:
    let ``TileCoding.coordinates`` raise its error).
    """
    tilings, dims = offsets.shape
    coords = np.empty((tilings, dims + 1), dtype=np.int64)
    keys = np.empty(tilings, dtype=np.uint64)
    for j in range(tilings):
        key = np.uint64(0)
        for i in range(dims):
            value = np.floor(x[i] * inverse[i] + offsets[j, i])
            if not abs(value) < COORD_LIMIT:  # also NaN
                return coords, keys, False
            coords[j, i] = np.int64(value)
            key += np.uint64(coords[j, i]) * multipliers[i]  # wraps modulo 2^64, as the uint64 matmul
        coords[j, dims] = j
        keys[j] = (key + np.uint64(j) * multipliers[dims]) & key_mask
    return coords, keys, True


@_compiled
def mean_of_rows(weights: FloatArray, slots: Any) -> FloatArray:
    """The mean over the rows ``slots`` of ``weights``, per column (rows added in order, then / len)."""
    width = weights.shape[1]
    out: FloatArray = weights[slots[0]].copy()
    for row in range(1, slots.size):
        s = slots[row]
        for j in range(width):
            out[j] += weights[s, j]
    n = slots.size
    for j in range(width):
        out[j] = out[j] / n
    return out


@_compiled
def _clip(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)


@_compiled
def _advantage(out: FloatArray, action: FloatArray, actions: int, limit: float) -> float:
    """V + q^T (a - mu) of the outputs ``out`` = [V | q | mu] for action ``a``."""
    dot = 0.0
    for i in range(actions):
        dot += out[1 + i] * (action[i] - _clip(out[1 + actions + i], limit))
    return float(out[0] + dot)


@_compiled
def copdac_step(
    weights: FloatArray,
    trace: FloatArray,
    active: Any,
    n_active: int,
    slots: Any,
    there: FloatArray,
    action: FloatArray,
    reward: float,
    next_action: FloatArray,
    terminal: bool,
    rates: FloatArray,
    limit: float,
) -> tuple[float, int]:
    """One COPDAC-Q step in place; returns (TD error, traces now active). Changes nothing if the TD
    error is not finite.

    ``there`` are the outputs at s' (read before this step), ``rates`` = (alpha, beta_a, beta_v,
    gamma, gamma lambda, trace cutoff); ``active[:n_active]`` are the traced slots, in the order
    they were traced (the order a snapshot stores).
    """
    alpha, beta_a, beta_v, gamma, fade, cutoff = rates[0], rates[1], rates[2], rates[3], rates[4], rates[5]
    actions = action.size
    here = mean_of_rows(weights, slots)
    delta = reward - _advantage(here, action, actions, limit)
    if not terminal:
        delta += gamma * _advantage(there, next_action, actions, limit)
    if not np.isfinite(delta):
        return delta, n_active
    # Advantage and actor: every active weight by the full step; actor weights within the action limit.
    step_q = np.empty(actions)
    step_mu = np.empty(actions)
    for i in range(actions):
        step_q[i] = (alpha * delta) * (action[i] - _clip(here[1 + actions + i], limit))
        step_mu[i] = beta_a * here[1 + i]
    for s in slots:
        for i in range(actions):
            weights[s, 1 + i] += step_q[i]
            weights[s, 1 + actions + i] = _clip(weights[s, 1 + actions + i] + step_mu[i], limit)
    # Replacing traces: decay the traced ones, drop the faded, then trace the active tiles anew.
    kept = 0
    for k in range(n_active):
        s = active[k]
        trace[s] = trace[s] * fade
        if trace[s] < cutoff:
            trace[s] = 0.0
        else:
            active[kept] = s
            kept += 1
    for s in slots:
        if trace[s] == 0.0:
            active[kept] = s
            kept += 1
        trace[s] = 1.0
    step_v = beta_v * delta
    for k in range(kept):
        s = active[k]
        weights[s, 0] += step_v * trace[s]
    return delta, kept
