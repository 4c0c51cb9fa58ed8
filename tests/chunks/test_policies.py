"""Loading policies: C6 numbers, the fixes of D6, D18 and D28, wanted_chunks ordering."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rolling_bonxai.chunks import (
    POLICIES,
    ChunkKey,
    ChunkTimestamp,
    LoadingPolicy,
    NeighborhoodPolicy,
    PlanarNeighborhoodPolicy,
    PolicyContext,
    TemporalNeighborhoodPolicy,
    chebyshev_distance,
    make_policy,
    neighbours_within,
    wanted_chunks,
)
from rolling_bonxai.chunks.policies import judge_each_chunk
from rolling_bonxai.errors import ConfigError

NOW_NS = 1_700_000_000_000_000_000  # a wall-clock instant, ns since the epoch
ORIGIN: ChunkKey = (0, 0, 0)


def ctx_at(
    current: ChunkKey = ORIGIN,
    metadata: dict[ChunkKey, ChunkTimestamp] | None = None,
    now_ns: int = NOW_NS,
) -> PolicyContext:
    return PolicyContext((0.0, 0.0, 0.0), current, now_ns, metadata or {})


def stamp(age_s: float, now_ns: int = NOW_NS) -> ChunkTimestamp:
    modified = now_ns - round(age_s * 1e9)
    return ChunkTimestamp(modified - 10**9, modified, modified, 1)


# ---------------------------------------------------------------------------------------------
# PolicyContext
# ---------------------------------------------------------------------------------------------


def test_context_normalises_and_validates() -> None:
    ctx = PolicyContext(np.array([1.0, 2.0, 3.0]), (1, 2, 3), NOW_NS, {})
    assert ctx.robot_position == (1.0, 2.0, 3.0)
    assert ctx.current_chunk == (1, 2, 3)
    ctx2 = PolicyContext((1.0, 2.0, 3.0), np.array([1, 2, 3]), NOW_NS)  # type: ignore[arg-type]
    assert ctx2.current_chunk == (1, 2, 3)
    assert type(ctx2.current_chunk[0]) is int
    assert ctx2.metadata == {}
    assert ctx2.timestamp((1, 2, 3)) is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        ctx.now_ns = 0  # type: ignore[misc]
    with pytest.raises(ValueError):
        PolicyContext((0.0, 0.0), ORIGIN, 0)
    with pytest.raises(ValueError):
        PolicyContext((0.0, 0.0, float("nan")), ORIGIN, 0)
    with pytest.raises(ValueError):
        PolicyContext((0.0, 0.0, 0.0), ORIGIN, 1.5)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# Neighbourhood
# ---------------------------------------------------------------------------------------------


def test_neighbourhood_load_and_priority() -> None:
    policy = NeighborhoodPolicy(radius=1)
    ctx = ctx_at()
    assert policy.should_load((1, -1, 1), ctx)
    assert not policy.should_load((2, 0, 0), ctx)
    assert policy.should_evict((2, 0, 0), ctx)
    assert not policy.should_evict((0, 1, 0), ctx)
    assert policy.priority(ORIGIN, ctx) == 1.0
    assert policy.priority((1, 1, 0), ctx) == 0.5
    # Fixed D28: the original gave (5,5,5) priority 1/6 although it is outside the radius.
    assert policy.priority((5, 5, 5), ctx) == 0.0
    assert not policy.is_stale((0, 0, 0), ctx)
    assert policy.name == "NeighborhoodPolicy(radius=1)"
    assert "Chebyshev" in policy.describe() and "26" in policy.describe()
    assert "124" in NeighborhoodPolicy(radius=2).describe()
    assert NeighborhoodPolicy().radius == 2


def test_neighbourhood_counts_relative_to_current_chunk() -> None:
    policy = NeighborhoodPolicy(radius=2)
    ctx = ctx_at((10, -4, 3))
    loaded = [k for k in neighbours_within((10, -4, 3), 4) if policy.should_load(k, ctx)]
    assert len(loaded) == 5**3 - 1


@pytest.mark.parametrize("radius", [-1, 1.5, "2", True])
def test_neighbourhood_radius_validation(radius: object) -> None:
    with pytest.raises(ConfigError, match="radius"):
        NeighborhoodPolicy(radius=radius)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# Planar
# ---------------------------------------------------------------------------------------------


def test_planar_absolute() -> None:
    policy = PlanarNeighborhoodPolicy(radius=1, z_min=0, z_max=2)
    ctx = ctx_at()
    assert policy.should_load((1, 1, 0), ctx)
    assert policy.should_load((1, -1, 2), ctx)
    # Fixed D28: horizontal radius only; the original also required |dz| <= radius, so
    # z = 2 from z = 0 was refused with radius 1.
    assert policy.should_load((0, 0, 2), ctx)
    assert not policy.should_load((0, 0, 3), ctx)
    assert not policy.should_load((0, 0, -1), ctx)
    assert not policy.should_load((2, 0, 0), ctx)
    assert policy.should_evict((0, 0, 3), ctx)
    assert policy.priority((0, 0, 3), ctx) == 0.0
    assert policy.priority((0, 0, 0), ctx) == 1.0
    assert policy.priority((0, 1, 0), ctx) == 0.5
    assert policy.priority((0, 0, 2), ctx) == pytest.approx(1 / 3)  # 3D distance for ranking
    assert policy.name == "PlanarNeighborhoodPolicy(radius=1, z=[0,2])"
    assert not policy.is_stale((0, 0, 0), ctx)


def test_planar_absolute_ignores_current_z() -> None:
    policy = PlanarNeighborhoodPolicy(radius=1, z_min=0, z_max=2)
    ctx = ctx_at((0, 0, 5))
    assert not policy.should_load((0, 0, 5), ctx)  # the current layer is outside [0, 2]
    assert policy.should_load((0, 0, 1), ctx)


def test_planar_relative() -> None:
    policy = PlanarNeighborhoodPolicy(radius=2, z_min=1, z_max=3, use_relative=True)
    ctx = ctx_at((4, 4, 10))
    assert policy.z_range(10) == (9, 13)
    assert policy.should_load((6, 2, 9), ctx)
    assert policy.should_load((4, 4, 13), ctx)
    assert not policy.should_load((4, 4, 8), ctx)
    assert not policy.should_load((4, 4, 14), ctx)
    assert not policy.should_load((7, 4, 10), ctx)
    # Relative mode allows z_min > z_max (C6).
    assert PlanarNeighborhoodPolicy(radius=1, z_min=3, z_max=0, use_relative=True).z_range(0) == (
        -3,
        0,
    )
    assert "relative" in policy.name


@pytest.mark.parametrize(
    "kwargs",
    [
        {"radius": -1},
        {"z_min": 3, "z_max": 1},
        {"z_min": -1, "use_relative": True},
        {"z_max": -2, "use_relative": True},
        {"use_relative": "yes"},
        {"z_min": 0.5},
    ],
)
def test_planar_validation(kwargs: dict[str, object]) -> None:
    with pytest.raises(ConfigError, match=r"rolling\.loading_policy\.planar"):
        PlanarNeighborhoodPolicy(**kwargs)  # type: ignore[arg-type]


def test_planar_absolute_negative_range_is_fine() -> None:
    policy = PlanarNeighborhoodPolicy(radius=1, z_min=-3, z_max=-1)
    assert policy.should_load((0, 0, -2), ctx_at((0, 0, -2)))


# ---------------------------------------------------------------------------------------------
# Temporal
# ---------------------------------------------------------------------------------------------


def test_temporal_staleness_and_priority() -> None:
    policy = TemporalNeighborhoodPolicy(radius=2, age_weightage=0.3, max_age_s=60)
    meta = {
        (1, 0, 0): stamp(59.9),
        (0, 1, 0): stamp(60.0),
        (0, 0, 1): stamp(30.0),
        (0, 0, -1): stamp(-5.0),  # a stamp from the future
    }
    ctx = ctx_at(metadata=meta)
    # Stale chunks are still wanted (the position is), but flagged so the map starts them
    # empty and keeps the old file aside (A8; the original refused to load them, D6).
    assert policy.should_load((0, 1, 0), ctx)
    assert policy.is_stale((0, 1, 0), ctx)
    assert not policy.is_stale((1, 0, 0), ctx)
    assert not policy.is_stale((0, 0, -1), ctx)
    assert not policy.is_stale((2, 2, 2), ctx)  # never saved
    assert not policy.should_load((3, 0, 0), ctx)
    assert policy.should_evict((3, 0, 0), ctx)
    assert policy.priority((3, 0, 0), ctx) == 0.0
    # (1 − w) / (1 + d) + w · freshness
    assert policy.priority((0, 0, 1), ctx) == pytest.approx(0.7 / 2 + 0.3 * 0.5)
    assert policy.priority((0, 1, 0), ctx) == pytest.approx(0.7 / 2)  # freshness 0
    assert policy.priority((0, 0, -1), ctx) == pytest.approx(0.7 / 2 + 0.3)  # age clamped to 0
    # Never saved: freshness 1 (the original returned the distance term alone).
    assert policy.priority((2, 0, 0), ctx) == pytest.approx(0.7 / 3 + 0.3)
    assert policy.priority(ORIGIN, ctx) == pytest.approx(1.0)
    assert policy.name == "TemporalNeighborhoodPolicy(radius=2, max_age=60s)"
    assert all(0.0 <= policy.priority(k, ctx) <= 1.0 for k in neighbours_within(ORIGIN, 3))


def test_temporal_age_is_from_modified_not_creation() -> None:
    policy = TemporalNeighborhoodPolicy(radius=1, max_age_s=10)
    old_creation = ChunkTimestamp(0, NOW_NS - 10**9, NOW_NS - 10**9, 3)
    ctx = ctx_at(metadata={(1, 0, 0): old_creation})
    assert not policy.is_stale((1, 0, 0), ctx)
    assert policy.freshness((1, 0, 0), ctx) == pytest.approx(0.9)


def test_temporal_extreme_stamps_do_not_crash() -> None:
    policy = TemporalNeighborhoodPolicy()
    meta = {
        (1, 0, 0): ChunkTimestamp(0, 2**63 - 1, 0, 0),
        (0, 1, 0): ChunkTimestamp(0, -(2**63), 0, 0),
    }
    ctx = ctx_at(metadata=meta)
    assert not policy.is_stale((1, 0, 0), ctx)
    assert policy.is_stale((0, 1, 0), ctx)
    assert 0.0 <= policy.priority((0, 1, 0), ctx) <= 1.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"radius": -1},
        {"age_weightage": -0.1},
        {"age_weightage": 1.5},
        {"age_weightage": float("nan")},
        {"max_age_s": 0},
        {"max_age_s": -5.0},
    ],
)
def test_temporal_validation(kwargs: dict[str, object]) -> None:
    with pytest.raises(ConfigError, match=r"rolling\.loading_policy\.temporal"):
        TemporalNeighborhoodPolicy(**kwargs)  # type: ignore[arg-type]


def test_temporal_weightage_bounds_are_inclusive() -> None:
    ctx = ctx_at(metadata={(1, 0, 0): stamp(150.0)})
    pure_distance = TemporalNeighborhoodPolicy(age_weightage=0.0)
    pure_age = TemporalNeighborhoodPolicy(age_weightage=1.0)
    assert pure_distance.priority((1, 0, 0), ctx) == 0.5
    assert pure_age.priority((1, 0, 0), ctx) == pytest.approx(0.5)


# ---------------------------------------------------------------------------------------------
# Registry
# ---------------------------------------------------------------------------------------------


def test_registry_names() -> None:
    assert set(POLICIES) == {"neighbourhood", "neighborhood", "planar", "temporal"}
    assert isinstance(make_policy("neighbourhood"), NeighborhoodPolicy)
    # Fixed D18: the shipped YAML's "neighborhood" was unknown to the original.
    assert make_policy("neighborhood", radius=3).radius == 3
    planar = make_policy("planar", radius=2, z_min=1, z_max=1, use_relative=True)
    assert isinstance(planar, PlanarNeighborhoodPolicy)
    temporal = make_policy("temporal", radius=1, age_weightage=0.5, max_age_s=300)
    assert isinstance(temporal, TemporalNeighborhoodPolicy)


def test_unknown_policy_name_lists_valid_names() -> None:
    # Fixed D18: the original silently fell back to the neighbourhood policy.
    with pytest.raises(ConfigError) as err:
        make_policy("nearest")
    msg = str(err.value)
    assert "'nearest'" in msg
    for name in POLICIES:
        assert name in msg


def test_unknown_policy_parameter_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="z_min"):
        make_policy("neighbourhood", radius=1, z_min=0)


# ---------------------------------------------------------------------------------------------
# wanted_chunks
# ---------------------------------------------------------------------------------------------


def test_wanted_chunks_neighbourhood_order() -> None:
    policy = NeighborhoodPolicy(radius=1)
    got = wanted_chunks(policy, ctx_at((5, 5, 5)), search_radius=3)
    assert len(got) == 27
    assert got[0] == ((5, 5, 5), 1.0)
    assert all(p == 0.5 for _, p in got[1:])
    keys = [k for k, _ in got[1:]]
    assert keys == sorted(keys)  # equal priority and distance: by key


def test_wanted_chunks_temporal_prefers_fresh() -> None:
    policy = TemporalNeighborhoodPolicy(radius=1, age_weightage=0.9, max_age_s=100)
    meta = {(0, 0, 1): stamp(99.0), (1, 0, 0): stamp(0.0), ORIGIN: stamp(500.0)}
    got = wanted_chunks(policy, ctx_at(metadata=meta), search_radius=1)
    assert got[0][0] == ORIGIN  # always first, even stale with a low priority
    keys = [k for k, _ in got]
    # never-saved and just-saved chunks outrank the nearly stale one
    assert keys.index((1, 0, 0)) < keys.index((0, 0, 1))
    assert keys[-1] == (0, 0, 1)
    priorities = [p for _, p in got[1:]]
    assert priorities == sorted(priorities, reverse=True)


def test_wanted_chunks_current_chunk_first_even_if_not_loadable() -> None:
    policy = PlanarNeighborhoodPolicy(radius=1, z_min=0, z_max=0)
    got = wanted_chunks(policy, ctx_at((0, 0, 3)), search_radius=3)
    assert got[0] == ((0, 0, 3), 0.0)
    assert {k for k, _ in got[1:]} == {(x, y, 0) for x in (-1, 0, 1) for y in (-1, 0, 1)}


@pytest.mark.parametrize(("radius", "search_radius"), [(0, 0), (1, 1), (2, 4), (4, 4)])
def test_wanted_chunks_neighbourhood_window_is_the_per_chunk_answer_anywhere(
    radius: int, search_radius: int
) -> None:
    """The neighbourhood window, worked out once and moved, is what asking every chunk gives."""
    policy = NeighborhoodPolicy(radius=radius)
    for centre in [(0, 0, 0), (5, -3, 2), (-1000, 7, -99999), (2**20, 2**20, -(2**20))]:
        ctx = ctx_at(centre)
        assert wanted_chunks(policy, ctx, search_radius) == judge_each_chunk(
            policy, ctx, search_radius
        )


def test_wanted_chunks_rejects_negative_radius() -> None:
    with pytest.raises(ValueError):
        wanted_chunks(NeighborhoodPolicy(), ctx_at(), -1)


POLICY_CASES: list[LoadingPolicy] = [
    NeighborhoodPolicy(radius=0),
    NeighborhoodPolicy(radius=2),
    PlanarNeighborhoodPolicy(radius=1, z_min=0, z_max=2),
    PlanarNeighborhoodPolicy(radius=2, z_min=1, z_max=1, use_relative=True),
    TemporalNeighborhoodPolicy(radius=1, age_weightage=0.5, max_age_s=30),
]


@settings(max_examples=60, deadline=None)
@given(
    policy=st.sampled_from(POLICY_CASES),
    current=st.tuples(*[st.integers(-1000, 1000)] * 3),
    ages=st.lists(st.floats(-100.0, 100.0), min_size=27, max_size=27),
)
def test_policy_invariants(
    policy: LoadingPolicy, current: tuple[int, int, int], ages: list[float]
) -> None:
    neighbourhood = neighbours_within(current, 1)
    meta = {k: stamp(a) for k, a in zip([current, *neighbourhood], ages, strict=False)}
    ctx = ctx_at(current, meta)
    for key in [current, *neighbours_within(current, 3)]:
        load = policy.should_load(key, ctx)
        assert policy.should_evict(key, ctx) is (not load)
        prio = policy.priority(key, ctx)
        assert 0.0 <= prio <= 1.0
        if not load:
            assert prio == 0.0
        if not isinstance(policy, TemporalNeighborhoodPolicy):
            assert not policy.is_stale(key, ctx)
    got = wanted_chunks(policy, ctx, policy.radius + 1)
    assert got[0][0] == current
    assert len({k for k, _ in got}) == len(got)
    assert all(policy.should_load(k, ctx) for k, _ in got[1:])
    assert all(chebyshev_distance(k, current) <= policy.radius + 1 for k, _ in got[1:])
    expected = {
        k for k in neighbours_within(current, policy.radius + 1) if policy.should_load(k, ctx)
    }
    assert {k for k, _ in got[1:]} == expected
    rest = [(-p, chebyshev_distance(k, current), k) for k, p in got[1:]]
    assert rest == sorted(rest)
