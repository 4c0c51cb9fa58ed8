"""Compile (or load from the cache) every grid kernel before the first real scan."""

from __future__ import annotations

import logging
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.grid import _kernels, _threading
from rolling_bonxai.grid.bonxai_format import decode_cells, encode_blocks, encode_cells
from rolling_bonxai.grid.occupancy import OccupancyMap
from rolling_bonxai.grid.rays import ray_voxels
from rolling_bonxai.grid.scan import _PARALLEL_MIN_RAYS, ChunkFilter
from rolling_bonxai.grid.voxel_grid import BoxBlocks

__all__ = ["warmup"]

log = logging.getLogger(__name__)

_Scalar = TypeVar("_Scalar", bound=np.generic)


def _frozen(array: NDArray[_Scalar]) -> NDArray[_Scalar]:
    """A read-only copy: numba compiles read-only arrays separately, and snapshots are."""
    copy = array.copy()
    copy.flags.writeable = False
    return copy


def warmup() -> None:
    """Run every kernel once on a tiny input so later calls do not pay for compilation.

    Covers the scan update (with and without the chunk filter, serial and two-thread ray
    marking), queries, extraction, eviction, compaction, the Bonxai encoder and decoder,
    for writable and read-only inputs alike (the I/O workers hand read-only arrays around).
    Logs numba's threading layer, known after the first parallel kernel (see
    ``grid._threading``).
    """
    points = np.array([[1.0, 0.2, 0.1], [0.1, 3.0, 0.2], [9.0, 0.0, 0.0]])
    occupancy = OccupancyMap(0.5)
    occupancy.insert_point_cloud(points, (0.0, 0.0, 0.0), 5.0)
    log.info("warmup: numba threading layer %s", _threading.threading_layer())
    chunk_filter = ChunkFilter(
        voxels_per_chunk=4,
        offset=2,
        lut_lo=np.array([-1, -1, -1], dtype=np.int64),
        active=np.ones((3, 3, 3), dtype=np.uint8),
    )
    occupancy.insert_point_cloud(points, (0.0, 0.0, 0.0), 5.0, chunk_filter=chunk_filter)
    chunk_filter.take_touched(1, 2)  # a rolling map's bookkeeping after each update
    # A cloud large enough for the two-thread ray marking, twice (new blocks, then warm).
    many = np.random.default_rng(0).uniform(-4.0, 4.0, (_PARALLEL_MIN_RAYS, 3))
    for _ in range(2):
        occupancy.insert_point_cloud(many, (0.0, 0.0, 0.0), 5.0, chunk_filter=chunk_filter)
    # Rays into new space on two threads, at a finer resolution: they reach missing blocks,
    # which the block walk makes (create_ray_blocks), and the grid's hash table grows.
    directions = np.random.default_rng(1).normal(size=(_PARALLEL_MIN_RAYS, 3))
    sphere = 3.0 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    fine_filter = ChunkFilter(
        voxels_per_chunk=40,
        offset=20,
        lut_lo=np.array([-1, -1, -1], dtype=np.int64),
        active=np.ones((3, 3, 3), dtype=np.uint8),
    )
    for new_space_filter in (None, fine_filter):
        fine = OccupancyMap(0.1)
        fine.insert_point_cloud(sphere, (0.0, 0.0, 0.0), 5.0, chunk_filter=new_space_filter)
    occupancy.is_occupied(points)
    for cloud in (points, _frozen(points)):  # decoded messages are read-only
        _kernels.count_outside_heights(cloud, -1.0, 1.0)  # a rolling map's height band
        _kernels.scan_endpoint_voxels(cloud, np.zeros(3), 5.0, 2.0)
    voxels, values = occupancy.cells()
    for v, x in ((voxels, values), (_frozen(voxels), _frozen(values))):
        occupancy.set_cells(v, x)
        _kernels.count_outside_box(v, np.zeros(3, np.int64), np.full(3, 4, np.int64))
        for data in (encode_cells(v, x, 0.5), bytearray(encode_cells(v[::-1], x[::-1], 0.5))):
            decode_cells(data)
    for v, x in ((voxels, values), (_frozen(voxels), _frozen(values))):
        occupancy.set_blocks(BoxBlocks.from_cells(v, x))  # a load's merge
    lo, hi = np.array([-4, -4, -4]), np.array([4, 4, 4])
    copies = occupancy.grid.copy_box(lo, hi)  # an eviction, and its saver
    encode_blocks(copies.coords, copies.logodds, copies.mask, 0.5)
    copies.cells()
    in_order = occupancy.grid.take_box(lo, hi, remove=False)
    encode_cells(_frozen(in_order[0]), _frozen(in_order[1]), 0.5)  # a snapshot's cells
    occupancy.grid.take_box(lo, hi, remove=True)
    occupancy.set_cells(voxels, values)
    occupancy.grid.remove_box(lo, hi)
    occupancy.grid.remove_box(np.array([-8, -8, -8]), np.array([8, 8, 8]))  # whole blocks
    occupancy.grid.shrink_to_fit()  # moves blocks into the rows the removals freed
    ray_voxels((0, 0, 0), (3, 1, 0))
