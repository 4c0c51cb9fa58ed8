"""ServerCore: the node's callback and outputs without transport."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rolling_bonxai.pipeline import ChunkMarkersOut, Frame, ServerCore
from rolling_bonxai.pipeline.outputs import (
    ChunkStatsOut,
    OccupiedVoxelsOut,
    QuickStatsOut,
    RollingStateOut,
)
from rolling_bonxai.rolling_map import RollingOccupancyMap
from tests.conftest import rolling_params
from tests.pipeline.scenes import loop_poses, sensor_points


def _sorted_cells(voxels: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort((voxels[:, 2], voxels[:, 1], voxels[:, 0]))
    return voxels[order], values[order]


def test_a_frame_with_a_pose_maps_like_the_api_on_transformed_points() -> None:
    params = rolling_params(None, radius=2)
    poses = loop_poses(12)
    # Deterministic: without a store, evicted chunks leave memory as fast as each scan's
    # time budget allows, so two live maps may hold different deactivated chunks.
    with (
        ServerCore(params, deterministic=True) as core,
        RollingOccupancyMap(params, deterministic=True) as direct,
    ):
        for i, pose in enumerate(poses):
            points = sensor_points(pose, i)
            result = core.on_frame(Frame(points, "sensor", i, pose))
            assert result.status == "mapped"
            direct.insert_point_cloud(points @ pose[:3, :3].T + pose[:3, 3], pose[:3, 3])
        got = _sorted_cells(*core.map.cells())
        want = _sorted_cells(*direct.cells())
    assert got[0].shape[0] > 1000
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert core.counters.clouds == core.counters.clouds_mapped == len(poses)


def test_a_cloud_in_the_map_frame_needs_no_transform_and_counts_its_points() -> None:
    params = rolling_params(None, overrides={"occupancy.occupancy_max_z": 0.5})
    points = np.array([[1.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [1.0, 1.0, 2.0], [0.0, 1.0, 0.2]])
    with ServerCore(params) as core:
        result = core.on_frame(Frame(points, params.frame_id, 0))
    assert result.status == "mapped"
    assert result.map_from_sensor is not None
    np.testing.assert_array_equal(result.map_from_sensor, np.eye(4))
    counters = core.counters
    assert (counters.points, counters.points_nonfinite, counters.points_outside_z) == (4, 1, 1)


def test_a_non_finite_pose_is_a_tf_failure_and_changes_nothing() -> None:
    pose = np.eye(4)
    pose[0, 3] = np.nan
    with ServerCore(rolling_params(None)) as core:
        result = core.on_frame(Frame(np.ones((3, 3)), "sensor", 0, pose))
        assert result.status == "tf_failed"
        assert core.map.cells()[0].shape[0] == 0
    assert core.counters.tf_failures == 1
    assert core.counters.clouds_mapped == 0


def test_outputs_follow_the_stats_rate_and_the_one_second_marker_period() -> None:
    params = rolling_params(None, overrides={"stats.publish_rate": 4.0})
    with ServerCore(params) as core:
        core.on_frame(Frame(sensor_points(np.eye(4), 0), "sensor", 0, np.eye(4)))
        first = core.outputs_due(0)
        assert {type(o) for o in first} == {
            ChunkStatsOut,
            QuickStatsOut,
            OccupiedVoxelsOut,
            ChunkMarkersOut,
            RollingStateOut,
        }
        assert core.outputs_due(200_000_000) == []
        stats_only = core.outputs_due(250_000_000)
        assert {type(o) for o in stats_only} == {ChunkStatsOut, QuickStatsOut, OccupiedVoxelsOut}
        assert {type(o) for o in core.outputs_due(1_000_000_000)} >= {ChunkMarkersOut}


def test_no_stats_when_disabled_but_markers_still_come() -> None:
    params = rolling_params(None, overrides={"stats.enable_stats": False})
    with ServerCore(params) as core:
        kinds = {type(o) for o in core.outputs_due(0)}
    assert kinds == {ChunkMarkersOut, RollingStateOut}


def test_occupied_voxels_are_centres_coloured_and_markers_have_every_status(
    store_root: Path,
) -> None:
    params = rolling_params(store_root, radius=1)
    with ServerCore(params) as core:
        pose = np.eye(4)
        core.on_frame(Frame(sensor_points(pose, 0), "sensor", 0, pose))
        voxels = core.map.occupied_voxels()
        out = core.occupied_voxels(5)
        centres = (voxels + 0.5) * core.map.resolution
        np.testing.assert_allclose(out.points_m, centres.astype(np.float32))
        assert out.rgb.shape == (voxels.shape[0], 3)
        assert out.rgb.dtype == np.uint8
        assert len({tuple(c) for c in out.rgb.tolist()}) > 1  # coloured by height
        markers = core.chunk_markers(5)
        statuses = {b.status for b in markers.boxes}
        assert statuses == {"dirty", "clean"}
        assert len(markers.boxes) == 27
        core.map.flush()
        # jump far away and back: loads of saved chunks are pending until merged
        far = np.eye(4)
        far[0, 3] = 50.0
        core.on_frame(Frame(np.zeros((0, 3)), "sensor", 1, far))
        core.on_frame(Frame(np.zeros((0, 3)), "sensor", 2, pose))
        pending = [b for b in core.chunk_markers(6).boxes if b.status == "pending"]
        assert {b.key for b in pending} == set(core.map.pending_chunks())


def test_clean_memory_frees_memory_and_marks_nothing_dirty(store_root: Path) -> None:
    params = rolling_params(store_root, radius=1)
    with ServerCore(params) as core:
        for i, pose in enumerate(loop_poses(10)):
            core.on_frame(Frame(sensor_points(pose, i), "sensor", i, pose))
        core.map.flush()
        cells_before = _sorted_cells(*core.map.cells())
        reserved_before = core.map._map.grid.reserved_bytes
        ok, message = core.clean_memory()
        assert ok
        assert "released" in message
        assert core.map.dirty_chunks() == []
        assert core.map._map.grid.reserved_bytes < reserved_before
        cells_after = _sorted_cells(*core.map.cells())
        np.testing.assert_array_equal(cells_before[0], cells_after[0])
        np.testing.assert_array_equal(cells_before[1], cells_after[1])
        # mapping goes on after the arrays were shrunk
        core.on_frame(Frame(sensor_points(np.eye(4), 99), "sensor", 99, np.eye(4)))
        assert core.counters.clouds_mapped == 11
