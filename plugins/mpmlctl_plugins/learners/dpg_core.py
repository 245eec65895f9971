"""The learning core shared by the dpg, cal and mpml learners: COPDAC-Q on tile coding.

Deterministic policy gradient with compatible features (Silver et al. 2014), as in the original
implementation (FACTS section 5). Three linear representations over the same tiles, each reading
the MEAN of its active weights (one weight per tiling):

- critic  V(s)   (1 output),
- advantage q(s) (one output per action dimension; the gradient of Q with respect to the action),
- actor   mu(s)  (one output per action dimension, clipped to the action limit).

Q(s, a) = V(s) + q(s)^T (a - mu(s)); TD error
delta = r + gamma [V(s') + q(s')^T (a' - mu(s'))] - [V(s) + q(s)^T (a - mu(s))],
the bracket dropped at a failure; a' is the behaviour's next action, or mu(s') with ``bootstrap =
"greedy"``. Every active weight of s then moves by the full step (not by the step divided by the
number of tilings, so a representation's output at s moves by the full step):
actor theta_i += beta_a q(s) (then clipped to the action limit); advantage w_i += alpha delta (a - mu(s));
critic v_i += beta_v delta e_i with replacing eligibility traces e that decay by gamma lambda per step.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from mpmlctl.contracts import FloatArray, State
from mpmlctl.errors import ActionError, RunError
from mpmlctl_plugins.learners.kernels import copdac_step, mean_of_rows, tile_names
from mpmlctl_plugins.learners.tiles import IntArray, KeyArray, SlotArray, TileCoding, TileMemory

_CORE_STATE = ("tile_widths", "tile_coords", "weights", "trace_slots", "trace_values", "collisions")
_FEATURE_CACHE = 4
"""Inputs whose tile keys are remembered: act() at s' and update() at s, s' reuse them."""


class DpgCoreConfig(BaseModel):
    """Learning rates, discount and traces of the DPG core (defaults: FACTS section 5, paper V.C)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    alpha: float = Field(
        0.01, gt=0, description="Advantage learning rate: active weights move by alpha delta (a - mu), 1/V^2."
    )
    beta_v: float = Field(0.1, gt=0, description="Critic learning rate: traced weights move by beta_v delta e, 1.")
    beta_a: float = Field(
        0.01, gt=0, description="Actor learning rate: active weights move by beta_a q(s), V^2/reward."
    )
    gamma: float = Field(0.97, ge=0, lt=1, description="Discount rate per 0.03 s control step, 1.")
    trace_decay: float = Field(
        0.65, ge=0, le=1, description="Trace decay lambda; traces decay by gamma lambda per step, 1."
    )
    trace_cutoff: float = Field(
        1e-4, gt=0, lt=1, description="Traces below this value (a fresh trace is 1) are dropped, 1."
    )
    tilings: int = Field(16, ge=1, le=256, description="Number of tilings (active tiles per input), count.")
    bootstrap: Literal["behaviour", "greedy"] = Field(
        "behaviour",
        description="The next action a' in the TD target: behaviour, as taken with its noise (the original;"
        " the critic learns the exploring policy's return); greedy, mu(s') (Silver et al. 2014's off-policy"
        " COPDAC-Q; the bracket is V(s')).",
    )


@dataclass(slots=True)
class _Tiles:
    """The active tiles of one input. ``slots`` is kept once every tile has one (slots never move)."""

    keys: KeyArray
    coords: IntArray
    slots: SlotArray | None = None


