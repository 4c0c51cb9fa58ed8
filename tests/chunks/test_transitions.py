"""TransitionManager: C5 numbers, the fixes of D4 and D29, hypothesis invariants."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rolling_bonxai.chunks import (
    ChunkCoordinateSystem,
    TransitionManager,
    TransitionState,
    chebyshev_distance,
)

S = TransitionState
CS10 = ChunkCoordinateSystem(0.1, 10.0)


def state_of(tm: TransitionManager) -> TransitionState:
    """Read the state through a call, so mypy does not narrow ``tm.state`` between updates."""
    return tm.state


def started(ratio: float = 0.2, cs: ChunkCoordinateSystem = CS10) -> TransitionManager:
    tm = TransitionManager(ratio, cs)
    assert tm.update((0.0, 0.0, 0.0)) is True
    return tm


def test_initial_state_and_first_call() -> None:
    tm = TransitionManager(0.2, CS10)
    assert state_of(tm) == S.UNINITIALIZED
    assert tm.previous_state == S.UNINITIALIZED
    assert tm.reference_chunk == (0, 0, 0)
    assert tm.previous_chunk == (0, 0, 0)
    assert tm.hysteresis_zone_m == 2.0
    assert tm.hysteresis_ratio == 0.2
    assert tm.update((12.0, -1.0, 0.0)) is True
    assert tm.reference_chunk == (1, 0, 0)
    assert tm.previous_chunk == (1, 0, 0)
    assert state_of(tm) == S.STABLE_SOURCE
    assert tm.previous_state == S.UNINITIALIZED
    assert tm.update((12.0, -1.0, 0.0)) is False


def test_states_have_the_original_values() -> None:
    assert [int(s) for s in S] == [0, 1, 2, 3, 4]
    assert [s.name for s in S] == [
        "UNINITIALIZED",
        "STABLE_SOURCE",
        "HYSTERESIS_SOURCE",
        "HYSTERESIS_NEXT",
        "STABLE_NEXT",
    ]


@pytest.mark.parametrize(("ratio", "clamped"), [(0.0, 0.01), (-3.0, 0.01), (2.0, 1.0), (0.5, 0.5)])
def test_ratio_is_clamped(ratio: float, clamped: float) -> None:
    tm = TransitionManager(ratio, CS10)
    assert tm.hysteresis_ratio == clamped
    assert tm.hysteresis_zone_m == pytest.approx(clamped * 10.0)


def test_non_finite_ratio_or_position_is_a_value_error() -> None:
    with pytest.raises(ValueError):
        TransitionManager(float("nan"), CS10)
    tm = started()
    with pytest.raises(ValueError):
        tm.update((float("inf"), 0.0, 0.0))
    with pytest.raises(ValueError):
        tm.update((0.0, 0.0))


def test_same_chunk_states() -> None:
    tm = started()
    assert state_of(tm) == S.STABLE_SOURCE
    assert tm.update((3.0, 0.0, 0.0)) is False  # 2.0 from the face: >= Z, stable
    assert state_of(tm) == S.STABLE_SOURCE
    assert tm.update((3.5, 0.0, 0.0)) is False
    assert state_of(tm) == S.HYSTERESIS_SOURCE
    assert tm.previous_state == S.STABLE_SOURCE
    assert tm.update((-4.99, 0.0, 0.0)) is False
    assert state_of(tm) == S.HYSTERESIS_SOURCE


@pytest.mark.parametrize("x", [5.5, 6.9, 6.99])
def test_c5_hysteresis_next(x: float) -> None:
    tm = started()
    assert tm.update((x, 0.0, 0.0)) is False
    assert state_of(tm) == S.HYSTERESIS_NEXT
    assert tm.reference_chunk == (0, 0, 0)  # still the source chunk


@pytest.mark.parametrize("x", [7.0, 12.0])
def test_c5_confirm(x: float) -> None:
    tm = started()
    assert tm.update((x, 0.0, 0.0)) is True
    assert tm.reference_chunk == (1, 0, 0)
    assert tm.previous_chunk == (0, 0, 0)
    assert tm.previous_state == S.STABLE_NEXT
    # 7.0 is exactly Z = 2 from the new chunk's face at 5; 12.0 is 3 from its face at 15.
    assert state_of(tm) == S.STABLE_SOURCE


def test_c5_edge_move() -> None:
    tm = started()
    assert tm.update((7.5, 5.5, 0.0)) is False
    assert state_of(tm) == S.HYSTERESIS_NEXT
    assert tm.update((7.5, 7.5, 0.0)) is True
    assert tm.reference_chunk == (1, 1, 0)


def test_c5_ratio_001() -> None:
    tm = started(0.01)
    assert tm.update((5.15, 0.0, 0.0)) is True
    assert tm.reference_chunk == (1, 0, 0)


def test_c5_ratio_05() -> None:
    tm = started(0.5)
    assert tm.update((8.0, 0.0, 0.0)) is False
    assert state_of(tm) == S.HYSTERESIS_NEXT
    assert tm.update((10.5, 0.0, 0.0)) is True
    assert tm.reference_chunk == (1, 0, 0)
    # Fixed D29: the original forced STABLE_SOURCE; 10.5 is 4.5 < Z = 5 from the face at 15.
    assert state_of(tm) == S.HYSTERESIS_SOURCE


def test_c5_jump() -> None:
    tm = started()
    assert tm.update((30.0, 0.0, 0.0)) is True
    assert tm.reference_chunk == (3, 0, 0)
    assert tm.previous_chunk == (0, 0, 0)
    assert tm.previous_state == S.STABLE_SOURCE
    assert state_of(tm) == S.STABLE_SOURCE  # 30 is the centre of chunk 3


def test_jump_lands_in_the_real_state() -> None:
    # Fixed D29 for jumps: the original always said STABLE_SOURCE after a jump.
    tm = started()
    assert tm.update((34.5, 0.0, 0.0)) is True
    assert state_of(tm) == S.HYSTERESIS_SOURCE


def test_confirm_next_to_another_boundary_is_hysteresis_source() -> None:
    # Fixed D29: confirming into (1, 0, 0) at y = 4.5 (0.5 from the y face) is not stable.
    tm = started()
    assert tm.update((7.5, 4.5, 0.0)) is True
    assert tm.reference_chunk == (1, 0, 0)
    assert tm.previous_state == S.STABLE_NEXT
    assert state_of(tm) == S.HYSTERESIS_SOURCE


def test_hysteresis_next_then_back() -> None:
    tm = started()
    assert tm.update((6.0, 0.0, 0.0)) is False
    assert state_of(tm) == S.HYSTERESIS_NEXT
    assert tm.update((4.0, 0.0, 0.0)) is False
    assert state_of(tm) == S.HYSTERESIS_SOURCE
    assert tm.previous_state == S.HYSTERESIS_NEXT
    assert tm.reference_chunk == (0, 0, 0)


def test_ratio_one_moves_only_by_jumps() -> None:
    # Documented: with Z = s the reference moves when the robot enters the chunk beyond the
    # neighbour (the jump rule), never by a confirmation; STABLE_SOURCE is unreachable.
    tm = started(1.0)
    assert state_of(tm) == S.HYSTERESIS_SOURCE
    assert tm.update((14.99, 0.0, 0.0)) is False
    assert state_of(tm) == S.HYSTERESIS_NEXT
    assert tm.update((15.0, 0.0, 0.0)) is True
    assert tm.reference_chunk == (2, 0, 0)
    assert state_of(tm) == S.HYSTERESIS_SOURCE


def test_odd_n_penetration_uses_the_real_face() -> None:
    cs = ChunkCoordinateSystem(1.0, 3.0)  # chunk 0 spans [-1, 2) on every axis
    tm = TransitionManager(0.2, cs)  # Z = 0.6
    assert tm.update((0.5, 0.5, 0.5)) is True
    assert tm.update((2.5, 0.5, 0.5)) is False  # 0.5 past the face at 2 (not at 1.5)
    assert state_of(tm) == S.HYSTERESIS_NEXT
    assert tm.update((2.6, 0.5, 0.5)) is True
    assert tm.reference_chunk == (1, 0, 0)
    assert tm.update((-1.5, 0.5, 0.5)) is True  # chunk -1: a jump of 2
    assert tm.reference_chunk == (-1, 0, 0)


@pytest.mark.parametrize(
    ("resolution", "chunk_size", "start"),
    [(0.05, 2.0, -1.0), (0.1, 2.0, -1.0), (0.05, 5.0, -2.5), (0.1, 5.0, -2.5)],
)
def test_d4_negative_half_boundary_never_throws(
    resolution: float, chunk_size: float, start: float
) -> None:
    # The original stored UNINITIALIZED here and threw on the next call (D4).
    cs = ChunkCoordinateSystem(resolution, chunk_size)
    for ratio in (0.01, 0.2, 0.5, 1.0):
        tm = TransitionManager(ratio, cs)
        assert tm.update((start, start, start)) is True
        assert tm.reference_chunk == (0, 0, 0)
        assert state_of(tm) == S.HYSTERESIS_SOURCE
        h = chunk_size / 2
        for p in [
            (start, start, start),
            (start, 0.0, 0.0),
            (-h, -h, -h),
            (h, h, h),
            (start - 1e-9, start, start),
            (start, 0.0, 0.0),
            (-3 * h, 0.0, -h),
            (-h, 0.0, -h),
            (-h - resolution / 2, -h, -h),
        ]:
            tm.update(p)
            assert state_of(tm) != S.UNINITIALIZED
            assert state_of(tm) != S.STABLE_NEXT


# ---------------------------------------------------------------------------------------------
# Hypothesis invariants
# ---------------------------------------------------------------------------------------------

CONFIGS = [(0.1, 10.0), (0.05, 2.0), (0.1, 2.0), (0.05, 5.0), (1.0, 3.0), (0.3, 5.1)]
step = st.floats(-6.0, 6.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=150, deadline=None)
@given(
    config=st.sampled_from(CONFIGS),
    ratio=st.floats(0.0, 1.2, allow_nan=False),
    start=st.tuples(*[st.floats(-50.0, 50.0, allow_nan=False)] * 3),
    steps=st.lists(st.tuples(step, step, step), max_size=40),
)
def test_random_walk_never_throws_and_reference_stays_near(
    config: tuple[float, float],
    ratio: float,
    start: tuple[float, float, float],
    steps: list[tuple[float, float, float]],
) -> None:
    cs = ChunkCoordinateSystem(*config)
    tm = TransitionManager(ratio, cs)
    p = list(start)
    assert tm.update(p) is True
    for dx, dy, dz in [(0.0, 0.0, 0.0), *steps]:
        p = [p[0] + dx, p[1] + dy, p[2] + dz]
        before = tm.reference_chunk
        moved = tm.update(p)
        here = cs.chunk_key_from_point(p)
        assert tm.state not in (S.UNINITIALIZED, S.STABLE_NEXT)
        if tm.state == S.HYSTERESIS_NEXT:
            assert chebyshev_distance(tm.reference_chunk, here) == 1
        else:
            assert tm.reference_chunk == here
        assert moved == (tm.reference_chunk != before)
        if moved:
            assert tm.previous_chunk == before


@settings(max_examples=150, deadline=None)
@given(
    config=st.sampled_from([(0.1, 10.0), (0.05, 2.0), (0.05, 5.0), (0.3, 5.1)]),
    ratio=st.floats(0.01, 1.0),
    axis=st.integers(0, 2),
    side=st.sampled_from([-1, 1]),
    start_frac=st.floats(-0.999, 0.999),
    offsets=st.lists(st.floats(-0.999, 0.999), min_size=1, max_size=30),
)
def test_no_flapping_inside_the_hysteresis_band(
    config: tuple[float, float],
    ratio: float,
    axis: int,
    side: int,
    start_frac: float,
    offsets: list[float],
) -> None:
    cs = ChunkCoordinateSystem(*config)
    tm = TransitionManager(ratio, cs)
    zone = tm.hysteresis_zone_m
    # A face of chunk 0 and the centre of chunk 0 on the other axes.
    lo, hi = cs.chunk_metric_bounds((0, 0, 0))
    face = float(hi[axis] if side > 0 else lo[axis])
    centre = cs.chunk_center((0, 0, 0))

    def at(frac: float) -> list[float]:
        p = [float(v) for v in centre]
        p[axis] = face + frac * zone * 0.999  # strictly less than Z from the face
        return p

    tm.update(at(start_frac))
    transitions = sum(tm.update(at(f)) for f in offsets)
    assert transitions <= 1
    assert transitions == 0  # starting inside the band, the reference never moves
