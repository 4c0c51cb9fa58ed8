"""Turning a point cloud into one occupancy update (SPEC A4, A5).

``scan_endpoints`` validates a cloud and computes its endpoint voxels (hits first, then
max-range misses); ``apply_scan`` runs the update kernel on a ``VoxelGrid``, optionally
restricted to the active chunks of a chunk partition (the rolling map's case).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rolling_bonxai.grid import _kernels as k
from rolling_bonxai.grid._threading import parallel_launch
from rolling_bonxai.grid.logodds import OccupancyOptions
from rolling_bonxai.grid.voxel_grid import VoxelGrid

__all__ = [
    "ChunkFilter",
    "ScanEndpoints",
    "ScanResult",
    "apply_scan",
    "as_points",
    "scan_endpoints",
    "voxels_from_points",
]

_OUTSIDE_INT32 = (
    "point outside the int32 voxel range (|p| / resolution must be < 2^31), or not finite"
)
_PARALLEL_MIN_RAYS = 1024  # below this, marking rays on two threads does not pay
_PREFAULT_ROWS_PER_RAY = 2.0  # before a grid's first block walk: a cold street scan makes 2.1
# The faulting thread's start and join cost the mapping thread about 1 ms here (waking an
# idle vCPU), what faulting ~1,000 rows in costs: below this many new rows it does not pay.
_PREFAULT_MIN_ROWS = 4096
_PREFAULT_MAX_ROWS = 8192  # resident rows beyond the blocks in use: at most ~19 MB


@dataclass(frozen=True, slots=True)
class ScanEndpoints:
    """Endpoint voxels of one cloud.

    Attributes:
        endpoints: (E, 3) int32 voxels; rows ``0 .. n_hits-1`` are hits, the rest misses.
        n_hits: number of hit endpoints.
        origin: (3,) int32 sensor voxel.
        n_nonfinite: points dropped because a coordinate was NaN or infinite.
    """

    endpoints: NDArray[np.int32]
    n_hits: int
    origin: NDArray[np.int32]
    n_nonfinite: int

    @property
    def n_misses(self) -> int:
        """Number of max-range miss endpoints."""
        return int(self.endpoints.shape[0]) - self.n_hits


@dataclass(slots=True)
class ChunkFilter:
    """Restricts an update to the active chunks of a partition into n^3-voxel chunks.

    Chunk c (per axis) owns voxels [c*n - offset, (c+1)*n - offset). ``active`` is a dense
    lookup table of chunks starting at chunk ``lut_lo`` (a nonzero entry is active, whatever
    its value: the caller may keep its own flags there); ``dirty`` receives a 1 for every
    chunk an update touched: one of its endpoint cells changed, or a ray passed one of its
    voxels that is no endpoint of the scan (conservative: a ray through cells already at
    the clamp counts, so a chunk may be saved once more than strictly needed). The marks
    add up over updates until :meth:`take_touched` clears them.
    """

    voxels_per_chunk: int
    offset: int
    lut_lo: NDArray[np.int64]
    active: NDArray[np.uint8]
    dirty: NDArray[np.uint8] = field(init=False)

    def __post_init__(self) -> None:
        self.dirty = np.zeros_like(self.active)

    def dirty_chunks(self) -> list[tuple[int, int, int]]:
        """Chunk keys the updates since the last :meth:`take_touched` touched."""
        flat = np.flatnonzero(self.dirty)
        if not flat.size:
            return []
        keys = np.stack(np.unravel_index(flat, self.dirty.shape), axis=1) + self.lut_lo
        return [(int(x), int(y), int(z)) for x, y, z in keys.tolist()]

    def take_touched(
        self,
        clean_entry: int,
        dirty_entry: int,
        within: tuple[tuple[int, int, int], tuple[int, int, int]] | None = None,
    ) -> list[tuple[int, int, int]]:
        """Keys of the touched chunks whose ``active`` entry was ``clean_entry``.

        Those entries become ``dirty_entry``, and the touched marks (``dirty``) are cleared,
        so the filter can serve the next update. One kernel pass over the table, or over
        the part of it in ``within``: the per-scan bookkeeping of a rolling map.

        Args:
            clean_entry, dirty_entry: ``active`` entries of a clean and a dirty chunk.
            within: (lo, hi) chunk keys, inclusive: where the updates since the last call
                can have touched chunks (a scan's reach). None: the whole table.
        """
        shape = self.active.shape
        box = [(0, size) for size in shape]
        if within is not None:
            origin = self.lut_lo.tolist()
            box = [
                (min(max(lo - o, 0), size), min(max(hi - o + 1, 0), size))
                for lo, hi, o, size in zip(within[0], within[1], origin, shape, strict=True)
            ]
        lo = np.array([start for start, _ in box], dtype=np.int64)
        hi = np.array([end for _, end in box], dtype=np.int64)
        keys = k.take_touched(
            self.active, self.dirty, self.lut_lo, clean_entry, dirty_entry, lo, hi
        )
        return [(x, y, z) for x, y, z in keys.tolist()]


@dataclass(frozen=True, slots=True)
class ScanResult:
    """What one update did.

    Attributes:
        dropped_points: endpoints that fell in inactive chunks (their rays still counted).
        changed_cells: cell updates that created a cell or changed its value.
        ray_voxels: voxels visited along rays inside active space.
    """

    dropped_points: int
    changed_cells: int
    ray_voxels: int


def as_points(points: ArrayLike, name: str = "points") -> NDArray[np.float64]:
    """Check and convert an (N, 3) floating array to C-contiguous float64."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {array.shape}")
    if array.dtype.kind != "f":
        raise ValueError(f"{name} must be a floating-point array, got dtype {array.dtype}")
    return np.ascontiguousarray(array, dtype=np.float64)


