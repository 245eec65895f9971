"""Tile coding (FACTS section 5) and the hashed, collision-checked memory."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from mpmlctl_plugins.learners.kernels import tile_names
from mpmlctl_plugins.learners.tiles import TileCoding, TileMemory, asymmetric_offsets

WIDTHS = [0.28] * 4 + [10.0] * 4 + [10.0, 0.01]


def leo_input(h_ref: float = 0.28, q0: float = 0.4) -> np.ndarray:
    return np.array([q0, -1.2, 1.0, -0.2, 0.5, -0.3, 0.1, 0.0, 25.0, h_ref])


def test_offsets_follow_the_asymmetric_formula() -> None:
    offsets = asymmetric_offsets(16, 10)
    assert offsets.shape == (16, 10)
    assert offsets[0].tolist() == [0.0] * 10
    assert offsets[1, 0] == 1 / 16 and offsets[1, 1] == 3 / 16 and offsets[1, 9] == 19 % 16 / 16
    assert offsets[3, 2] == 15 / 16  # (3 * 5) mod 16
    assert offsets[5, 3] == 3 / 16  # (5 * 7) mod 16 = 35 mod 16
    for j in range(16):
        for i in range(10):
            assert offsets[j, i] == ((j * (2 * i + 1)) % 16) / 16


@pytest.mark.parametrize(("tiling", "dim"), [(0, 0), (1, 0), (3, 2), (7, 5), (15, 9)])
def test_a_tiling_switches_tiles_where_its_offset_says(tiling: int, dim: int) -> None:
    coding = TileCoding.standard(WIDTHS)
    boundary = WIDTHS[dim] * (1 - coding.offsets[tiling, dim])  # the first tile edge above 0
    below, above = np.zeros(10), np.zeros(10)
    below[dim], above[dim] = boundary * (1 - 1e-9), boundary * (1 + 1e-9)
    assert coding.coordinates(below)[tiling, dim] == 0
    assert coding.coordinates(above)[tiling, dim] == 1
    assert coding.coordinates(below)[tiling, 10] == tiling  # last column: the tiling index


def test_inputs_in_the_same_tiles_share_all_features() -> None:
    coding = TileCoding.standard(WIDTHS)
    x = leo_input()
    y = x + np.array([1e-4] * 4 + [1e-3] * 4 + [1e-3, 1e-6])
    assert np.array_equal(coding.coordinates(x), coding.coordinates(y))
    memory = TileMemory(11, int(coding.key_mask))
    slots = memory.insert(coding.keys(coding.coordinates(x)), coding.coordinates(x))
    assert np.array_equal(memory.find(coding.keys(coding.coordinates(y)), coding.coordinates(y)), slots)
    assert len(set(slots.tolist())) == 16 and 0 not in slots


def test_the_two_setpoints_never_share_a_tile() -> None:
    coding = TileCoding.standard(WIDTHS)
    for q0 in np.linspace(-1.0, 1.5, 11):
        low, high = coding.coordinates(leo_input(0.28, q0)), coding.coordinates(leo_input(0.35, q0))
        assert not set(coding.keys(low).tolist()) & set(coding.keys(high).tolist())
        assert np.all(low[:, 9] != high[:, 9])


def test_colliding_keys_are_detected_and_kept_apart() -> None:
    coding = TileCoding.standard(WIDTHS, key_bits=6)  # 64 keys for 48 tiles: collisions are certain
    memory = TileMemory(11, int(coding.key_mask))
    inputs = [leo_input(0.28, 0.0), leo_input(0.35, 1.0), leo_input(0.28, 2.0)]
    tiles = [coding.coordinates(x) for x in inputs]
    slots = [memory.insert(coding.keys(c), c) for c in tiles]
    assert memory.collisions > 0
    assert len(set(np.concatenate(slots).tolist())) == 48  # nothing merged
    for c, s in zip(tiles, slots, strict=True):
        assert np.array_equal(memory.find(coding.keys(c), c), s)
        assert np.array_equal(memory.coords[s - 1], c)  # each slot stores its own tile
    untouched = coding.coordinates(leo_input(0.28, 3.0))
    assert not memory.find(coding.keys(untouched), untouched).any()


def test_a_full_key_space_is_an_error_not_a_merge() -> None:
    coding = TileCoding.standard(WIDTHS, key_bits=4)  # 16 keys
    memory = TileMemory(11, int(coding.key_mask))
    first = coding.coordinates(leo_input(0.28))
    memory.insert(coding.keys(first), first)
    second = coding.coordinates(leo_input(0.35))
    with pytest.raises(MemoryError, match="key space is full"):
        memory.insert(coding.keys(second), second)


def test_rebuild_reproduces_slots_and_probe_order() -> None:
    coding = TileCoding.standard(WIDTHS, key_bits=6)
    memory = TileMemory(11, int(coding.key_mask))
    for q0 in (0.0, 1.0, 2.0):
        c = coding.coordinates(leo_input(0.28, q0))
        memory.insert(coding.keys(c), c)
    again = TileMemory.rebuild(coding, memory.coords.astype(np.int64))
    assert np.array_equal(again.keys_in_slot_order(), memory.keys_in_slot_order())
    assert again.collisions == memory.collisions


def test_memory_grows_with_touched_tiles_only() -> None:
    coding = TileCoding.standard(WIDTHS)
    memory = TileMemory(11, int(coding.key_mask), capacity=8)
    for q0 in np.linspace(-3, 3, 40):  # 0.15 rad apart: neighbours share some tiles
        c = coding.coordinates(leo_input(0.28, q0))
        memory.insert(coding.keys(c), c)
    assert 16 < memory.size - 1 < 40 * 16
    assert memory.capacity >= memory.size


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e12])
def test_non_finite_or_huge_input_is_rejected(bad: float) -> None:
    coding = TileCoding.standard(WIDTHS)
    x = leo_input()
    x[4] = bad
    with pytest.raises(ValueError, match="not finite or out of range"):
        coding.coordinates(x)


@settings(max_examples=300, deadline=None)
@given(
    x=arrays(np.float64, 10, elements=st.floats(-1e6, 1e6, allow_nan=False)),
    key_bits=st.sampled_from([6, 20, 64]),
)
def test_the_compiled_tile_names_equal_the_reference(x: np.ndarray, key_bits: int) -> None:
    coding = TileCoding.standard(WIDTHS, key_bits=key_bits)
    coords, keys, ok = tile_names(x, coding.inverse, coding.offsets, coding.multipliers, coding.key_mask)
    assert ok
    reference = coding.coordinates(x)
    assert coords.dtype == reference.dtype and np.array_equal(coords, reference)
    assert keys.dtype == np.uint64 and np.array_equal(keys, coding.keys(reference))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e12])
def test_the_compiled_tile_names_refuse_what_the_reference_refuses(bad: float) -> None:
    coding = TileCoding.standard(WIDTHS)
    x = leo_input()
    x[3] = bad
    assert not tile_names(x, coding.inverse, coding.offsets, coding.multipliers, coding.key_mask)[2]
    with pytest.raises(ValueError, match="not finite or out of range"):
        coding.coordinates(x)
