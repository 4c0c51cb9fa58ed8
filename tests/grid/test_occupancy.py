from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rolling_bonxai.grid import OccupancyMap, OccupancyOptions
from rolling_bonxai.grid import scan as scan_module
from tests.grid import oracle

OPTIONS = OccupancyOptions()
HIT, MISS = OPTIONS.hit_logodds, OPTIONS.miss_logodds
CMIN, CMAX = OPTIONS.clamp_min_logodds, OPTIONS.clamp_max_logodds


def cell_dict(m: OccupancyMap) -> dict[tuple[int, int, int], int]:
    voxels, values = m.cells()
    return {(int(v[0]), int(v[1]), int(v[2])): int(x) for v, x in zip(voxels, values, strict=True)}


def test_hits_on_one_ray_are_both_occupied_and_not_carved() -> None:
    # C §2.5: hits at voxels 5 and 10 on one ray both end at the first-hit value.
    m = OccupancyMap(0.1)
    m.insert_point_cloud([[1.05, 0.05, 0.05], [0.55, 0.05, 0.05]], (0.05, 0.05, 0.05), 30.0)
    cells = cell_dict(m)
    assert cells[(10, 0, 0)] == HIT
    assert cells[(5, 0, 0)] == HIT
    assert all(cells[(x, 0, 0)] == MISS for x in (0, 1, 2, 3, 4, 6, 7, 8, 9))
    assert m.active_cell_count == 11


def test_order_of_points_does_not_matter_hits_win() -> None:
    # D8: in the original's rolling map an earlier ray pre-empted a later hit.
    a = OccupancyMap(0.1)
    b = OccupancyMap(0.1)
    pts = np.array([[0.95, 0.05, 0.05], [0.55, 0.05, 0.05]])
    a.insert_point_cloud(pts, (0.05, 0.05, 0.05), 30.0)
    b.insert_point_cloud(pts[::-1], (0.05, 0.05, 0.05), 30.0)
    assert cell_dict(a) == cell_dict(b)
    assert a.is_occupied([[0.55, 0.05, 0.05]]).tolist() == [True]


def test_hit_beats_a_max_range_miss_in_the_same_voxel() -> None:
    m = OccupancyMap(0.1)
    origin = (0.05, 0.05, 0.05)
    # The first point is beyond max range and clipped into voxel 10; the second hits voxel 10.
    m.insert_point_cloud([[5.0, 0.05, 0.05], [1.04, 0.05, 0.05]], origin, 1.0)
    assert m.logodds_at([[10, 0, 0]]).tolist() == [HIT]


def test_successive_updates_clamp_like_the_original() -> None:
    m = OccupancyMap(0.1)
    origin = (0.05, 0.05, 0.05)
    values = []
    for _ in range(6):
        m.insert_point_cloud([[0.55, 0.05, 0.05]], origin, 30.0)
        values.append(int(m.logodds_at([[5, 0, 0]])[0]))
    # New cells start at 0 (A3), so the sequence is the original's minus its 28 offset.
    assert values == [HIT, 2 * HIT, 3 * HIT, 4 * HIT, CMAX, CMAX]
    assert int(m.logodds_at([[0, 0, 0]])[0]) == max(6 * MISS, CMIN)


def test_no_update_id_aliasing_every_third_scan() -> None:
    # D9: a cell touched every third scan was only updated once in the original.
    m = OccupancyMap(0.1)
    origin = (0.05, 0.05, 0.05)
    for scan in range(9):
        points = [[0.55, 0.05, 0.05]] if scan % 3 == 0 else [[0.05, 0.55, 0.05]]
        m.insert_point_cloud(points, origin, 30.0)
    assert int(m.logodds_at([[5, 0, 0]])[0]) == 3 * HIT


def test_reloaded_map_updates_on_its_first_scan() -> None:
    m = OccupancyMap(0.1)
    origin = (0.05, 0.05, 0.05)
    m.insert_point_cloud([[0.55, 0.05, 0.05]], origin, 30.0)
    again = OccupancyMap.from_bytes(m.to_bytes())
    again.insert_point_cloud([[0.55, 0.05, 0.05]], origin, 30.0)
    assert int(again.logodds_at([[5, 0, 0]])[0]) == 2 * HIT


def test_point_at_exactly_max_range_is_a_miss() -> None:
    m = OccupancyMap(0.1)
    m.insert_point_cloud([[1.0, 0.0, 0.0]], (0.0, 0.0, 0.0), 1.0)
    assert int(m.logodds_at([[10, 0, 0]])[0]) == MISS


