"""The cube window's arrays against the set operations they replace (``chunks/window.py``)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rolling_bonxai.chunks import (
    ChunkKey,
    CubeWanted,
    NeighborhoodPolicy,
    PolicyContext,
    cube_window_change,
    neighbourhood_window,
    wanted_chunks,
)

keys = st.tuples(*[st.integers(-6, 6)] * 3)


def by_sets(
    active: list[ChunkKey],
    centre: ChunkKey,
    radius: int,
    keep: set[ChunkKey],
    skip: set[ChunkKey],
) -> tuple[list[ChunkKey], list[tuple[ChunkKey, float]]]:
    """What the rolling map computed before: every wanted key in a set."""
    ctx = PolicyContext((0.0, 0.0, 0.0), centre, 0)
    wanted = wanted_chunks(NeighborhoodPolicy(radius=radius), ctx, radius)
    wanted_keys = dict(wanted).keys()
    leaving = [key for key in active if key not in wanted_keys | keep]
    absent = wanted_keys - set(active) - skip
    return leaving, [(key, p) for key, p in wanted if key in absent]


@settings(max_examples=150, deadline=None)
@given(
    active=st.lists(keys, unique=True, max_size=60),
    centre=keys,
    radius=st.integers(0, 3),
    keep=st.sets(keys, max_size=10),
    skip=st.sets(keys, max_size=10),
)
def test_cube_window_change_is_what_the_set_operations_give(
    active: list[ChunkKey], centre: ChunkKey, radius: int, keep: set[ChunkKey], skip: set[ChunkKey]
) -> None:
    """Same keys, same order, same priorities; outside keys, kept and skipped ones included."""
    offsets, priorities = neighbourhood_window(NeighborhoodPolicy(radius=radius), radius)
    got = cube_window_change(active, centre, radius, offsets, priorities, keep, skip)
    assert got == by_sets(active, centre, radius, keep, skip)


def test_cube_window_change_after_a_move_brings_in_one_face() -> None:
    """A window in memory around (0, 0, 0) that moves one chunk along x: 25 in, 25 out."""
    policy = NeighborhoodPolicy(radius=2)
    offsets, priorities = neighbourhood_window(policy, 2)
    active = [(int(x), int(y), int(z)) for x, y, z in offsets]
    leaving, entering = cube_window_change(active, (1, 0, 0), 2, offsets, priorities, (), ())
    assert sorted(leaving) == [(-2, y, z) for y in range(-2, 3) for z in range(-2, 3)]
    assert sorted(key for key, _ in entering) == [
        (3, y, z) for y in range(-2, 3) for z in range(-2, 3)
    ]
    assert {p for _, p in entering} == {1 / 3}  # all at distance 2 from the new centre


def test_cube_window_change_with_nothing_in_memory_wants_the_whole_window() -> None:
    offsets, priorities = neighbourhood_window(NeighborhoodPolicy(radius=1), 1)
    leaving, entering = cube_window_change([], (4, 5, 6), 1, offsets, priorities, (), ())
    assert leaving == []
    assert entering[0] == ((4, 5, 6), priorities[0])
    assert len(entering) == 27


@settings(max_examples=100, deadline=None)
@given(
    centre=keys,
    radius=st.integers(0, 3),
    extra=st.sets(keys, max_size=10),
    more=st.sets(keys, max_size=5),
    probes=st.lists(keys, max_size=30),
)
def test_cube_wanted_answers_as_the_set_of_its_keys(
    centre: ChunkKey,
    radius: int,
    extra: set[ChunkKey],
    more: set[ChunkKey],
    probes: list[ChunkKey],
) -> None:
    offsets, _ = neighbourhood_window(NeighborhoodPolicy(radius=radius), radius)
    cube = {(int(x), int(y), int(z)) for x, y, z in offsets + np.asarray(centre)}
    wanted = CubeWanted(centre, radius, set(extra))
    expected = cube | extra
    assert len(wanted) == len(expected)
    assert all((key in wanted) == (key in expected) for key in probes + list(expected))
    wanted.update(more)
    expected |= more
    assert len(wanted) == len(expected)
    assert all((key in wanted) == (key in expected) for key in probes + list(expected))


@pytest.mark.parametrize("probe", [None, "a", (1, 2), (1, 2, 3, 4), ((0,), 0, 0), ("0", 0, 0)])
def test_cube_wanted_holds_no_key_that_is_not_three_ints(probe: object) -> None:
    assert probe not in CubeWanted((0, 0, 0), 2)


def test_cube_wanted_takes_numpy_integers_as_a_set_does() -> None:
    key = (np.int64(1), np.int32(-2), np.int64(0))
    as_a_set: set[object] = {(1, -2, 0)}
    assert key in CubeWanted((0, 0, 0), 2)
    assert key in as_a_set
