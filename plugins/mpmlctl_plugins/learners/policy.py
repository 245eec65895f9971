"""Greedy evaluation of an exported actor, with numpy only (for a small loader on the robot's computer).

``arrays`` is what ``learner.policy_arrays()`` returns (and what an export writes to an .npz file):

| key | dtype, shape | meaning |
|---|---|---|
| format | int64 () | layout version of these arrays, currently 1 |
| tile_widths | float64 (D,) | tile width per input dimension (rad, rad/s, degC, m) |
| tile_offsets | float64 (T, D) | offset of each tiling, in tiles |
| hash_multipliers | uint64 (D + 1,) | multipliers of the tile hash (the last one for the tiling index) |
| key_mask | uint64 () | keys are hashed into [0, key_mask] |
| keys | uint64 (n,) | sorted keys of the stored tiles |
| tile_coords | int32 (n, D + 1) | coordinates and tiling index of the stored tiles |
| actor_weights | float64 (n, A) | actor weights of the stored tiles (an absent tile has weight 0) |
| action_limit | float64 () | the action is clipped to +-action_limit, V |
| use_temperature | bool () | whether the temperature input is the measured one |
| ambient_temperature | float64 () | the temperature input when use_temperature is false, degC |

The input vector is [4 joint angles (rad), 4 joint rates (rad/s), temperature (degC), h_ref (m)].
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from mpmlctl_plugins.learners.tiles import FloatArray, SlotArray, TileCoding

POLICY_FORMAT = 1
POLICY_KEYS = (
    "format", "tile_widths", "tile_offsets", "hash_multipliers", "key_mask", "keys", "tile_coords",
    "actor_weights", "action_limit", "use_temperature", "ambient_temperature",
)  # fmt: skip
TILE_CODING_KEYS = ("tile_widths", "tile_offsets", "hash_multipliers", "key_mask", "tile_coords")
"""A policy file with none of these was exported by a learner that is not tile-coded (a third-party plugin)."""


def _find_sorted(
    keys: npt.NDArray[np.uint64],
    coords: npt.NDArray[np.int32],
    key_mask: np.uint64,
    query_keys: npt.NDArray[np.uint64],
    query_coords: npt.NDArray[np.int64],
) -> SlotArray:
    """Row of each queried tile in the sorted table, -1 when absent; follows probe sequences of collisions."""
    rows = np.full(len(query_keys), -1, dtype=np.intp)
    if not len(keys):
        return rows
    pending = np.arange(len(query_keys))
    probe = query_keys.copy()
    while pending.size:
        at = np.minimum(np.searchsorted(keys, probe), len(keys) - 1)
        present = keys[at] == probe
        same = present & (coords[at] == query_coords[pending]).all(axis=1)
        rows[pending[same]] = at[same]
        moved = present & ~same  # key held by another tile: this tile was stored further along
        pending, probe = pending[moved], (probe[moved] + np.uint64(1)) & key_mask
    return rows


class GreedyPolicy:
    """An exported actor, ready to evaluate: ``GreedyPolicy(arrays)(x)`` is the greedy action mu(x), V."""

    def __init__(self, arrays: Mapping[str, npt.NDArray[np.generic]]) -> None:
        missing = [key for key in POLICY_KEYS if key not in arrays]
        if set(TILE_CODING_KEYS) <= set(missing):
            raise ValueError(
                "this policy is not tile-coded; load it with its plugin (the learner named in the file's meta,"
                " for example with 'mpmlctl eval FILE')"
            )
        if missing:
            raise ValueError(f"policy arrays lack {missing}; they were not written by policy_arrays()")
        if int(arrays["format"]) != POLICY_FORMAT:
            found = int(arrays["format"])
            raise ValueError(f"policy arrays have format {found}; this reader knows {POLICY_FORMAT}")
        self._key_mask = np.uint64(arrays["key_mask"])
        self.coding = TileCoding(
            np.asarray(arrays["tile_widths"], dtype=np.float64),
            np.asarray(arrays["tile_offsets"], dtype=np.float64),
            np.asarray(arrays["hash_multipliers"], dtype=np.uint64),
            int(self._key_mask),
        )
        self._keys = np.asarray(arrays["keys"], dtype=np.uint64)
        self._coords = np.asarray(arrays["tile_coords"], dtype=np.int32)
        weights = np.asarray(arrays["actor_weights"], dtype=np.float64)
        n = len(self._keys)
        if self._coords.shape != (n, self.coding.dims + 1) or weights.ndim != 2 or weights.shape[0] != n:
            raise ValueError(
                f"policy arrays disagree: keys {self._keys.shape}, tile_coords {self._coords.shape},"
                f" actor_weights {weights.shape}"
            )
        if n and np.any(self._keys[1:] <= self._keys[:-1]):
            raise ValueError("policy arrays: keys must be sorted and unique")
        # An absent tile reads row -1, a zero row.
        self._weights = np.vstack((weights, np.zeros((1, weights.shape[1]))))
        self.action_limit = float(arrays["action_limit"])
        self.use_temperature = bool(arrays["use_temperature"])
        self.ambient_temperature = float(arrays["ambient_temperature"])

    def input(self, q: FloatArray, qdot: FloatArray, temperature: float, h_ref: float) -> FloatArray:
        """The actor's input vector from an observation, built as the learner built it while training."""
        temp = float(temperature) if self.use_temperature else self.ambient_temperature
        return np.concatenate((q, qdot, (temp, h_ref))).astype(np.float64)

    def __call__(self, x: FloatArray) -> FloatArray:
        coords = self.coding.coordinates(np.asarray(x, dtype=np.float64))
        rows = _find_sorted(self._keys, self._coords, self._key_mask, self.coding.keys(coords), coords)
        total: FloatArray = self._weights[rows].sum(axis=0)
        mu: FloatArray = np.minimum(np.maximum(total / len(rows), -self.action_limit), self.action_limit)
        return mu


def evaluate(arrays: Mapping[str, npt.NDArray[np.generic]], x: FloatArray) -> FloatArray:
    """Greedy action mu(x), V, from exported ``arrays`` (builds a ``GreedyPolicy``; reuse one in a loop)."""
    return GreedyPolicy(arrays)(x)