def test_classification_and_unknown() -> None:
    m = OccupancyMap(0.1)
    m.insert_point_cloud([[0.55, 0.05, 0.05]], (0.05, 0.05, 0.05), 30.0)
    pts = np.array([[0.55, 0.05, 0.05], [0.25, 0.05, 0.05], [3.0, 3.0, 3.0]])
    assert m.is_occupied(pts).tolist() == [True, False, False]
    assert m.is_free(pts).tolist() == [False, True, False]
    assert m.is_unknown(pts).tolist() == [False, False, True]
    assert m.occupied_voxels().tolist() == [[5, 0, 0]]
    assert sorted(map(tuple, m.free_voxels().tolist())) == [(x, 0, 0) for x in range(5)]
    m.set_cells([[7, 7, 7]], [0])
    # A cell at exactly the threshold is unknown, not occupied (D10).
    assert m.is_unknown([[0.75, 0.75, 0.75]]).tolist() == [True]
    assert m.is_occupied([[0.75, 0.75, 0.75]]).tolist() == [False]


def test_nonfinite_points_are_dropped_and_counted() -> None:
    m = OccupancyMap(0.1)
    pts = np.array([[0.55, 0.05, 0.05], [np.nan, 0, 0], [np.inf, 1, 1], [0, -np.inf, 0]])
    m.insert_point_cloud(pts, (0.05, 0.05, 0.05), 30.0)
    assert m.dropped_nonfinite_points == 3
    assert m.active_cell_count == 6


@pytest.mark.parametrize(
    ("points", "origin", "max_range", "message"),
    [
        (np.zeros((3, 2)), (0, 0, 0), 1.0, r"shape \(N, 3\)"),
        (np.zeros(3), (0, 0, 0), 1.0, r"shape \(N, 3\)"),
        (np.zeros((3, 3), dtype=np.int64), (0, 0, 0), 1.0, "floating-point"),
        (np.zeros((3, 3)), (0, np.nan, 0), 1.0, "origin must be 3 finite"),
        (np.zeros((3, 3)), (0, 0), 1.0, "origin must be 3 finite"),
        (np.zeros((3, 3)), (0, 0, 0), 0.0, "max_range must be a positive"),
        (np.zeros((3, 3)), (0, 0, 0), -1.0, "max_range must be a positive"),
        (np.zeros((3, 3)), (0, 0, 0), math.inf, "max_range must be a positive"),
        (np.zeros((3, 3)), (1e12, 0, 0), 5.0, "int32 voxel range"),
    ],
)
def test_bad_input_is_a_clear_value_error(
    points: np.ndarray, origin: tuple[float, ...], max_range: float, message: str
) -> None:
    m = OccupancyMap(0.1)
    with pytest.raises(ValueError, match=message):
        m.insert_point_cloud(points, origin, max_range)
    assert m.active_cell_count == 0


@pytest.mark.parametrize("resolution", [0.0, -0.1, math.nan, math.inf])
def test_bad_resolution(resolution: float) -> None:
    with pytest.raises(ValueError, match="resolution must be a positive"):
        OccupancyMap(resolution)


def test_empty_cloud_is_fine() -> None:
    m = OccupancyMap(0.1)
    m.insert_point_cloud(np.zeros((0, 3)), (0, 0, 0), 5.0)
    assert m.active_cell_count == 0


def test_voxel_index_uses_the_reciprocal_like_the_original() -> None:
    m = OccupancyMap(0.05)
    got = m.voxel_from_point([[2.5, -2.5, 0.049999], [-0.0001, 0.1, 0.15]])
    assert got.tolist() == [[50, -50, 0], [-1, 2, 3]]
    assert OccupancyMap(0.1).voxel_from_point([[0.3, 0.5, 1.0]]).tolist() == [[3, 5, 10]]
    np.testing.assert_allclose(m.point_from_voxel([[0, -1, 2]]), [[0.025, -0.025, 0.125]])
    np.testing.assert_allclose(m.corner_from_voxel([[0, -1, 2]]), [[0.0, -0.05, 0.1]])


def test_stats_like_the_original() -> None:
    m = OccupancyMap(0.1)
    m.insert_point_cloud([[0.55, 0.05, 0.05], [9.0, 0.05, 0.05]], (0.05, 0.05, 0.05), 1.0)
    quick = m.stats()
    assert quick.total_active_cells == m.active_cell_count == 11
    assert (quick.hit_points_added, quick.miss_points_added, quick.total_insertions) == (1, 1, 2)
    assert quick.has_data and not quick.full and quick.occupied_cells == 0
    full = m.stats(full=True)
    assert full.occupied_cells == 1 and full.free_cells == 10 and full.unknown_cells == 0
    assert full.min_coord == (0, 0, 0) and full.max_coord == (10, 0, 0)
    assert full.max_logodds == HIT and full.min_logodds == MISS
    assert full.mean_logodds == int((HIT + 10 * MISS) / 11)
    assert full.occupancy_ratio == pytest.approx(1 / 11)
    assert full.exploration_ratio == 1.0
    assert full.total_memory_bytes > 0