class DpgCore:
    """COPDAC-Q over a tile coding with hashed memory sized to the tiles a run touches."""

    def __init__(self, config: DpgCoreConfig, coding: TileCoding, actions: int, action_limit: float) -> None:
        self.config = config
        self.coding = coding
        self.actions = actions
        self.action_limit = action_limit
        self.memory = TileMemory(coding.dims + 1, int(coding.key_mask))
        # Columns: [V | q (actions) | mu (actions)]; row 0 is the zero row of untouched tiles.
        self._weights = np.zeros((self.memory.capacity, 1 + 2 * actions))
        self._trace = np.zeros(self.memory.capacity)
        self._traced: SlotArray = np.zeros(self.memory.capacity, dtype=np.intp)
        self._n_traced = 0
        """``_traced[:_n_traced]``: the slots with a live trace, in the order they were traced."""
        self._cache: OrderedDict[bytes, _Tiles] = OrderedDict()
        self._last_read: tuple[bytes, FloatArray] | None = None
        """(input, its outputs) of the last ``policy``, until the weights change: act() at s' reads what
        the next update() reads at s'."""
        self._q = slice(1, 1 + actions)
        self._mu = slice(1 + actions, 1 + 2 * actions)
        self._rates = np.array(
            [config.alpha, config.beta_a, config.beta_v, config.gamma, config.gamma * config.trace_decay,
             config.trace_cutoff]
        )  # fmt: skip

    # --- reading -------------------------------------------------------------------------------

    def _tiles(self, x: FloatArray) -> _Tiles:
        name = x.tobytes()
        hit = self._cache.get(name)
        if hit is None:
            coding = self.coding
            x = np.asarray(x, dtype=np.float64)
            ok = x.shape == (coding.dims,)
            if ok:
                coords, keys, ok = tile_names(x, coding.inverse, coding.offsets, coding.multipliers, coding.key_mask)
            if not ok:  # non-finite, out of range or wrongly shaped: the reference names the error
                try:
                    coding.coordinates(x)
                except ValueError as exc:
                    raise ActionError(f"learner: {exc}") from exc
                raise ActionError(f"learner: expected an input of shape ({coding.dims},), got {x.shape}")
            hit = _Tiles(keys, coords)
            self._cache[name] = hit
            if len(self._cache) > _FEATURE_CACHE:
                self._cache.popitem(last=False)
        return hit

    def _find(self, x: FloatArray) -> SlotArray:
        """Slots of the tiles of ``x``, 0 for untouched ones (read their weights as 0)."""
        tiles = self._tiles(x)
        if tiles.slots is not None:
            return tiles.slots
        slots = self.memory.find(tiles.keys, tiles.coords)
        if slots.all():
            tiles.slots = slots
        return slots

    def _insert(self, x: FloatArray) -> SlotArray:
        """Slots of the tiles of ``x``, allocating the untouched ones."""
        tiles = self._tiles(x)
        if tiles.slots is None:
            tiles.slots = self.memory.insert(tiles.keys, tiles.coords)
        return tiles.slots

    def _read(self, slots: SlotArray) -> FloatArray:
        """Mean of the active weights of every output, shape (1 + 2 actions,)."""
        return mean_of_rows(self._weights, slots)

    def _clip(self, mu: FloatArray) -> FloatArray:
        return np.minimum(np.maximum(mu, -self.action_limit), self.action_limit)

    def _read_at(self, x: FloatArray) -> FloatArray:
        """``_read`` at input ``x``, reusing the last policy read while the weights are unchanged."""
        last = self._last_read
        if last is not None and last[0] == x.tobytes():
            return last[1]
        return self._read(self._find(x))

    def policy(self, x: FloatArray) -> FloatArray:
        """The actor's action mu(x), clipped to the action limit."""
        out = self._read_at(x)
        self._last_read = (x.tobytes(), out)
        return self._clip(out[self._mu])

    def values(self, x: FloatArray) -> tuple[float, FloatArray, FloatArray]:
        """(V(x), q(x), mu(x)): critic, advantage gradient and clipped actor at input ``x``."""
        out = self._read(self._find(x))
        return float(out[0]), out[self._q], self._clip(out[self._mu])

    @property
    def touched(self) -> int:
        """Tiles that hold weights."""
        return self.memory.size - 1

    @property
    def active_traces(self) -> int:
        return self._n_traced

    @property
    def _active(self) -> SlotArray:
        return self._traced[: self._n_traced]

    # --- learning ------------------------------------------------------------------------------

    def clear_traces(self) -> None:
        self._trace[self._active] = 0.0
        self._n_traced = 0

    def update(
        self, x: FloatArray, a: FloatArray, r: float, x_next: FloatArray, a_next: FloatArray, terminal: bool
    ) -> float:
        """One COPDAC-Q step on transition (x, a, r, x_next, a_next); returns the TD error."""
        slots = self._insert(x)
        self._fit_capacity()
        # Everything is read with the weights as they are before this update.
        there = self._read_at(x_next) if not terminal else self._weights[0]
        if self.config.bootstrap == "greedy":
            a_next = self._clip(there[self._mu])  # q(s')^T (a' - mu(s')) = 0: the bracket is V(s')
        self._last_read = None  # the weights change below
        delta, self._n_traced = copdac_step(
            self._weights, self._trace, self._traced, self._n_traced, slots, there, a, r, a_next, terminal,
            self._rates, self.action_limit,
        )  # fmt: skip
        if not math.isfinite(delta):
            raise RunError(
                f"learner: TD error is not finite (reward {r}, action {a.tolist()},"
                f" next action {a_next.tolist()}); the plant or the task produced a non-finite value"
            )
        return float(delta)

    def _fit_capacity(self) -> None:
        capacity = self.memory.capacity
        if capacity != self._weights.shape[0]:
            weights = np.zeros((capacity, self._weights.shape[1]))
            weights[: self._weights.shape[0]] = self._weights
            trace = np.zeros(capacity)
            trace[: self._trace.shape[0]] = self._trace
            traced = np.zeros(capacity, dtype=np.intp)
            traced[: self._n_traced] = self._active
            self._weights, self._trace, self._traced = weights, trace, traced

    # --- state ---------------------------------------------------------------------------------

    def snapshot(self) -> State:
        """Touched tiles, their weights and the live traces; all float64 (integers stored exactly)."""
        n = self.memory.size
        return {
            "tile_widths": self.coding.widths.copy(),
            "tile_coords": self.memory.coords.astype(np.float64),
            "weights": self._weights[1:n].copy(),
            "trace_slots": self._active.astype(np.float64),
            "trace_values": self._trace[self._active].copy(),
            "collisions": np.array([float(self.memory.collisions)]),
        }

    def restore(self, state: State) -> None:
        n_coords = self.coding.dims + 1
        n_outputs = self._weights.shape[1]
        missing = set(_CORE_STATE) - set(state)
        if missing:
            raise RunError(f"learner checkpoint lacks {sorted(missing)}; it was not written by this learner")
        widths, coords, weights = state["tile_widths"], state["tile_coords"], state["weights"]
        if widths.shape != self.coding.widths.shape or not np.array_equal(widths, self.coding.widths):
            raise RunError(
                f"learner checkpoint uses tile widths {np.asarray(widths).tolist()}, this learner"
                f" {self.coding.widths.tolist()}; restore it with the [learner] settings it was trained with"
            )
        n = coords.shape[0] if coords.ndim == 2 else -1
        integral = bool(np.all(coords == np.floor(coords)))
        if coords.shape != (n, n_coords) or weights.shape != (n, n_outputs) or not integral:
            raise RunError(
                f"learner checkpoint has tile_coords {coords.shape} and weights {weights.shape};"
                f" expected integer (n, {n_coords}) and (n, {n_outputs}) with the same n (another learner?)"
            )
        tilings = coords[:, -1]
        if n and (tilings.min() < 0 or tilings.max() >= self.coding.tilings):
            raise RunError(f"learner checkpoint holds tiles of more tilings than this learner's {self.coding.tilings}")
        slots, values = state["trace_slots"], state["trace_values"]
        distinct = np.unique(slots).size == slots.size
        valid = not slots.size or (1 <= slots.min() <= slots.max() <= n and distinct)
        if slots.ndim != 1 or values.shape != slots.shape or not valid:
            raise RunError(
                f"learner checkpoint has trace_slots {slots.shape} and trace_values {values.shape};"
                f" expected two equal 1-D arrays of distinct slots in 1..{n}"
            )
        try:
            memory = TileMemory.rebuild(self.coding, coords.astype(np.int64))
        except ValueError as exc:
            raise RunError(f"learner checkpoint is corrupt: {exc}") from exc
        memory.collisions = int(state["collisions"][0])
        self.memory = memory
        self._weights = np.zeros((memory.capacity, n_outputs))
        self._weights[1 : n + 1] = weights
        self._trace = np.zeros(memory.capacity)
        self._traced = np.zeros(memory.capacity, dtype=np.intp)
        self._n_traced = slots.size
        self._traced[: slots.size] = slots.astype(np.intp)
        self._trace[self._active] = values
        self._cache.clear()
        self._last_read = None

    def actor_table(self) -> tuple[KeyArray, npt.NDArray[np.int32], FloatArray]:
        """(keys, tile coords, actor weights) of the tiles the actor needs, sorted by key.

        Tiles whose actor weights are all zero read the same as untouched tiles and are left out,
        unless another tile's probe sequence passes through their key (a detected collision).
        """
        keys = self.memory.keys_in_slot_order()
        coords = self.memory.coords
        actor = self._weights[1 : self.memory.size, self._mu]
        needed = (actor != 0.0).any(axis=1)
        if self.memory.collisions:
            needed |= np.isin((keys + np.uint64(1)) & self.coding.key_mask, keys)
        order = np.argsort(keys[needed], kind="stable")
        return keys[needed][order], coords[needed][order], actor[needed][order]
