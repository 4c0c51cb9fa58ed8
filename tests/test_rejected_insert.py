"""A refused cloud has no side effects: every check runs before the window moves (issue 7)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rolling_bonxai.rolling_map import RollingOccupancyMap
from tests.conftest import ring_scan, rolling_params


def _state(rm: RollingOccupancyMap) -> tuple[object, ...]:
    voxels, values = rm.cells()
    order = np.lexsort(voxels.T[::-1])
    return (
        rm.current_chunk,
        rm.transition_state,
        rm.active_chunks(),
        rm.dirty_chunks(),
        rm.pending_chunks(),
        voxels[order].tobytes(),
        values[order].tobytes(),
        rm.dropped_points,
    )


@pytest.mark.parametrize(
    ("points", "origin", "max_range"),
    [
        (np.zeros((1, 3)), (8.0, 0.0, 0.0), -1.0),  # bad max_range, origin in another chunk
        (np.zeros((1, 3)), (8.0, 0.0, 0.0), float("nan")),
        (np.zeros((1, 3)), (8.0, 0.0, 0.0), float("inf")),
        (np.zeros((1, 3)), (8.0, 0.0, 0.0), "ten"),
        (np.zeros((1, 3)), (1e12, 0.0, 0.0), None),  # origin beyond the int32 voxel range
        (np.array([[-2.2e8, 0.0, 0.0]]), (-2.1e8, 0.0, 0.0), 1e9),  # endpoint beyond int32
        (np.zeros((1, 2)), (8.0, 0.0, 0.0), None),  # bad shape
        (np.zeros((1, 3)), (8.0, np.nan, 0.0), None),  # non-finite origin
    ],
)
def test_a_refused_cloud_changes_nothing(
    store_root: Path, points: np.ndarray, origin: tuple[float, ...], max_range: Any
) -> None:
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        rm.insert_point_cloud(ring_scan(np.zeros(3), 1.0), (0.0, 0.0, 0.0))
        before = _state(rm)
        with pytest.raises(ValueError):
            rm.insert_point_cloud(points, origin, max_range=max_range)
        assert _state(rm) == before
        # The map still works after the refusal.
        rm.insert_point_cloud(ring_scan(np.zeros(3), 1.0, seed=1), (0.0, 0.0, 0.0))


def test_a_numpy_max_range_is_accepted() -> None:
    with RollingOccupancyMap(rolling_params(None)) as rm:
        stats = rm.insert_point_cloud(ring_scan(np.zeros(3), 1.0), (0.0, 0.0, 0.0), np.float32(5))  # type: ignore[arg-type]
        assert stats.changed_cells > 0
