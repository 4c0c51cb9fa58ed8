"""Bonxai's core: sparse voxel grid, log-odds occupancy, ray walk and file format.

No files (except ``OccupancyMap.save``/``load``), no threads, no clocks.
"""

from __future__ import annotations

from rolling_bonxai.grid.logodds import LOGODDS_SCALE, OccupancyOptions, logodds, probability
from rolling_bonxai.grid.occupancy import OccupancyMap, OccupancyStats
from rolling_bonxai.grid.rays import ray_voxels
from rolling_bonxai.grid.scan import ChunkFilter, ScanResult
from rolling_bonxai.grid.voxel_grid import VoxelGrid
from rolling_bonxai.grid.warmup import warmup

__all__ = [
    "LOGODDS_SCALE",
    "ChunkFilter",
    "OccupancyMap",
    "OccupancyOptions",
    "OccupancyStats",
    "ScanResult",
    "VoxelGrid",
    "logodds",
    "probability",
    "ray_voxels",
    "warmup",
]
