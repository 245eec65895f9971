"""Tile coding and its hashed, collision-checked memory.

This module needs numpy only, so that an exported policy can be evaluated on the robot's computer
without the rest of the tool (see ``policy.py``).

A tile is named by its integer coordinates in one tiling plus the tiling index. Its 64-bit key is
the multiply-add hash sum_i c_i m_i mod 2^64 of those integers with fixed random odd multipliers m_i.
The memory maps keys to dense slots; every slot stores the full tile name, so two tiles whose keys
collide are detected and the second one is placed at the next free key (linear probing) instead of
silently sharing the first one's weights.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
KeyArray = npt.NDArray[np.uint64]
SlotArray = npt.NDArray[np.intp]

_MASK64 = (1 << 64) - 1
COORD_LIMIT = 2**30
"""Largest |tile coordinate|: coordinates are stored as int32."""
_ZEROS = itertools.repeat(0)
_EMPTY_COORD = np.iinfo(np.int32).min
"""Coordinate value of unused memory rows; never produced by a valid input (see COORD_LIMIT)."""


def _splitmix64(seed: int, count: int) -> list[int]:
    """The splitmix64 sequence (Steele, Lea, Flood 2014): well-mixed 64-bit constants."""
    out = []
    for _ in range(count):
        seed = (seed + 0x9E3779B97F4A7C15) & _MASK64
        z = seed
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
        out.append(z ^ (z >> 31))
    return out


def hash_multipliers(count: int) -> KeyArray:
    """Odd 64-bit multipliers of the multiply-add hash, one per tile coordinate (fixed seed)."""
    return np.array([m | 1 for m in _splitmix64(0x4C454F, count)], dtype=np.uint64)


def asymmetric_offsets(tilings: int, dims: int) -> FloatArray:
    """Offsets in tiles, shape (tilings, dims): tiling j is shifted by ((j (2i+1)) mod T) / T in dimension i.

    FACTS section 5 (after Miller and Glanz's asymmetric offsets, also in Sutton and Barto 2018).
    """
    j = np.arange(tilings)[:, None]
    i = np.arange(dims)[None, :]
    return ((j * (2 * i + 1)) % tilings) / tilings


class TileCoding:
    """Maps an input vector to one tile per tiling: integer coordinates and a 64-bit key each.

    ``coordinates(x)[j] = (floor(x / widths + offsets[j]), j)``; the last column is the tiling index.
    """

    def __init__(
        self, widths: Sequence[float] | FloatArray, offsets: FloatArray, multipliers: KeyArray, key_mask: int
    ) -> None:
        widths = np.asarray(widths, dtype=np.float64)
        tilings, dims = offsets.shape
        if widths.shape != (dims,) or not np.all(widths > 0):
            raise ValueError(f"tile widths must be {dims} positive numbers, got {widths.tolist()}")
        if multipliers.shape != (dims + 1,):
            raise ValueError(f"expected {dims + 1} hash multipliers, got shape {multipliers.shape}")
        self.widths = widths
        self.offsets = offsets.astype(np.float64)
        self.multipliers = multipliers.astype(np.uint64)
        self.key_mask = np.uint64(key_mask)
        self._full_keys = key_mask == (1 << 64) - 1
        self.tilings = tilings
        self.dims = dims
        self.inverse = 1.0 / widths
        self._tiling_index = np.arange(tilings, dtype=np.float64)

    @classmethod
    def standard(cls, widths: Sequence[float], tilings: int = 16, key_bits: int = 64) -> TileCoding:
        """Asymmetric offsets, the fixed hash; ``key_bits`` < 64 shrinks the key space (forces collisions)."""
        if not 1 <= key_bits <= 64:
            raise ValueError(f"key_bits must be in [1, 64], got {key_bits}")
        dims = len(widths)
        return cls(widths, asymmetric_offsets(tilings, dims), hash_multipliers(dims + 1), (1 << key_bits) - 1)

    def coordinates(self, x: FloatArray) -> IntArray:
        """Tile coordinates of input ``x`` (shape (dims,)), shape (tilings, dims + 1), tiling index last."""
        scaled = np.empty((self.tilings, self.dims + 1))
        np.add(x * self.inverse, self.offsets, out=scaled[:, : self.dims])
        scaled[:, self.dims] = self._tiling_index
        np.floor(scaled, out=scaled)
        if not np.abs(scaled).max() < COORD_LIMIT:  # also rejects NaN
            raise ValueError(f"input to the tile coding is not finite or out of range: {x.tolist()}")
        return scaled.astype(np.int64)

    def keys(self, coords: IntArray) -> KeyArray:
        """64-bit keys (masked to the key space) of tiles given by rows of ``coords`` (wrapping uint64)."""
        keys: KeyArray = coords.view(np.uint64) @ self.multipliers  # integer: the same sum in any order
        return keys if self._full_keys else keys & self.key_mask


class TileMemory:
    """Hashed memory from tile keys to dense slot indices, growing as new tiles are touched.

    Slot 0 is reserved: it stands for every untouched tile, so callers keep a zero row there and can
    gather weights without masking. Slots 1, 2, ... are handed out in first-touch order.
    """

    def __init__(self, width: int, key_mask: int, capacity: int = 4096) -> None:
        self._slots: dict[int, int] = {}
        self._coords = np.full((max(capacity, 2), width), _EMPTY_COORD, dtype=np.int32)
        self._key_mask = key_mask
        self.size = 1
        """Slots in use, including the reserved slot 0."""
        self.collisions = 0
        """Tiles that found their key taken by another tile and were moved to a free key."""

    @property
    def capacity(self) -> int:
        return int(self._coords.shape[0])

    @property
    def coords(self) -> npt.NDArray[np.int32]:
        """Tile coordinates of slots 1 .. size-1 (a view)."""
        return self._coords[1 : self.size]

    def keys_in_slot_order(self) -> KeyArray:
        """The key of slots 1 .. size-1 (dict insertion order is slot order)."""
        return np.fromiter(self._slots.keys(), dtype=np.uint64, count=len(self._slots))

    def find(self, keys: KeyArray, coords: IntArray) -> SlotArray:
        """Slots of the given tiles; 0 for tiles never touched. Does not allocate."""
        slots = np.fromiter(map(self._slots.get, keys.tolist(), _ZEROS), dtype=np.intp, count=len(keys))
        stored = self._coords[slots]
        if not (stored == coords).all():
            for row in np.flatnonzero(~(stored == coords).all(axis=1)):
                if slots[row]:  # the key is held by another tile: follow the probe sequence
                    slots[row] = self._locate(int(keys[row]), coords[row])[0]
        return slots

    def insert(self, keys: KeyArray, coords: IntArray) -> SlotArray:
        """Slots of the given tiles, allocating a slot for each tile never touched before."""
        slots = self.find(keys, coords)
        if slots.all():
            return slots
        for row in np.flatnonzero(slots == 0):
            slots[row] = self._allocate(int(keys[row]), coords[row])
        return slots

    def _locate(self, key: int, tile: IntArray) -> tuple[int, int]:
        """(slot, key) of ``tile``, or (0, first free key) when it has no slot yet."""
        probes = 0
        while True:
            slot = self._slots.get(key)
            if slot is None:
                return 0, key
            if np.array_equal(self._coords[slot], tile):
                return slot, key
            probes += 1
            if probes > self._key_mask:
                raise MemoryError("tile memory: the key space is full; use more key bits")
            key = (key + 1) & self._key_mask

    def _allocate(self, key: int, tile: IntArray) -> int:
        slot, free_key = self._locate(key, tile)
        if slot:  # allocated earlier in this same call (tiles of one input sharing a key)
            return slot
        if free_key != key:
            self.collisions += 1
        if self.size == self.capacity:
            grown = np.full((2 * self.capacity, self._coords.shape[1]), _EMPTY_COORD, dtype=np.int32)
            grown[: self.size] = self._coords
            self._coords = grown
        slot = self.size
        self._coords[slot] = tile
        self._slots[free_key] = slot
        self.size += 1
        return slot

    @classmethod
    def rebuild(cls, coding: TileCoding, coords: IntArray, capacity: int = 4096) -> TileMemory:
        """The memory that touching tiles ``coords`` (rows, in slot order) from empty produces."""
        memory = cls(coding.dims + 1, int(coding.key_mask), max(capacity, 2 * (len(coords) + 1)))
        keys = coding.keys(coords) if len(coords) else np.empty(0, dtype=np.uint64)
        for key, tile in zip(keys.tolist(), coords, strict=True):
            if memory._allocate(key, tile) != memory.size - 1:
                raise ValueError("tile memory: the same tile appears twice in a snapshot")
        return memory
