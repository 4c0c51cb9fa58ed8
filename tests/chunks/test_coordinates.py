"""ChunkCoordinateSystem: SPEC A6 ownership, C4 numbers, neighbour helpers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rolling_bonxai.chunks import (
    ChunkCoordinateSystem,
    NeighbourType,
    all_neighbours,
    chebyshev_distance,
    corner_neighbours,
    edge_neighbours,
    face_neighbours,
    neighbour_type,
    neighbours_within,
)
from rolling_bonxai.errors import ConfigError

INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)

# (resolution, chunk_size) pairs: even n, odd n, n = 1, awkward decimal resolutions.
CONFIGS = [(0.1, 10.0), (0.05, 5.0), (0.2, 10.0), (0.1, 2.0), (0.05, 2.0), (0.3, 5.1), (0.3, 4.8)]
CONFIGS += [(1.0, 3.0), (0.25, 0.25), (0.1, 0.7)]


# ---------------------------------------------------------------------------------------------
# Construction and validation
# ---------------------------------------------------------------------------------------------


def test_properties() -> None:
    cs = ChunkCoordinateSystem(0.05, 5.0)
    assert cs.resolution == 0.05
    assert cs.chunk_size == 5.0
    assert cs.voxels_per_chunk == 100
    assert cs.voxel_offset == 50
    odd = ChunkCoordinateSystem(0.3, 5.1)
    assert odd.voxels_per_chunk == 17
    assert odd.voxel_offset == 8
    assert cs == ChunkCoordinateSystem(0.05, 5.0)
    assert "0.05" in repr(cs)


def test_res_03_chunk_5_is_refused_with_nearest_sizes() -> None:
    # The original accepts this and then gives chunks of 17 and 16 voxels (C4, D5).
    with pytest.raises(ConfigError) as err:
        ChunkCoordinateSystem(0.3, 5.0)
    msg = str(err.value)
    assert "rolling.coordinate_system.chunk_size=5.0" in msg
    assert "0.3" in msg
    assert "16.67 voxels" in msg
    assert "nearest valid sizes: 4.8, 5.1" in msg


def test_chunk_smaller_than_a_voxel_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"nearest valid sizes: 0\.3$"):
        ChunkCoordinateSystem(0.3, 0.1)


@pytest.mark.parametrize(
    ("resolution", "chunk_size"),
    [(0.0, 5.0), (-0.1, 5.0), (0.1, 0.0), (0.1, -5.0), (float("nan"), 5.0), (0.1, float("inf"))],
)
def test_non_positive_or_non_finite_is_refused(resolution: float, chunk_size: float) -> None:
    # The original does no validation at all (C4).
    with pytest.raises(ConfigError):
        ChunkCoordinateSystem(resolution, chunk_size)


def test_tolerance_accepts_float_noise() -> None:
    assert ChunkCoordinateSystem(0.1, 0.7).voxels_per_chunk == 7  # 0.7 / 0.1 = 6.999999999999999
    assert ChunkCoordinateSystem(0.3, 5.1).voxels_per_chunk == 17  # 17.000000000000004


# ---------------------------------------------------------------------------------------------
# Conversions and bounds: C4 numbers, adapted to A6
# ---------------------------------------------------------------------------------------------


def test_voxel_from_point_is_floor_of_reciprocal_product() -> None:
    cs = ChunkCoordinateSystem(0.05, 5.0)
    pts = np.array([[0.0, 0.049, -0.001], [2.5, -2.5, 1e-9], [0.3, 0.7, -0.15]])
    expected = np.floor(pts * (1.0 / 0.05)).astype(np.int32)
    out = cs.voxel_from_point(pts)
    assert out.dtype == np.int32
    assert out.shape == (3, 3)
    np.testing.assert_array_equal(out, expected)
    single = cs.voxel_from_point((0.3, 0.7, -0.15))
    assert single.shape == (3,)
    np.testing.assert_array_equal(single, expected[2])
    np.testing.assert_array_equal(cs.voxel_from_point(pts.astype(np.float32)).shape, (3, 3))


def test_voxel_bounds_match_measured_c4_where_consistent() -> None:
    cs = ChunkCoordinateSystem(0.05, 5.0)
    assert [int(cs.chunk_voxel_bounds((c, 0, 0))[0][0]) for c in (-1, 0, 1, 2)] == [
        -150,
        -50,
        50,
        150,
    ]
    lo, hi = cs.chunk_voxel_bounds((0, 0, 0))
    np.testing.assert_array_equal(lo, [-50, -50, -50])
    np.testing.assert_array_equal(hi, [50, 50, 50])
    cs = ChunkCoordinateSystem(0.2, 10.0)
    assert [tuple(int(b[0]) for b in cs.chunk_voxel_bounds((c, 0, 0))) for c in (0, 1, -1)] == [
        (-25, 25),
        (25, 75),
        (-75, -25),
    ]
    cs = ChunkCoordinateSystem(0.05, 2.0)
    assert [tuple(int(b[0]) for b in cs.chunk_voxel_bounds((c, 0, 0))) for c in (0, 1, -1)] == [
        (-20, 20),
        (20, 60),
        (-60, -20),
    ]


def test_point_chunks_at_half_boundaries() -> None:
    # A6 (differs from C4's rounding): -s/2 belongs to chunk 0 and +s/2 to chunk 1.
    cs = ChunkCoordinateSystem(0.05, 5.0)
    xs = [2.49, 2.5, 2.51, -2.49, -2.5, -2.51, 7.5, -7.5]
    got = [int(cs.chunk_from_point((x, 0.0, 0.0))[0]) for x in xs]
    assert got == [0, 1, 1, 0, 0, -1, 2, -1]  # C4 had -2.5 → -1 and -7.5 → -2
    cs = ChunkCoordinateSystem(0.1, 10.0)
    assert cs.chunk_from_point((5.0, 0.0, 0.0)).tolist() == [1, 0, 0]
    assert cs.chunk_from_point((4.99, -4.99, -5.0)).tolist() == [0, 0, 0]
    np.testing.assert_array_equal(
        cs.chunk_from_point([[15.0, 7.0, -3.0], [25.0, 35.0, 45.0]]), [[2, 1, 0], [3, 4, 5]]
    )


def test_voxel_to_chunk_at_boundaries() -> None:
    # C4's corner rule put voxel -50 in chunk -1 (res 0.05, chunk 5); A6 puts it in chunk 0.
    cs = ChunkCoordinateSystem(0.05, 5.0)
    vox = np.array([[49, 50, -50], [-51, 149, 150]], dtype=np.int32)
    np.testing.assert_array_equal(cs.chunk_from_voxel(vox), [[0, 1, 0], [-1, 1, 2]])
    assert cs.chunk_from_voxel(vox).dtype == np.int32
    assert cs.chunk_from_voxel(np.array([-50, 0, 50])).tolist() == [0, 0, 1]


@pytest.mark.parametrize(("resolution"), [0.1, 0.2, 0.05, 0.5, 1.0, 2.5])
def test_distance_to_boundary_c4_numbers(resolution: float) -> None:
    cs = ChunkCoordinateSystem(resolution, 10.0)
    c0 = (0, 0, 0)
    assert cs.distance_to_boundary((0.0, 0.0, 0.0), c0) == pytest.approx(5.0)
    assert cs.distance_to_boundary((4.5, 0.0, 0.0), c0) == pytest.approx(0.5)
    # Original: (-5, 0, 0) rounds to chunk -1 but tests inside chunk 0 (D4). Ours: chunk 0.
    assert cs.is_point_in_chunk((-5.0, 0.0, 0.0), c0)
    assert not cs.is_point_in_chunk((-5.0, 0.0, 0.0), (-1, 0, 0))
    assert cs.distance_to_boundary((-5.0, 0.0, 0.0), c0) == 0.0
    assert cs.distance_to_boundary((-5.0, 0.0, 0.0), (-1, 0, 0)) == -1.0
    assert not cs.is_point_in_chunk((5.0, 0.0, 0.0), c0)
    assert cs.distance_to_boundary((10.0, 0.0, 0.0), c0) == -1.0
    p = (2.0, -3.0, 4.0)
    assert cs.distance_to_boundary(p, c0, axis=0) == pytest.approx(3.0)
    assert cs.distance_to_boundary(p, c0, axis=1) == pytest.approx(2.0)
    assert cs.distance_to_boundary(p, c0, axis=2) == pytest.approx(1.0)
    assert cs.distance_to_boundary(p, c0) == pytest.approx(1.0)


def test_distance_to_boundary_rejects_bad_axis() -> None:
    cs = ChunkCoordinateSystem(0.1, 10.0)
    with pytest.raises(ValueError, match="axis"):
        cs.distance_to_boundary((0.0, 0.0, 0.0), (0, 0, 0), axis=3)


def test_metric_bounds_and_centre_even_n() -> None:
    cs = ChunkCoordinateSystem(0.1, 10.0)
    lo, hi = cs.chunk_metric_bounds((1, -1, 0))
    np.testing.assert_allclose(lo, [5.0, -15.0, -5.0])
    np.testing.assert_allclose(hi, [15.0, -5.0, 5.0])
    np.testing.assert_allclose(cs.chunk_center((1, -1, 0)), [10.0, -10.0, 0.0])
    np.testing.assert_array_equal(cs.chunk_center((0, 0, 0)), [0.0, 0.0, 0.0])


def test_odd_n_bounds_and_centre() -> None:
    cs = ChunkCoordinateSystem(1.0, 3.0)  # n = 3, offset 1: chunk 0 owns voxels -1, 0, 1
    lo, hi = cs.chunk_voxel_bounds((0, 0, 0))
    np.testing.assert_array_equal(lo, [-1, -1, -1])
    np.testing.assert_array_equal(hi, [2, 2, 2])
    mlo, mhi = cs.chunk_metric_bounds((1, 0, 0))
    np.testing.assert_array_equal(mlo, [2.0, -1.0, -1.0])
    np.testing.assert_array_equal(mhi, [5.0, 2.0, 2.0])
    np.testing.assert_array_equal(cs.chunk_center((0, 0, 0)), [0.5, 0.5, 0.5])
    assert cs.chunk_from_point((1.999, -1.0, -1.001)).tolist() == [0, 0, -1]
    assert cs.distance_to_boundary((0.0, 0.0, 0.0), (0, 0, 0)) == 1.0


def test_huge_voxels_do_not_overflow() -> None:
    cs = ChunkCoordinateSystem(0.05, 5.0)
    vox = np.array([[INT32_MAX, INT32_MIN, 0], [INT32_MIN, INT32_MAX, -1]], dtype=np.int32)
    chunks = cs.chunk_from_voxel(vox)
    expected = np.floor_divide(vox.astype(np.int64) + 50, 100)
    np.testing.assert_array_equal(chunks, expected)
    for v, c in zip(vox, chunks, strict=True):
        lo, hi = cs.chunk_voxel_bounds(c)
        assert np.all(lo <= v) and np.all(v < hi)
    odd = ChunkCoordinateSystem(1.0, 3.0)
    assert (
        odd.chunk_from_voxel(np.array([INT32_MAX] * 3, dtype=np.int32)).tolist()
        == [(INT32_MAX + 1) // 3] * 3
    )


def test_bad_inputs_raise_value_error() -> None:
    cs = ChunkCoordinateSystem(0.1, 1.0)
    with pytest.raises(ValueError, match="finite"):
        cs.voxel_from_point((float("nan"), 0.0, 0.0))
    with pytest.raises(ValueError, match="shape"):
        cs.voxel_from_point(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="int32"):
        cs.voxel_from_point((1e12, 0.0, 0.0))
    with pytest.raises(ValueError, match="integers"):
        cs.chunk_from_voxel(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="int32"):
        cs.chunk_from_voxel(np.array([2**40, 0, 0]))
    with pytest.raises(ValueError, match="chunk key"):
        cs.chunk_voxel_bounds((1.5, 0, 0))
    empty = cs.chunk_from_point(np.zeros((0, 3)))
    assert empty.shape == (0, 3)


# ---------------------------------------------------------------------------------------------
# Hypothesis invariants
# ---------------------------------------------------------------------------------------------

configs = st.sampled_from(CONFIGS)
voxel_ints = st.integers(INT32_MIN, INT32_MAX)
coords_m = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(config=configs, v=st.tuples(voxel_ints, voxel_ints, voxel_ints))
def test_every_voxel_belongs_to_exactly_one_chunk(
    config: tuple[float, float], v: tuple[int, int, int]
) -> None:
    cs = ChunkCoordinateSystem(*config)
    voxel = np.array(v, dtype=np.int32)
    chunk = cs.chunk_from_voxel(voxel)
    lo, hi = cs.chunk_voxel_bounds(chunk)
    assert np.all(lo <= voxel) and np.all(voxel < hi)
    # ... and no neighbour claims it.
    for other in all_neighbours(chunk):
        olo, ohi = cs.chunk_voxel_bounds(other)
        assert not (np.all(olo <= voxel) and np.all(voxel < ohi))


@settings(max_examples=200, deadline=None)
@given(
    config=configs, pts=st.lists(st.tuples(coords_m, coords_m, coords_m), min_size=1, max_size=8)
)
def test_chunk_from_point_is_chunk_from_voxel_of_voxel(
    config: tuple[float, float], pts: list[tuple[float, float, float]]
) -> None:
    cs = ChunkCoordinateSystem(*config)
    arr = np.array(pts, dtype=np.float64)
    np.testing.assert_array_equal(
        cs.chunk_from_point(arr), cs.chunk_from_voxel(cs.voxel_from_point(arr))
    )
    for p, c in zip(arr, cs.chunk_from_point(arr), strict=True):
        assert cs.is_point_in_chunk(p, c)
        assert cs.distance_to_boundary(p, c) >= 0.0
        assert cs.distance_to_boundary(p, c) <= cs.chunk_size / 2 + 1e-9 * cs.chunk_size + 1e-9


@settings(max_examples=300, deadline=None)
@given(config=configs, p=st.tuples(coords_m, coords_m, coords_m), on_face=st.booleans())
def test_one_point_takes_the_array_rule_bit_for_bit(
    config: tuple[float, float], p: tuple[float, float, float], on_face: bool
) -> None:
    """chunk_key_from_point and distance_to_boundary work on Python floats, not arrays."""
    cs = ChunkCoordinateSystem(*config)
    point = np.array(p, dtype=np.float64)
    if on_face:  # exactly on a face of the chunk below: where a rounding slip would show
        point[0] = cs.chunk_metric_bounds(cs.chunk_from_point(point))[0][0]
    chunk = cs.chunk_from_point(point)
    assert cs.chunk_key_from_point(point) == tuple(int(c) for c in chunk)
    lo, hi = cs.chunk_metric_bounds(chunk)
    distances = np.minimum(np.abs(point - lo), np.abs(hi - point))
    assert cs.distance_to_boundary(point, chunk) == float(distances.min())
    for axis in range(3):
        assert cs.distance_to_boundary(point, chunk, axis) == float(distances[axis])


def test_one_point_is_refused_as_the_array_rule_refuses() -> None:
    cs = ChunkCoordinateSystem(0.1, 1.0)
    for bad, message in (((float("nan"), 0.0, 0.0), "finite"), ((1e12, 0.0, 0.0), "int32")):
        with pytest.raises(ValueError, match=message):
            cs.chunk_from_point(bad)
        with pytest.raises(ValueError, match=message):
            cs.chunk_key_from_point(bad)
    with pytest.raises(ValueError, match="shape"):
        cs.chunk_key_from_point((0.0, 0.0))


@settings(max_examples=200, deadline=None)
@given(config=configs, c=st.tuples(*[st.integers(-10_000, 10_000)] * 3))
def test_chunk_box_faces_belong_as_half_open(
    config: tuple[float, float], c: tuple[int, int, int]
) -> None:
    cs = ChunkCoordinateSystem(*config)
    lo_v, hi_v = cs.chunk_voxel_bounds(c)
    # The first and last owned voxels map back to c; the voxels just outside do not.
    assert tuple(cs.chunk_from_voxel(lo_v.astype(np.int32)).tolist()) == c
    assert tuple(cs.chunk_from_voxel((hi_v - 1).astype(np.int32)).tolist()) == c
    assert tuple(cs.chunk_from_voxel((hi_v).astype(np.int32)).tolist()) == tuple(x + 1 for x in c)
    assert tuple(cs.chunk_from_voxel((lo_v - 1).astype(np.int32)).tolist()) == tuple(
        x - 1 for x in c
    )
    # Centre of the box is inside the chunk.
    assert cs.is_point_in_chunk(cs.chunk_center(c), c)


@settings(max_examples=100, deadline=None)
@given(
    config=st.sampled_from([(0.1, 10.0), (0.05, 5.0), (0.2, 10.0), (0.1, 2.0), (0.05, 2.0)]),
    c=st.integers(-1000, 1000),
)
def test_even_n_metric_faces(config: tuple[float, float], c: int) -> None:
    # A6: for even n chunk c spans [c·s − s/2, c·s + s/2); the lower face is inside.
    cs = ChunkCoordinateSystem(*config)
    s = cs.chunk_size
    lo, hi = cs.chunk_metric_bounds((c, 0, 0))
    assert lo[0] == pytest.approx(c * s - s / 2, abs=1e-9 * max(1.0, abs(c * s)))
    assert hi[0] == pytest.approx(c * s + s / 2, abs=1e-9 * max(1.0, abs(c * s)))
    assert cs.chunk_from_point((lo[0], 0.0, 0.0))[0] == c
    assert cs.chunk_from_point((hi[0], 0.0, 0.0))[0] == c + 1
    if c == 0:  # exact at the origin chunk: ±s/2 as written
        assert cs.chunk_from_point((-s / 2, s / 2, 0.0)).tolist() == [0, 1, 0]


# ---------------------------------------------------------------------------------------------
# Neighbours
# ---------------------------------------------------------------------------------------------


def test_neighbour_counts_and_types() -> None:
    c = (3, -2, 7)
    faces, edges, corners = face_neighbours(c), edge_neighbours(c), corner_neighbours(c)
    assert len(faces) == 6 and len(set(faces)) == 6
    assert len(edges) == 12 and len(set(edges)) == 12
    assert len(corners) == 8 and len(set(corners)) == 8
    assert faces[:2] == [(4, -2, 7), (2, -2, 7)]
    everything = all_neighbours(c)
    assert len(everything) == 26
    assert set(everything) == set(faces) | set(edges) | set(corners)

    def kind(k: tuple[int, int, int]) -> NeighbourType:
        return neighbour_type((k[0] - c[0], k[1] - c[1], k[2] - c[2]))

    assert {kind(k) for k in faces} == {NeighbourType.FACE}
    assert {kind(k) for k in edges} == {NeighbourType.EDGE}
    assert {kind(k) for k in corners} == {NeighbourType.CORNER}
    assert neighbour_type((0, 0, 0)) is NeighbourType.SOURCE
    assert neighbour_type((2, 0, 0)) is NeighbourType.INDETERMINATE
    assert neighbour_type((1, -1, -2)) is NeighbourType.INDETERMINATE
    assert ChunkCoordinateSystem.face_neighbours(c) == faces  # also reachable as static methods


@pytest.mark.parametrize("radius", [0, 1, 2, 3])
def test_neighbours_within(radius: int) -> None:
    c = (1, 2, 3)
    got = neighbours_within(c, radius)
    assert len(got) == (2 * radius + 1) ** 3 - 1
    assert c not in got
    assert all(0 < chebyshev_distance(k, c) <= radius for k in got)
    if radius:
        # dx outermost, dz innermost
        assert got[0] == (1 - radius, 2 - radius, 3 - radius)
        assert got[1] == (1 - radius, 2 - radius, 4 - radius)
        assert got[-1] == (1 + radius, 2 + radius, 3 + radius)
    with pytest.raises(ValueError):
        neighbours_within(c, -1)


def test_chebyshev_distance() -> None:
    assert chebyshev_distance((0, 0, 0), (5, -7, 2)) == 7
    assert chebyshev_distance(np.array([1, 1, 1]), (1, 1, 1)) == 0
