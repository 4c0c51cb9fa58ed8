"""The update's table of active chunks follows every chunk that comes or goes.

The table is built once with a margin and then kept in step entry by entry: a chunk loaded
from disk after a move must take points at once, a chunk left behind must not.
Chunks of 1.6 m (16 voxels of 0.1 m), radius 1; chunk 0 spans [-0.8, 0.8) m per axis.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rolling_bonxai import RollingOccupancyMap
from tests.conftest import rolling_params

INTO_CHUNK_1 = np.array([2.0, 0.0, 0.0])  # 1.2 m past the face at 0.8 m: the window moves


def blob(centre: tuple[float, float, float], n: int = 50) -> np.ndarray:
    """(n, 3) points within 0.2 m of ``centre``."""
    rng = np.random.default_rng(0)
    points: np.ndarray = np.asarray(centre, dtype=np.float64) + rng.uniform(-0.2, 0.2, (n, 3))
    return points


def test_a_chunk_loaded_after_a_move_takes_points_at_once(store_root: Path) -> None:
    params = rolling_params(store_root)
    with RollingOccupancyMap(params, deterministic=True) as first:
        sensor = np.array([3.2, 0.0, 0.0])  # chunk 2
        first.insert_point_cloud(blob((3.2, 0.5, 0.0)), sensor)
        assert (2, 0, 0) in first.dirty_chunks()
    with RollingOccupancyMap(params, deterministic=True) as rm:
        rm.insert_point_cloud(blob((0.0, 0.5, 0.0)), np.zeros(3))  # window: chunks -1 .. 1
        assert (2, 0, 0) not in rm.active_chunks()
        stats = rm.insert_point_cloud(blob((3.0, 0.0, 0.0)), INTO_CHUNK_1)
        assert stats.transition
        assert stats.chunks_loaded >= 1  # chunk 2, from the first session's file
        assert (2, 0, 0) in rm.active_chunks()
        assert stats.dropped_points == 0


def test_a_chunk_left_behind_takes_no_more_points(store_root: Path) -> None:
    with RollingOccupancyMap(rolling_params(store_root), deterministic=True) as rm:
        rm.insert_point_cloud(blob((0.0, 0.5, 0.0)), np.zeros(3))
        assert (-1, 0, 0) in rm.active_chunks()
        rm.insert_point_cloud(np.zeros((0, 3)), INTO_CHUNK_1)  # window: chunks 0 .. 2
        assert (-1, 0, 0) not in rm.active_chunks()
        points = blob((-1.5, 0.0, 0.0))  # chunk -1
        stats = rm.insert_point_cloud(points, INTO_CHUNK_1)
        assert stats.dropped_points == len(points)


def test_a_chunk_flushed_clean_is_dirty_again_once_touched(store_root: Path) -> None:
    """The table keeps each chunk's dirty flag; a flush must clear it there too."""
    with RollingOccupancyMap(rolling_params(store_root), deterministic=True) as rm:
        rm.insert_point_cloud(blob((0.0, 0.5, 0.0)), np.zeros(3))
        assert (0, 0, 0) in rm.dirty_chunks()
        assert rm.flush()
        assert rm.dirty_chunks() == []
        rm.insert_point_cloud(blob((0.0, -0.5, 0.0)), np.zeros(3))
        assert (0, 0, 0) in rm.dirty_chunks()


def test_touched_marks_do_not_outlive_their_scan(store_root: Path) -> None:
    """The table is kept from scan to scan: a scan that touches nothing dirties nothing."""
    with RollingOccupancyMap(rolling_params(store_root), deterministic=True) as rm:
        rm.insert_point_cloud(blob((0.0, 0.5, 0.0)), np.zeros(3))
        assert rm.flush()
        rm.insert_point_cloud(np.zeros((0, 3)), np.zeros(3))
        assert rm.dirty_chunks() == []


def test_a_rebuilt_table_takes_the_chunks_flags(store_root: Path) -> None:
    """A jump past the table's margin rebuilds it from the active chunks and their flags."""
    far = np.array([40.0, 0.0, 0.0])  # chunk 25: outside the first table
    with RollingOccupancyMap(rolling_params(store_root), deterministic=True) as rm:
        rm.insert_point_cloud(blob((40.0, 0.5, 0.0)), far)
        assert rm.flush()
        rm.insert_point_cloud(blob((40.0, -0.5, 0.0)), far)  # chunk 25 dirty again
        rm.insert_point_cloud(np.zeros((0, 3)), np.zeros(3))  # jump back: table rebuilt
        rm.insert_point_cloud(np.zeros((0, 3)), far)  # and again, chunk 25 loads clean
        rm.insert_point_cloud(blob((40.0, 0.5, 0.3)), far)
        assert (25, 0, 0) in rm.dirty_chunks()


def test_a_scan_to_its_full_range_marks_every_chunk_it_changed(store_root: Path) -> None:
    """Only the part of the table a scan can reach is read for its touched marks: rays to
    their full range in 26 directions, from sensors near chunk faces, still make every chunk
    whose cells they changed dirty, and leave no mark behind."""
    range_m = 3.3  # the window (radius 3: 11.2 m) reaches past it
    overrides: dict[str, object] = {"sensor_model.max_range": range_m}
    steps = np.array([(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)])
    steps = steps[np.any(steps != 0, axis=1)]
    directions = steps / np.linalg.norm(steps, axis=1)[:, None]
    params = rolling_params(store_root, radius=3, overrides=overrides)
    with RollingOccupancyMap(params, deterministic=True) as rm:
        for sensor in ([0.0, 0.0, 0.0], [0.79, -0.79, 0.79], [-0.75, 0.3, -0.79]):
            for scale in (0.999, 1.0, 1.5):  # hits just inside the range, at it, misses past it
                assert rm.flush()
                before = cell_values(rm)
                origin = np.asarray(sensor)
                rm.insert_point_cloud(origin + directions * range_m * scale, origin)
                changed = [v for v, x in cell_values(rm).items() if before.get(v) != x]
                keys = rm.coordinate_system.chunk_from_voxel(np.array(changed)).tolist()
                chunks = {(x, y, z) for x, y, z in keys}
                assert len(chunks) > 20, (sensor, scale)  # the rays reach chunks on every side
                assert chunks <= set(rm.dirty_chunks()), (sensor, scale)
                assert rm._table is not None and not rm._table.dirty.any()


def cell_values(rm: RollingOccupancyMap) -> dict[tuple[int, int, int], int]:
    voxels, values = rm.cells()
    return {(x, y, z): v for (x, y, z), v in zip(voxels.tolist(), values.tolist(), strict=True)}