def test_memory_grows_with_observed_space_only() -> None:
    m = OccupancyMap(0.1)
    empty = m.memory_usage_bytes
    m.insert_point_cloud([[0.55, 0.05, 0.05]], (0.05, 0.05, 0.05), 30.0)
    one_block = m.memory_usage_bytes
    assert one_block > empty
    assert m.allocated_voxel_count == 512
    assert one_block / m.allocated_voxel_count <= 5.0 + empty / 512


def test_file_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    m = OccupancyMap(0.05)
    rng = np.random.default_rng(3)
    m.insert_point_cloud(rng.uniform(-3, 3, (500, 3)), (0.1, -0.2, 0.3), 4.0)
    path = tmp_path / "map.bonxai"
    m.save(path)
    again = OccupancyMap.load(path)
    assert again.resolution == 0.05
    assert cell_dict(again) == cell_dict(m)
    assert again.to_bytes() == m.to_bytes() == path.read_bytes()
    assert not list(tmp_path.glob(".*tmp*"))


def test_huge_coordinates_work() -> None:
    m = OccupancyMap(1.0)
    origin = (2.0**31 - 20.5, -(2.0**31) + 3.5, 0.5)
    m.insert_point_cloud([[origin[0] + 10, origin[1] + 2, 0.5]], origin, 30.0)
    assert m.occupied_voxels().tolist() == [[2**31 - 11, -(2**31) + 5, 0]]


def test_grid_growth_and_block_removal_keep_the_table_consistent() -> None:
    m = OccupancyMap(0.1)
    rng = np.random.default_rng(7)
    for _ in range(5):
        m.insert_point_cloud(rng.uniform(-20, 20, (400, 3)), (0.0, 0.0, 0.0), 30.0)
    before = cell_dict(m)
    lo, hi = np.array([-50, -50, -50]), np.array([30, 200, 200])
    removed = m.grid.take_box(lo, hi, remove=True)[1].shape[0]
    expected = {v: x for v, x in before.items() if not all(lo[i] <= v[i] < hi[i] for i in range(3))}
    assert removed == len(before) - len(expected)
    assert cell_dict(m) == expected
    assert m.active_cell_count == len(expected)
    # Every remaining cell is still found through the hash table.
    voxels = np.array(list(expected), dtype=np.int32)
    assert m.logodds_at(voxels).tolist() == list(expected.values())
    # And removed ones are gone.
    gone = np.array([v for v in before if v not in expected][:200], dtype=np.int32)
    assert not m.is_occupied((gone + 0.5) * 0.1).any()
    assert (m.logodds_at(gone) == 0).all()


point = st.tuples(*[st.floats(-3.0, 3.0, allow_nan=False, width=64)] * 3)


@pytest.fixture(params=["serial", "two_threads"])
def marking(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a test with the serial ray marking and with the two-thread marking forced on."""
    if request.param == "two_threads":
        monkeypatch.setattr(scan_module, "_PARALLEL_MIN_RAYS", 1)
    else:
        monkeypatch.setattr(scan_module, "_PARALLEL_MIN_RAYS", 2**62)
    return str(request.param)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    scans=st.lists(st.lists(point, min_size=0, max_size=25), min_size=1, max_size=4),
    origin=point,
    max_range=st.floats(0.3, 4.0),
    resolution=st.sampled_from([0.05, 0.1, 0.3, 0.25]),
)
def test_kernels_match_the_python_oracle_cell_by_cell(
    marking: str,
    scans: list[list[tuple[float, float, float]]],
    origin: tuple[float, float, float],
    max_range: float,
    resolution: float,
) -> None:
    m = OccupancyMap(resolution)
    expected: dict[tuple[int, int, int], int] = {}
    for points in scans:
        array = np.array(points, dtype=np.float64).reshape(-1, 3)
        m.insert_point_cloud(array, origin, max_range)
        oracle.insert(expected, points, origin, max_range, resolution, HIT, MISS, CMIN, CMAX)
    assert cell_dict(m) == expected
    assert m.active_cell_count == len(expected)


def test_two_thread_marking_gives_the_serial_result_on_a_large_scan(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(20000, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    points = directions * rng.uniform(0.5, 12.0, (20000, 1))
    results = []
    for threshold in (2**62, 1):  # serial, then two threads
        monkeypatch.setattr(scan_module, "_PARALLEL_MIN_RAYS", threshold)
        m = OccupancyMap(0.1)
        for shift in (0.0, 0.3, 0.0):  # cold scan (new blocks), partly warm, fully warm
            m.insert_point_cloud(points + shift, (0.05, 0.05, 0.05), 10.0)
        assert m.last_result is not None
        results.append((cell_dict(m), m.active_cell_count, m.last_result.changed_cells))
    assert results[0] == results[1]
    assert results[0][1] > 100_000