def within_heights(
    points: NDArray[np.float64], min_z: float, max_z: float
) -> tuple[NDArray[np.float64], int]:
    """The (N, 3) points with min_z <= z <= max_z (NaN z kept), and how many were dropped.

    One pass when none is dropped (the common case): ``points`` itself comes back.
    """
    dropped = int(k.count_outside_heights(points, float(min_z), float(max_z)))
    if not dropped:
        return points, 0
    z = points[:, 2]
    return points[~((z < min_z) | (z > max_z))], dropped


def voxels_from_points(points: NDArray[np.float64], inv_resolution: float) -> NDArray[np.int32]:
    """floor(p * (1/resolution)) per axis, in float64 (reproduces the C++ indices, A5).

    Raises:
        ValueError: if a point is not finite or its index does not fit in int32.
    """
    scaled = np.floor(points * inv_resolution)
    if scaled.size and not (np.all(scaled >= -k.INT32_LIMIT) and np.all(scaled < k.INT32_LIMIT)):
        raise ValueError(_OUTSIDE_INT32)
    return scaled.astype(np.int32)


def scan_endpoints(
    points: ArrayLike, origin: ArrayLike, max_range: float, inv_resolution: float
) -> ScanEndpoints:
    """Validate a cloud and compute its endpoint voxels.

    Args:
        points: (N, 3) float points in the map frame, metres. Non-finite rows are dropped.
        origin: (3,) sensor position in the map frame, metres.
        max_range: points at distance >= max_range are clipped to it and become misses.
        inv_resolution: 1 / voxel size, 1/m.
    """
    cloud = as_points(points)
    # A copy: a pose's column is strided and may be read-only, and either would make numba
    # compile the kernel again for that layout, in the middle of a first scan.
    sensor = np.array(origin, dtype=np.float64).reshape(-1)
    if sensor.shape != (3,) or not np.all(np.isfinite(sensor)):
        raise ValueError(f"origin must be 3 finite numbers, got {origin!r}")
    if not (np.isfinite(max_range) and max_range > 0):
        raise ValueError(f"max_range must be a positive finite number of metres, got {max_range!r}")
    endpoints, n_hits, n_nonfinite, fits = k.scan_endpoint_voxels(
        cloud, sensor, float(max_range), float(inv_resolution)
    )
    if not fits:
        raise ValueError(_OUTSIDE_INT32)
    origin_voxel = voxels_from_points(sensor[None, :], inv_resolution)[0]
    return ScanEndpoints(endpoints, int(n_hits), origin_voxel, int(n_nonfinite))


