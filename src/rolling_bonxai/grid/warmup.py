"""Compile (or load from the cache) every grid kernel before the first real scan."""

from __future__ import annotations

import numpy as np

from rolling_bonxai.grid.occupancy import OccupancyMap
from rolling_bonxai.grid.rays import ray_voxels
from rolling_bonxai.grid.scan import ChunkFilter

__all__ = ["warmup"]


def warmup() -> None:
    """Run every kernel once on a tiny input so later calls do not pay for compilation."""
    points = np.array([[1.0, 0.2, 0.1], [0.1, 3.0, 0.2], [9.0, 0.0, 0.0]])
    occupancy = OccupancyMap(0.5)
    occupancy.insert_point_cloud(points, (0.0, 0.0, 0.0), 5.0)
    chunk_filter = ChunkFilter(
        voxels_per_chunk=4,
        offset=2,
        lut_lo=np.array([-1, -1, -1], dtype=np.int64),
        active=np.ones((3, 3, 3), dtype=np.uint8),
    )
    occupancy.insert_point_cloud(points, (0.0, 0.0, 0.0), 5.0, chunk_filter=chunk_filter)
    occupancy.is_occupied(points)
    voxels, values = occupancy.cells()
    occupancy.set_cells(voxels, values)
    occupancy.grid.clear_box(np.array([0, 0, 0]), np.array([2, 2, 2]))
    ray_voxels((0, 0, 0), (3, 1, 0))
