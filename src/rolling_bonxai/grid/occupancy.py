"""``OccupancyMap``: a single probabilistic occupancy grid (Bonxai's ``OccupancyMap``).

Log-odds are int32 fixed point (scale 1e6). A voxel never observed has no cell (unknown);
a new cell starts at 0 (SPEC A3). occupied <=> logodds > threshold, free <=> logodds <
threshold, unknown <=> no cell or logodds == threshold.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rolling_bonxai._atomic import write_atomic
from rolling_bonxai.grid import bonxai_format
from rolling_bonxai.grid.logodds import OccupancyOptions
from rolling_bonxai.grid.scan import (
    ChunkFilter,
    ScanResult,
    apply_scan,
    as_points,
    scan_endpoints,
    voxels_from_points,
)
from rolling_bonxai.grid.voxel_grid import BoxBlocks, VoxelGrid

__all__ = ["OccupancyMap", "OccupancyStats", "check_resolution"]


@dataclass(frozen=True, slots=True)
class OccupancyStats:
    """Statistics in the original's shape (C §2.7); expensive fields are 0 unless ``full``.

    Memory is in bytes; coordinates are voxel indices; log-odds are fixed point.
    """

    total_memory_bytes: int
    grid_memory_bytes: int
    total_active_cells: int
    total_insertions: int
    hit_points_added: int
    miss_points_added: int
    dropped_nonfinite_points: int
    has_data: bool
    full: bool = False
    occupied_cells: int = 0
    free_cells: int = 0
    unknown_cells: int = 0
    min_coord: tuple[int, int, int] = (0, 0, 0)
    max_coord: tuple[int, int, int] = (0, 0, 0)
    min_logodds: int = 0
    max_logodds: int = 0
    mean_logodds: int = 0
    occupancy_ratio: float = 0.0
    exploration_ratio: float = 0.0


def check_resolution(resolution: float) -> float:
    """Return ``resolution`` as float if it is a positive finite number of metres."""
    if not (isinstance(resolution, int | float) and math.isfinite(resolution) and resolution > 0):
        raise ValueError(
            f"resolution must be a positive finite number of metres, got {resolution!r}"
        )
    return float(resolution)


class OccupancyMap:
    """A sparse log-odds occupancy grid with Bonxai's sensor model and file format.

    Args:
        resolution: voxel edge length, metres.
        options: sensor model (probabilities); defaults to the original's.
        append_rows: new blocks never take the rows of removed ones; the owner closes the
            gaps with ``grid.compact`` (see :class:`VoxelGrid`).
    """

    def __init__(
        self,
        resolution: float,
        options: OccupancyOptions | None = None,
        *,
        append_rows: bool = False,
    ) -> None:
        self._resolution = check_resolution(resolution)
        self._inv_resolution = 1.0 / self._resolution
        self._options = options if options is not None else OccupancyOptions()
        self._grid = VoxelGrid(append_rows=append_rows)
        self._scan_id = 0
        self._hit_points_added = 0
        self._miss_points_added = 0
        self._dropped_nonfinite = 0
        self.last_result: ScanResult | None = None

    # --------------------------------------------------------------- properties
    @property
    def resolution(self) -> float:
        """Voxel edge length, metres."""
        return self._resolution

    @property
    def options(self) -> OccupancyOptions:
        """The sensor model."""
        return self._options

    @property
    def grid(self) -> VoxelGrid:
        """The underlying sparse grid (for the rolling map and tools)."""
        return self._grid

    @property
    def active_cell_count(self) -> int:
        """Number of cells that exist (observed voxels)."""
        return self._grid.cell_count

    @property
    def allocated_voxel_count(self) -> int:
        """Voxel slots in allocated 8^3 blocks."""
        return self._grid.allocated_voxel_count

    @property
    def memory_usage_bytes(self) -> int:
        """Bytes used by allocated blocks and the hash table."""
        return self._grid.memory_usage_bytes

    @property
    def dropped_nonfinite_points(self) -> int:
        """Points dropped so far because a coordinate was NaN or infinite."""
        return self._dropped_nonfinite

    # --------------------------------------------------------------- conversions
    def voxel_from_point(self, points: ArrayLike) -> NDArray[np.int32]:
        """(N, 3) int32 voxel index of each (N, 3) point (metres): floor(p * (1 / resolution))."""
        return voxels_from_points(as_points(points), self._inv_resolution)

    def point_from_voxel(self, voxels: ArrayLike) -> NDArray[np.float64]:
        """(N, 3) metric centre of each voxel: (i + 0.5) * resolution."""
        return (np.asarray(voxels, dtype=np.float64) + 0.5) * self._resolution

    def corner_from_voxel(self, voxels: ArrayLike) -> NDArray[np.float64]:
        """(N, 3) metric minimum corner of each voxel: i * resolution (Bonxai's coordToPos)."""
        return np.asarray(voxels, dtype=np.float64) * self._resolution

    # ------------------------------------------------------------------ updates
    def insert_point_cloud(
        self,
        points: ArrayLike,
        origin: ArrayLike,
        max_range: float,
        *,
        chunk_filter: ChunkFilter | None = None,
    ) -> None:
        """Integrate one scan: hit endpoints, then max-range misses, then free rays.

        Args:
            points: (N, 3) float points in the map frame, metres; NaN/Inf rows are dropped
                and counted in ``dropped_nonfinite_points``.
            origin: (3,) sensor position in the map frame, metres.
            max_range: metres; points at or beyond it are clipped and become misses.
            chunk_filter: restrict updates to active chunks (used by the rolling map).
        """
        scan = scan_endpoints(points, origin, max_range, self._inv_resolution)
        self._scan_id += 1
        self.last_result = apply_scan(self._grid, scan, self._scan_id, self._options, chunk_filter)
        self._hit_points_added += scan.n_hits
        self._miss_points_added += scan.n_misses
        self._dropped_nonfinite += scan.n_nonfinite

    # ------------------------------------------------------------------ queries
    def logodds_at(self, voxels: ArrayLike) -> NDArray[np.int32]:
        """(N,) int32 log-odds of each (N, 3) voxel; 0 where unknown."""
        return self._grid.lookup(_as_voxels(voxels))[0]

    def _classify(self, points: ArrayLike) -> tuple[NDArray[np.int32], NDArray[np.bool_]]:
        return self._grid.lookup(self.voxel_from_point(points))

    def is_occupied(self, points: ArrayLike) -> NDArray[np.bool_]:
        """(N,) bool: the voxel of each (N, 3) point (metres) is occupied."""
        values, exists = self._classify(points)
        return exists & (values > self._options.threshold_logodds)

    def is_free(self, points: ArrayLike) -> NDArray[np.bool_]:
        """(N,) bool: the voxel of each (N, 3) point (metres) is free."""
        values, exists = self._classify(points)
        return exists & (values < self._options.threshold_logodds)

    def is_unknown(self, points: ArrayLike) -> NDArray[np.bool_]:
        """(N,) bool: the voxel of each point has no cell or sits exactly at the threshold."""
        values, exists = self._classify(points)
        unknown: NDArray[np.bool_] = ~exists | (values == self._options.threshold_logodds)
        return unknown

    def cells(self) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """Every existing cell: (K, 3) int32 voxels and (K,) int32 log-odds."""
        return self._grid.cells()

    def occupied_voxels(self) -> NDArray[np.int32]:
        """(K, 3) int32 voxels whose log-odds exceed the threshold."""
        return self._grid.cells(min_logodds=self._options.threshold_logodds + 1)[0]

    def free_voxels(self) -> NDArray[np.int32]:
        """(K, 3) int32 voxels whose log-odds are below the threshold."""
        return self._grid.cells(max_logodds=self._options.threshold_logodds - 1)[0]

    def set_cells(self, voxels: ArrayLike, logodds: ArrayLike) -> None:
        """Create or overwrite cells: (K, 3) voxels with (K,) int32 log-odds."""
        vox = _as_voxels(voxels)
        values = np.ascontiguousarray(logodds, dtype=np.int32).reshape(-1)
        if values.shape[0] != vox.shape[0]:
            raise ValueError(f"{vox.shape[0]} voxels but {values.shape[0]} log-odds values")
        self._grid.set_cells(vox, values)

    def set_blocks(self, blocks: BoxBlocks) -> None:
        """Create or overwrite the cells of block rows (a chunk loaded from disk)."""
        self._grid.set_blocks(blocks)

    # -------------------------------------------------------------------- stats
    def stats(self, full: bool = False) -> OccupancyStats:
        """Counts and memory (O(1)); with ``full`` also classes, bounds and log-odds summary."""
        quick = OccupancyStats(
            total_memory_bytes=self.memory_usage_bytes,
            grid_memory_bytes=self.memory_usage_bytes,
            total_active_cells=self.active_cell_count,
            total_insertions=self._hit_points_added + self._miss_points_added,
            hit_points_added=self._hit_points_added,
            miss_points_added=self._miss_points_added,
            dropped_nonfinite_points=self._dropped_nonfinite,
            has_data=self.active_cell_count > 0,
        )
        if not full or not quick.has_data:
            return quick
        voxels, values = self.cells()
        return summarize_cells(quick, voxels, values, self._options.threshold_logodds)

    # ---------------------------------------------------------------------- I/O
    def to_bytes(self) -> bytes:
        """The map in Bonxai's binary format (``update_id`` written as 0)."""
        voxels, values = self.cells()
        return bonxai_format.encode_cells(voxels, values, self._resolution)

    @classmethod
    def from_bytes(
        cls, data: bytes | bytearray | memoryview, options: OccupancyOptions | None = None
    ) -> OccupancyMap:
        """Read a map written by ``to_bytes`` or by C++ Bonxai (``update_id`` ignored).

        Raises:
            ChunkFormatError: if the buffer is not a valid CellOcc grid.
        """
        decoded = bonxai_format.decode_cells(data)
        occupancy = cls(decoded.resolution, options)
        occupancy.set_cells(decoded.voxels, decoded.logodds)
        return occupancy

    def save(self, path: str | Path) -> None:
        """Write the map to ``path`` atomically (temporary file, fsync, rename)."""
        write_atomic(Path(path), self.to_bytes())

    @classmethod
    def load(cls, path: str | Path, options: OccupancyOptions | None = None) -> OccupancyMap:
        """Read a map file written by ``save`` or by C++ Bonxai."""
        data = Path(path).read_bytes()
        decoded = bonxai_format.decode_cells(data, source=str(path))
        occupancy = cls(decoded.resolution, options)
        occupancy.set_cells(decoded.voxels, decoded.logodds)
        return occupancy


def summarize_cells(
    quick: OccupancyStats, voxels: NDArray[np.int32], values: NDArray[np.int32], threshold: int
) -> OccupancyStats:
    """Add the expensive fields of C §2.7 to ``quick`` from all cells."""
    occupied = int(np.count_nonzero(values > threshold))
    free = int(np.count_nonzero(values < threshold))
    total = int(values.shape[0])
    lo = voxels.min(axis=0)
    hi = voxels.max(axis=0)
    observed = occupied + free
    total_sum = int(values.astype(np.int64).sum())
    mean = abs(total_sum) // total if total else 0  # int64 division truncates toward zero
    mean = -mean if total_sum < 0 else mean
    return dataclasses.replace(
        quick,
        full=True,
        occupied_cells=occupied,
        free_cells=free,
        unknown_cells=total - observed,
        min_coord=(int(lo[0]), int(lo[1]), int(lo[2])),
        max_coord=(int(hi[0]), int(hi[1]), int(hi[2])),
        min_logodds=int(values.min()),
        max_logodds=int(values.max()),
        mean_logodds=mean,
        occupancy_ratio=occupied / observed if observed else 0.0,
        exploration_ratio=observed / total if total else 0.0,
    )


def _as_voxels(voxels: ArrayLike) -> NDArray[np.int32]:
    array = np.asarray(voxels)
    if array.ndim == 1 and array.shape[0] == 3:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"voxels must have shape (N, 3), got {array.shape}")
    if array.dtype.kind not in "iu":
        raise ValueError(f"voxels must be an integer array, got dtype {array.dtype}")
    if array.size and (array.min() < -(2**31) or array.max() >= 2**31):
        raise ValueError("voxel index outside the int32 range")
    return np.ascontiguousarray(array, dtype=np.int32)