def apply_scan(
    grid: VoxelGrid,
    scan: ScanEndpoints,
    scan_id: int,
    options: OccupancyOptions,
    chunk_filter: ChunkFilter | None = None,
) -> ScanResult:
    """Apply one scan to ``grid``: hits, then misses, then free space along every ray.

    Every cell changes at most once per scan and hit endpoints are never carved free by
    other rays of the same scan. ``scan_id`` must be larger than every earlier id used
    with this grid.
    """
    n_end = scan.endpoints.shape[0]
    ray_todo = np.zeros(n_end, dtype=np.uint8)
    progress = np.zeros(4, dtype=np.int64)
    counters = np.zeros(k.N_COUNTERS, dtype=np.int64)
    if chunk_filter is None:
        n, offset = 0, 0
        lut_lo = np.zeros(3, dtype=np.int64)
        active = np.zeros((1, 1, 1), dtype=np.uint8)
        dirty = np.zeros((1, 1, 1), dtype=np.uint8)
    else:
        n, offset = chunk_filter.voxels_per_chunk, chunk_filter.offset
        lut_lo, active, dirty = chunk_filter.lut_lo, chunk_filter.active, chunk_filter.dirty
    box = _unfiltered_box(scan.origin, n, offset, active, lut_lo)
    endpoints = np.ascontiguousarray(scan.endpoints, dtype=np.int32)

    def run_serial(endpoints_only: bool) -> None:
        while not k.insert_scan(
            *grid.kernel_arrays,
            *grid.scan_scratch,
            endpoints,
            scan.n_hits,
            scan.origin,
            ray_todo,
            scan_id,
            options.hit_logodds,
            options.miss_logodds,
            options.clamp_min_logodds,
            options.clamp_max_logodds,
            n,
            offset,
            active,
            lut_lo,
            box,
            dirty,
            progress,
            counters,
            endpoints_only,
        ):
            grid.grow(_blocks_wanted(scan, int(progress[1])))

    shadow_count = np.zeros(1, dtype=np.int64)  # blocks the second marking thread listed
    parallel = n_end >= _PARALLEL_MIN_RAYS and numba.get_num_threads() >= 2
    run_serial(endpoints_only=parallel)
    if parallel:
        k.mark_endpoint_blocks(
            grid.arrays.scan_blocks, progress[3], grid.arrays.shadow_scan, scan_id
        )

        def mark_in_parallel() -> int:
            return _mark_rays_in_parallel(
                grid, endpoints, scan.origin, ray_todo, scan_id, n, offset, active, lut_lo, box,
                dirty, progress, shadow_count,
            )  # fmt: skip

        counters[k.COUNT_RAY_VOXELS] += mark_in_parallel()
        if np.any(ray_todo):  # rays that reached a missing block: create it, mark again
            _create_missing_blocks(grid, scan, endpoints, ray_todo, n, offset, active, lut_lo, box)
            counters[k.COUNT_RAY_VOXELS] += mark_in_parallel()
        run_serial(endpoints_only=False)  # whatever is left (nothing, unless capacity ran out)
    a = grid.arrays
    marked = (
        a.scan_blocks, int(progress[2]), a.shadow_blocks, int(shadow_count[0]),
        a.touched, a.touched_scan, a.endpoint_mask, a.shadow, a.shadow_scan, scan_id,
    )  # fmt: skip
    if chunk_filter is not None:
        k.mark_ray_chunks(*marked, int(progress[3]), a.block_coords, n, offset, lut_lo, dirty)
    with parallel_launch():
        created, changed = k.apply_ray_misses(
            *marked, a.mask, a.logodds, options.miss_logodds, options.clamp_min_logodds
        )
    grid.add_cells(int(created))
    counters[k.COUNT_CHANGED] += changed
    return ScanResult(
        dropped_points=int(counters[k.COUNT_DROPPED]),
        changed_cells=int(counters[k.COUNT_CHANGED]),
        ray_voxels=int(counters[k.COUNT_RAY_VOXELS]),
    )


