"""``VoxelGrid``: Bonxai-style sparse, unbounded voxel storage over numpy arrays.

Cells live in 8^3 blocks (Bonxai's leaves) found through an open-addressing hash table of
block coordinates; any int32 voxel index works and memory is spent only on observed space.
Each cell costs 4 bytes of log-odds plus 4 bits of masks (exists; touched and endpoint in
the current scan; touched by the second marking thread), about 4.6 bytes per allocated voxel
slot with the block's bookkeeping.
The kernels are in ``_kernels.py``; this class owns the arrays, grows them and checks the
arguments once.

Growth allocates with ``np.zeros`` and copies only the used rows, so the spare capacity of
large arrays stays as untouched zero pages (not resident) until blocks are created.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.grid import _kernels as k

__all__ = ["BLOCK_BYTES", "VoxelGrid"]

BLOCK_BYTES = 4 * k.LEAF_CELLS + 8 * k.MASK_WORDS * 4 + 2 * (8 + 4) + 12
"""Bytes per allocated block: log-odds, four masks (exists, touched, endpoint, the second
thread's touched), two scan stamps and scan-list slots, the block coordinate."""

_INITIAL_BLOCKS = 64
_GROWTH = 4  # spare capacity stays untouched zero pages, so a large factor is cheap
_Scalar = TypeVar("_Scalar", bound=np.generic)


class VoxelGrid:
    """Sparse grid of int32 log-odds cells keyed by int32 voxel index."""

    __slots__ = (
        "_block_coords",
        "_endpoint_mask",
        "_logodds",
        "_mask",
        "_meta",
        "_scan_blocks",
        "_shadow",
        "_shadow_blocks",
        "_shadow_scan",
        "_table",
        "_take_values",
        "_take_voxels",
        "_touched",
        "_touched_scan",
    )

    def __init__(self, initial_blocks: int = _INITIAL_BLOCKS) -> None:
        capacity = max(8, int(initial_blocks))
        self._block_coords = np.zeros((capacity, 3), dtype=np.int32)
        self._logodds = np.zeros((capacity, k.LEAF_CELLS), dtype=np.int32)
        self._mask = np.zeros((capacity, k.MASK_WORDS), dtype=np.uint64)
        self._touched = np.zeros((capacity, k.MASK_WORDS), dtype=np.uint64)
        self._touched_scan = np.zeros(capacity, dtype=np.int64)
        self._endpoint_mask = np.zeros((capacity, k.MASK_WORDS), dtype=np.uint64)
        self._scan_blocks = np.zeros(capacity, dtype=np.int32)
        self._shadow = np.zeros((capacity, k.MASK_WORDS), dtype=np.uint64)
        self._shadow_scan = np.zeros(capacity, dtype=np.int64)
        self._shadow_blocks = np.zeros(capacity, dtype=np.int32)
        self._table = np.full((_table_size_for(capacity), 4), k.EMPTY_SLOT, dtype=np.int32)
        self._meta = np.zeros(2, dtype=np.int64)
        # Reused output buffers of ``take_box`` (grown on demand, results are copied out).
        self._take_voxels = np.zeros((0, 3), dtype=np.int32)
        self._take_values = np.zeros(0, dtype=np.int32)

    # ----------------------------------------------------------------- size and memory
    @property
    def block_count(self) -> int:
        """Number of allocated 8^3 blocks."""
        return int(self._meta[k.META_BLOCKS])

    @property
    def cell_count(self) -> int:
        """Number of existing (observed) cells."""
        return int(self._meta[k.META_CELLS])

    @property
    def allocated_voxel_count(self) -> int:
        """Voxel slots in allocated blocks (512 per block)."""
        return self.block_count * k.LEAF_CELLS

    @property
    def memory_usage_bytes(self) -> int:
        """Bytes used by allocated blocks plus the hash table."""
        return self.block_count * BLOCK_BYTES + int(self._table.nbytes)

    @property
    def reserved_bytes(self) -> int:
        """Bytes of all arrays including spare capacity (mostly untouched zero pages)."""
        arrays = (
            self._block_coords,
            self._logodds,
            self._mask,
            self._touched,
            self._touched_scan,
            self._endpoint_mask,
            self._scan_blocks,
            self._shadow,
            self._shadow_scan,
            self._shadow_blocks,
            self._table,
        )
        return sum(int(a.nbytes) for a in arrays)

    @property
    def kernel_arrays(
        self,
    ) -> tuple[
        NDArray[np.int32],
        NDArray[np.int32],
        NDArray[np.int32],
        NDArray[np.uint64],
        NDArray[np.uint64],
        NDArray[np.int64],
        NDArray[np.int64],
    ]:
        """(table, block_coords, logodds, mask, touched, touched_scan, meta) for the kernels."""
        return (
            self._table,
            self._block_coords,
            self._logodds,
            self._mask,
            self._touched,
            self._touched_scan,
            self._meta,
        )

    @property
    def scan_scratch(self) -> tuple[NDArray[np.uint64], NDArray[np.int32]]:
        """(endpoint_mask, scan_blocks) scratch arrays of ``insert_scan``."""
        return self._endpoint_mask, self._scan_blocks

    @property
    def shadow_arrays(self) -> tuple[NDArray[np.uint64], NDArray[np.int64], NDArray[np.int32]]:
        """(shadow, shadow_scan, shadow_blocks): the second ray-marking thread's scratch."""
        return self._shadow, self._shadow_scan, self._shadow_blocks

    @property
    def apply_arrays(
        self,
    ) -> tuple[NDArray[np.uint64], NDArray[np.uint64], NDArray[np.uint64], NDArray[np.int32]]:
        """(touched, endpoint_mask, mask, logodds) for ``apply_ray_misses``."""
        return self._touched, self._endpoint_mask, self._mask, self._logodds

    def add_cells(self, count: int) -> None:
        """Account for ``count`` cells a kernel created outside ``meta``."""
        self._meta[k.META_CELLS] += count

    def grow(self, extra_blocks: int) -> None:
        """Make room for at least ``extra_blocks`` more blocks (amortised geometric growth)."""
        needed = self.block_count + int(extra_blocks)
        capacity = self._block_coords.shape[0]
        if needed > capacity:
            new_capacity = max(needed, capacity * _GROWTH)
            used = self.block_count
            self._block_coords = _regrow(self._block_coords, new_capacity, used)
            self._logodds = _regrow(self._logodds, new_capacity, used)
            self._mask = _regrow(self._mask, new_capacity, used)
            self._touched = _regrow(self._touched, new_capacity, used)
            self._touched_scan = _regrow(self._touched_scan, new_capacity, used)
            self._endpoint_mask = _regrow(self._endpoint_mask, new_capacity, used)
            self._scan_blocks = _regrow(self._scan_blocks, new_capacity, used)
            self._shadow = _regrow(self._shadow, new_capacity, used)
            self._shadow_scan = _regrow(self._shadow_scan, new_capacity, used)
            self._shadow_blocks = _regrow(self._shadow_blocks, new_capacity, used)
        table_size = _table_size_for(needed)
        if table_size > self._table.shape[0]:
            self._table = np.full(
                (max(table_size, 2 * self._table.shape[0]), 4), k.EMPTY_SLOT, dtype=np.int32
            )
            k.rebuild_table(self._table, self._block_coords, self.block_count)

    def shrink_to_fit(self) -> None:
        """Give back spare capacity: arrays sized to the allocated blocks, a tight table.

        Cells are unchanged; the next growth starts again from this size.
        """
        used = self.block_count
        capacity = max(8, used)
        if capacity < self._block_coords.shape[0]:
            self._block_coords = _regrow(self._block_coords, capacity, used)
            self._logodds = _regrow(self._logodds, capacity, used)
            self._mask = _regrow(self._mask, capacity, used)
            self._touched = _regrow(self._touched, capacity, used)
            self._touched_scan = _regrow(self._touched_scan, capacity, used)
            self._endpoint_mask = _regrow(self._endpoint_mask, capacity, used)
            self._scan_blocks = _regrow(self._scan_blocks, capacity, used)
            self._shadow = _regrow(self._shadow, capacity, used)
            self._shadow_scan = _regrow(self._shadow_scan, capacity, used)
            self._shadow_blocks = _regrow(self._shadow_blocks, capacity, used)
        table_size = _table_size_for(used)
        if table_size < self._table.shape[0]:
            self._table = np.full((table_size, 4), k.EMPTY_SLOT, dtype=np.int32)
            k.rebuild_table(self._table, self._block_coords, used)
        self._take_voxels = np.zeros((0, 3), dtype=np.int32)
        self._take_values = np.zeros(0, dtype=np.int32)

    # ---------------------------------------------------------------------- reading
    def lookup(self, voxels: NDArray[np.int32]) -> tuple[NDArray[np.int32], NDArray[np.bool_]]:
        """Log-odds (0 where absent) and existence of each voxel.

        Args:
            voxels: (N, 3) int32 voxel indices, C-contiguous.

        Returns:
            (N,) int32 log-odds and (N,) bool existence flags.
        """
        n = voxels.shape[0]
        values = np.zeros(n, dtype=np.int32)
        exists = np.zeros(n, dtype=np.bool_)
        if n:
            k.lookup_cells(
                self._table, self._block_coords, self._logodds, self._mask, voxels, values, exists
            )
        return values, exists

    def cells(
        self, min_logodds: int = -(2**31), max_logodds: int = 2**31 - 1
    ) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """Existing cells whose log-odds lie in [min_logodds, max_logodds].

        Returns:
            (K, 3) int32 voxels and (K,) int32 log-odds, grouped by block.
        """
        args = (self._block_coords, self._logodds, self._mask, self.block_count)
        count = k.gather_cells(
            *args,
            min_logodds,
            max_logodds,
            np.zeros((0, 3), np.int32),
            np.zeros(0, np.int32),
        )
        voxels = np.zeros((count, 3), dtype=np.int32)
        values = np.zeros(count, dtype=np.int32)
        k.gather_cells(*args, min_logodds, max_logodds, voxels, values)
        return voxels, values

    # ---------------------------------------------------------------------- writing
    def set_cells(self, voxels: NDArray[np.int32], values: NDArray[np.int32]) -> None:
        """Create or overwrite cells.

        Args:
            voxels: (K, 3) int32 voxel indices, C-contiguous.
            values: (K,) int32 log-odds.
        """
        progress = np.zeros(1, dtype=np.int64)
        while not k.set_cells(*self.kernel_arrays, voxels, values, progress):
            self.grow(max(64, voxels.shape[0] - int(progress[0])))

    def take_box(
        self, lo: NDArray[np.int64], hi: NDArray[np.int64], *, remove: bool
    ) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """Cells in the voxel box [lo, hi), in Bonxai file order; optionally delete them.

        Cost grows with the blocks of the box (hash lookups), not with the whole grid.

        Returns:
            (K, 3) int32 voxels and (K,) int32 log-odds.
        """
        box_lo = np.asarray(lo, dtype=np.int64)
        box_hi = np.asarray(hi, dtype=np.int64)
        volume = int(np.prod(np.maximum(box_hi - box_lo, 0)))
        bound = min(volume, self.cell_count)
        if bound > self._take_voxels.shape[0]:
            self._take_voxels = np.zeros((bound, 3), dtype=np.int32)
            self._take_values = np.zeros(bound, dtype=np.int32)
        count = 0
        if bound:
            count = int(
                k.take_box_ordered(
                    *self.kernel_arrays,
                    box_lo,
                    box_hi,
                    self._take_voxels,
                    self._take_values,
                    remove,
                )
            )
        return self._take_voxels[:count].copy(), self._take_values[:count].copy()


def _table_size_for(blocks: int) -> int:
    size = 16
    while size < 2 * blocks:
        size *= 2
    return size


def _regrow(array: NDArray[_Scalar], capacity: int, used: int) -> NDArray[_Scalar]:
    grown = np.zeros((capacity, *array.shape[1:]), dtype=array.dtype)
    grown[:used] = array[:used]
    return grown