def _mark_rays_in_parallel(
    grid: VoxelGrid,
    endpoints: NDArray[np.int32],
    origin: NDArray[np.int32],
    ray_todo: NDArray[np.uint8],
    scan_id: int,
    n: int,
    offset: int,
    active: NDArray[np.uint8],
    lut_lo: NDArray[np.int64],
    box: NDArray[np.int64],
    dirty: NDArray[np.uint8],
    progress: NDArray[np.int64],
    shadow_count: NDArray[np.int64],
) -> int:
    """Mark the rays still ``RAY_CAST`` on two threads; returns voxels visited.

    The rays are split so both threads get half of them. The first thread marks
    ``touched``, the second its own ``shadow`` rows, listed in ``shadow_blocks``
    (``shadow_count`` of them: keep it across the calls of one scan, a block's shadow row is
    reset once per scan); ``apply_ray_misses`` reads both. Rays that reach a block that
    does not exist yet are left as they are.
    """
    table, block_coords, logodds, mask, touched, touched_scan, meta = grid.kernel_arrays
    endpoint_mask, scan_blocks = grid.scan_scratch
    shadow, shadow_scan, shadow_blocks = grid.shadow_arrays
    dirty_shadow = np.zeros_like(dirty)
    visited = np.zeros(2, dtype=np.int64)
    todo = np.flatnonzero(ray_todo)
    split = int(todo[todo.shape[0] // 2]) if todo.shape[0] else 0
    with parallel_launch():
        k.mark_rays_two_way(
            table, block_coords, logodds, mask, meta,
            endpoints, origin, ray_todo, split, scan_id, n, offset,
            active, lut_lo, box, dirty, dirty_shadow,
            touched, endpoint_mask, touched_scan, scan_blocks, progress[2:],
            shadow, shadow_scan, shadow_blocks, shadow_count, visited,
        )  # fmt: skip
    dirty |= dirty_shadow
    return int(visited.sum())


def _create_missing_blocks(
    grid: VoxelGrid,
    scan: ScanEndpoints,
    endpoints: NDArray[np.int32],
    ray_todo: NDArray[np.uint8],
    n: int,
    offset: int,
    active: NDArray[np.uint8],
    lut_lo: NDArray[np.int64],
    box: NDArray[np.int64],
) -> None:
    """Create the blocks the rays still to mark need, in the serial pass's order.

    Many new blocks (a first scan, a scan into unmapped space) mean many first writes of
    fresh memory: a second thread faults their pages in meanwhile. The rows of removed
    blocks are resident already and, unless the grid appends rows, are taken first. How
    many blocks to expect per waiting ray is what the grid's last walk made (a drive's
    scans wait on far fewer new blocks than a first scan).
    """
    waiting = int(np.count_nonzero(ray_todo))
    per_ray = grid.walk_blocks_per_ray
    expected = (_PREFAULT_ROWS_PER_RAY if per_ray is None else per_ray) * waiting
    new_rows = int(expected) - grid.reusable_row_count
    faulting: contextlib.AbstractContextManager[None] = contextlib.nullcontext()
    if new_rows >= _PREFAULT_MIN_ROWS:
        faulting = grid.faulting_ahead(min(_PREFAULT_MAX_ROWS, new_rows))
    blocks_before = grid.block_count
    start = 0
    with faulting:
        while True:
            arrays = grid.kernel_arrays
            start = int(k.create_ray_blocks(
                *arrays, endpoints, scan.origin, ray_todo, start, n, offset, active, lut_lo, box
            ))  # fmt: skip
            if start >= endpoints.shape[0]:
                break
            grid.grow(_blocks_wanted(scan, start))
    grid.walk_blocks_per_ray = (grid.block_count - blocks_before) / waiting


def _unfiltered_box(
    origin: NDArray[np.int32],
    n: int,
    offset: int,
    active: NDArray[np.uint8],
    lut_lo: NDArray[np.int64],
) -> NDArray[np.int64]:
    """(6,) voxel box around the sensor voxel in which rays need no chunk test."""
    o = origin.astype(np.int64)
    return np.array(k.active_box(o[0], o[1], o[2], n, offset, active, lut_lo), dtype=np.int64)


def _blocks_wanted(scan: ScanEndpoints, index: int) -> int:
    """Worst case of new blocks for the ray at ``index`` plus slack for the rest."""
    if index >= scan.endpoints.shape[0]:
        return 64
    steps = int(np.abs(scan.endpoints[index].astype(np.int64) - scan.origin).max())
    return steps + 1 + 1024
