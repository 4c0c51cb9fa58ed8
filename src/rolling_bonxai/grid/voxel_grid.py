"""``VoxelGrid``: Bonxai-style sparse, unbounded voxel storage over numpy arrays.

Cells live in 8^3 blocks (Bonxai's leaves) found through an open-addressing hash table of
block coordinates; any int32 voxel index works and memory is spent only on observed space.
Each cell costs 4 bytes of log-odds plus 4 bits of masks (exists; touched and endpoint in
the current scan; touched by the second marking thread), about 4.6 bytes per allocated voxel
slot with the block's bookkeeping.
The kernels are in ``_kernels.py``; this class owns the arrays, grows them and checks the
arguments once.

A grid's per-block arrays are views of reserved virtual memory (``_reserve.py``) big enough
for a map that fills half the RAM: a growth is a longer view of the same memory, nothing is
copied and only rows that are written become resident. Where the reservation is refused
the grid grows by copying into arrays four times larger, and tries to reserve again once
it needs ``_RESERVE_MIN_BLOCKS`` blocks. Every growth builds its new arrays first and swaps
them in with one attribute assignment of a ``_Storage`` tuple, so an exception (a
``KeyboardInterrupt``, ``MemoryError``) at any point of a growth leaves either the old
arrays or the new ones, never a mix of sizes.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import NamedTuple, TypeVar

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.grid import _kernels as k
from rolling_bonxai.grid._copy_pool import BlockCopyPool
from rolling_bonxai.grid._reserve import (
    physical_memory_bytes,
    populated_ahead,
    release_rows,
    reserve,
)

__all__ = ["BLOCK_BYTES", "BoxBlocks", "VoxelGrid"]

BLOCK_BYTES = 4 * k.LEAF_CELLS + 8 * k.MASK_WORDS * 4 + 2 * (8 + 4) + 12
"""Bytes per allocated block: log-odds, four masks (exists, touched, endpoint, the second
thread's touched), two scan stamps and scan-list slots, the block coordinate."""

_INITIAL_BLOCKS = 64
_GROWTH = 4  # spare capacity stays untouched zero pages, so a large factor is cheap
_RESERVE_MIN_BLOCKS = 8192  # a grid without a reservation tries again from this size on
_RESERVE_MAX_BYTES = 16 << 30  # a reservation covers min(RAM / 2, this) of blocks
_Scalar = TypeVar("_Scalar", bound=np.generic)


class _GridArrays(NamedTuple):
    """Every per-block array and the hash table; replaced as a whole, never field by field.

    All per-block arrays have the same first dimension (the block capacity); the table maps
    block coordinates to rows ``0 .. row_count-1``, except the free ones.
    """

    table: NDArray[np.int32]
    block_coords: NDArray[np.int32]
    logodds: NDArray[np.int32]
    mask: NDArray[np.uint64]
    touched: NDArray[np.uint64]
    touched_scan: NDArray[np.int64]
    endpoint_mask: NDArray[np.uint64]
    scan_blocks: NDArray[np.int32]
    shadow: NDArray[np.uint64]
    shadow_scan: NDArray[np.int64]
    shadow_blocks: NDArray[np.int32]

    @property
    def capacity(self) -> int:
        return int(self.block_coords.shape[0])


class _Storage(NamedTuple):
    """The arrays the kernels see, and the reservations their per-block arrays are views of.

    ``room`` is None while the per-block arrays own their memory (small grids); otherwise it
    holds one reserved array per per-block array, in ``_GridArrays`` order without the
    table, and each per-block array is the leading ``capacity`` rows of its reservation.
    """

    arrays: _GridArrays
    room: tuple[NDArray[np.generic], ...] | None


@dataclass(frozen=True, slots=True)
class BoxBlocks:
    """Copies of the blocks of a voxel box, each mask cut to the box, in Bonxai file order.

    What :meth:`VoxelGrid.copy_box` hands over instead of cells: one row copy per block is
    cheap on the mapping thread, and :meth:`cells` (the per-cell work) can run elsewhere.

    Attributes:
        coords: (B, 3) int32 block coordinates (voxel index >> 3).
        logodds: (B, 512) int32 log-odds rows.
        mask: (B, 8) uint64 existence masks, restricted to the box.
        cell_count: cells in the masks.
    """

    coords: NDArray[np.int32]
    logodds: NDArray[np.int32]
    mask: NDArray[np.uint64]
    cell_count: int

    @property
    def nbytes(self) -> int:
        """Bytes held by the copies."""
        return int(self.coords.nbytes + self.logodds.nbytes + self.mask.nbytes)

    @classmethod
    def from_cells(cls, voxels: NDArray[np.int32], values: NDArray[np.int32]) -> BoxBlocks:
        """The block rows of (K, 3) int32 ``voxels`` with (K,) int32 ``values``.

        Blocks come in the order the cells first reach them when the cells are grouped by
        block (a file's or ``take_box``'s order); other orders are grouped by sorting first.
        """
        voxels = np.ascontiguousarray(voxels, dtype=np.int32)
        values = np.ascontiguousarray(values, dtype=np.int32)
        blocks = _grouped(voxels, values)
        if np.unique(blocks.coords, axis=0).shape[0] == blocks.coords.shape[0]:
            return blocks
        order = np.lexsort(tuple((voxels >> 3).T[::-1]))
        return _grouped(np.ascontiguousarray(voxels[order]), np.ascontiguousarray(values[order]))

    def cells(self) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """The cells, as :meth:`VoxelGrid.take_box` returns them: (K, 3) voxels, (K,) values."""
        voxels = np.zeros((self.cell_count, 3), dtype=np.int32)
        values = np.zeros(self.cell_count, dtype=np.int32)
        k.cells_of_blocks(self.coords, self.logodds, self.mask, voxels, values)
        return voxels, values


def _grouped(voxels: NDArray[np.int32], values: NDArray[np.int32]) -> BoxBlocks:
    """One block row per run of consecutive cells in one block."""
    runs = int(k.count_block_runs(voxels))
    coords = np.zeros((runs, 3), dtype=np.int32)
    logodds = np.zeros((runs, k.LEAF_CELLS), dtype=np.int32)
    mask = np.zeros((runs, k.MASK_WORDS), dtype=np.uint64)
    cells = int(k.group_cells(voxels, values, coords, logodds, mask)) if runs else 0
    return BoxBlocks(coords, logodds, mask, cells)


class VoxelGrid:
    """Sparse grid of int32 log-odds cells keyed by int32 voxel index.

    Removing blocks frees their rows. By default new blocks take the free rows first. With
    ``append_rows`` they always take the row after the last, next to the blocks created
    just before them (a scan's new blocks lie together in memory); the owner then closes
    the gaps with :meth:`compact`, a slice at a time.
    """

    __slots__ = ("_compaction", "_copies", "_meta", "_storage", "walk_blocks_per_ray")

    def __init__(self, initial_blocks: int = _INITIAL_BLOCKS, *, append_rows: bool = False) -> None:
        capacity = max(8, int(initial_blocks))
        arrays = _GridArrays(
            table=np.full((_table_size_for(capacity), 4), k.EMPTY_SLOT, dtype=np.int32),
            block_coords=np.zeros((capacity, 3), dtype=np.int32),
            logodds=np.zeros((capacity, k.LEAF_CELLS), dtype=np.int32),
            mask=np.zeros((capacity, k.MASK_WORDS), dtype=np.uint64),
            touched=np.zeros((capacity, k.MASK_WORDS), dtype=np.uint64),
            touched_scan=np.zeros(capacity, dtype=np.int64),
            endpoint_mask=np.zeros((capacity, k.MASK_WORDS), dtype=np.uint64),
            scan_blocks=np.zeros(capacity, dtype=np.int32),
            shadow=np.zeros((capacity, k.MASK_WORDS), dtype=np.uint64),
            shadow_scan=np.zeros(capacity, dtype=np.int64),
            shadow_blocks=np.zeros(capacity, dtype=np.int32),
        )
        room = _reserve_like(arrays[1:], capacity)
        if room is None:  # refused: plain arrays, grown by copying
            self._storage = _Storage(arrays, None)
        else:
            views = (r[:capacity] for r in room)
            self._storage = _Storage(_GridArrays._make((arrays.table, *views)), room)
        self._meta = np.zeros(k.META_SIZE, dtype=np.int64)
        self._meta[k.META_FIRST_FREE] = -1
        self._meta[k.META_APPEND] = int(append_rows)
        self._compaction = np.zeros(3, dtype=np.int64)  # compact_rows's cursor
        self._copies = BlockCopyPool()  # copy_box's memory, reused once a copy is dropped
        # Blocks the last block walk of a scan created per ray it walked (None before one):
        # what ``scan.apply_scan`` expects of the next, to decide on a faulting thread.
        self.walk_blocks_per_ray: float | None = None

    @property
    def _arrays(self) -> _GridArrays:
        return self._storage.arrays

    # ----------------------------------------------------------------- size and memory
    @property
    def block_count(self) -> int:
        """Number of allocated 8^3 blocks."""
        return int(self._meta[k.META_ROWS] - self._meta[k.META_FREE_ROWS])

    @property
    def row_count(self) -> int:
        """Rows in use: one per block, plus the free rows of removed blocks."""
        return int(self._meta[k.META_ROWS])

    @property
    def free_row_count(self) -> int:
        """Rows of removed blocks, not yet taken by new blocks or closed by :meth:`compact`."""
        return int(self._meta[k.META_FREE_ROWS])

    @property
    def appends_rows(self) -> bool:
        """Whether new blocks always take a new row (free rows wait for :meth:`compact`)."""
        return bool(self._meta[k.META_APPEND])

    @property
    def reusable_row_count(self) -> int:
        """Free rows the next new blocks will take before any new row (none when appending)."""
        return 0 if self.appends_rows else self.free_row_count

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
        """Bytes of the rows in use (blocks, free rows not yet taken or closed) and the table."""
        return self.row_count * BLOCK_BYTES + int(self._arrays.table.nbytes)

    @property
    def reserved_bytes(self) -> int:
        """Bytes of all arrays including spare capacity (mostly untouched zero pages).

        Counts the capacity the grid may write without growing, not the rest of a
        reservation (address space only).
        """
        return sum(int(a.nbytes) for a in self._arrays)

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
        a = self._arrays
        return (a.table, a.block_coords, a.logodds, a.mask, a.touched, a.touched_scan, self._meta)

    @property
    def scan_scratch(self) -> tuple[NDArray[np.uint64], NDArray[np.int32]]:
        """(endpoint_mask, scan_blocks) scratch arrays of ``insert_scan``."""
        a = self._arrays
        return a.endpoint_mask, a.scan_blocks

    @property
    def shadow_arrays(self) -> tuple[NDArray[np.uint64], NDArray[np.int64], NDArray[np.int32]]:
        """(shadow, shadow_scan, shadow_blocks): the second ray-marking thread's scratch."""
        a = self._arrays
        return a.shadow, a.shadow_scan, a.shadow_blocks

    @property
    def arrays(self) -> _GridArrays:
        """Every per-block array and the table, by name (valid until the grid next grows)."""
        return self._arrays

    def add_cells(self, count: int) -> None:
        """Account for ``count`` cells a kernel created outside ``meta``."""
        self._meta[k.META_CELLS] += count

    def grow(self, extra_blocks: int) -> None:
        """Make room for at least ``extra_blocks`` more blocks (amortised geometric growth).

        All-or-nothing: the new arrays are built aside and swapped in with one assignment.
        """
        old = self._storage
        used = self.row_count
        needed = used + int(extra_blocks)
        grown = old
        if needed > old.arrays.capacity:
            grown = _with_capacity(old, max(needed, old.arrays.capacity * _GROWTH), used)
        table_size = _table_size_for(needed)
        if table_size > old.arrays.table.shape[0]:
            table_size = max(table_size, 2 * old.arrays.table.shape[0])
            grown = grown._replace(arrays=_with_table(grown.arrays, table_size, used))
        if grown is not old:
            self._storage = grown  # the one commit point

    def faulting_ahead(self, rows_ahead: int) -> contextlib.AbstractContextManager[None]:
        """While in the block, fault in the rows the grid is about to use, on a thread.

        For a caller about to create many blocks: their first writes would otherwise fault
        each page in on the creating thread. Rows up to ``rows_ahead`` past the row count
        become resident (contents unchanged), so at most that many unused rows stay
        resident afterwards; the reusable free rows, which new blocks take first, are
        resident already. Nothing happens outside a reservation.
        """
        room = self._storage.room
        if room is None:
            return contextlib.nullcontext()
        meta = self._meta
        return populated_ahead(room, lambda: int(meta[k.META_ROWS]), rows_ahead)

    def compact(self, max_moves: int | None = None) -> bool:
        """Close the gaps of free rows with the last blocks (``compact_rows``).

        Moves at most ``max_moves`` blocks (all of them if None), then returns; the next
        call goes on where this one stopped. The grid stays whole between calls and may be
        read, changed and grown, but only an appending grid may create blocks meanwhile
        (``max_moves`` needs ``append_rows``). Cells are unchanged; the blocks below the
        block count keep their rows, and one block from above it, the last ones in row
        order, moves into each free row below it (so :meth:`cells` changes order). Returns
        True once the pass is over: then no row is free but those freed between calls,
        and those the blocks appended meanwhile kept above the count; the next pass
        closes them.

        Raises:
            ValueError: ``max_moves`` below 1, or given for a grid that reuses free rows.
        """
        if max_moves is not None and (max_moves < 1 or not self.appends_rows):
            raise ValueError(
                f"max_moves={max_moves}: a slice of at least 1 block, and only for a grid "
                "made with append_rows=True (new blocks would take the rows being closed)"
            )
        if not self._meta[k.META_FREE_ROWS]:
            return True
        moves = self.row_count if max_moves is None else max_moves
        return bool(k.compact_rows(*self.kernel_arrays, self._compaction, moves))

    def shrink_to_fit(self) -> None:
        """Give back spare capacity: arrays sized to the allocated blocks, a tight table.

        Cells are unchanged; the last blocks fill the free rows first (:meth:`compact`).
        The next growth starts again from this size. The pages of a reservation past the
        used blocks go back to the system, and so does the memory kept for copies. All or
        nothing, like :meth:`grow` (the moves are one kernel call, before any array is
        replaced).
        """
        self._copies.clear()
        self.compact()
        old = self._storage
        used = self.row_count  # the block count, now that no row is free
        shrunk = old
        if max(8, used) < old.arrays.capacity:
            shrunk = _with_capacity(old, max(8, used), used)
        if _table_size_for(used) < old.arrays.table.shape[0]:
            shrunk = shrunk._replace(arrays=_with_table(shrunk.arrays, _table_size_for(used), used))
        if shrunk is not old:
            self._storage = shrunk  # the one commit point
        for reservation in shrunk.room or ():
            release_rows(reservation, used)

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
            a = self._arrays
            k.lookup_cells(a.table, a.block_coords, a.logodds, a.mask, voxels, values, exists)
        return values, exists

    def cells(
        self, min_logodds: int = -(2**31), max_logodds: int = 2**31 - 1
    ) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """Existing cells whose log-odds lie in [min_logodds, max_logodds].

        Returns:
            (K, 3) int32 voxels and (K,) int32 log-odds, grouped by block.
        """
        a = self._arrays
        args = (a.block_coords, a.logodds, a.mask, self.row_count)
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
            self.grow(max(64, _blocks_spanned(voxels[int(progress[0]) :])))

    def set_blocks(self, blocks: BoxBlocks) -> None:
        """Create or overwrite the cells of ``blocks``.

        The same as :meth:`set_cells` of their cells, with a row copy per new block instead
        of a lookup per cell.
        """
        if not blocks.coords.shape[0]:
            return
        self.grow(blocks.coords.shape[0])
        k.set_blocks(*self.kernel_arrays, blocks.coords, blocks.logodds, blocks.mask)

    def take_box(
        self, lo: NDArray[np.int64], hi: NDArray[np.int64], *, remove: bool
    ) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """Cells in the voxel box [lo, hi), in Bonxai file order; optionally delete them.

        Cost grows with the blocks of the box (hash lookups), not with the whole grid. The
        cells are counted first and written once into arrays of exactly that size (no
        oversized scratch buffer, no second copy), so readers on several threads may call it
        at once with ``remove=False``; a removal is the single writer's.

        Returns:
            (K, 3) int32 voxels and (K,) int32 log-odds.
        """
        box_lo = np.asarray(lo, dtype=np.int64)
        box_hi = np.asarray(hi, dtype=np.int64)
        count = 0
        if self.cell_count and np.all(box_hi > box_lo):
            a = self._arrays
            count = int(k.count_box_cells(a.table, a.block_coords, a.mask, box_lo, box_hi))
        out_voxels = np.zeros((count, 3), dtype=np.int32)
        out_values = np.zeros(count, dtype=np.int32)
        if count:
            k.take_box_ordered(*self.kernel_arrays, box_lo, box_hi, out_voxels, out_values, remove)
        elif remove:
            self.remove_box(box_lo, box_hi)  # blocks without cells, if any, go all the same
        return out_voxels, out_values

    def copy_box(self, lo: NDArray[np.int64], hi: NDArray[np.int64]) -> BoxBlocks:
        """Copies of the blocks of the voxel box [lo, hi), masks cut to the box.

        Their :meth:`BoxBlocks.cells` are ``take_box(lo, hi, remove=False)``'s, in its order.
        """
        box_lo = np.asarray(lo, dtype=np.int64)
        box_hi = np.asarray(hi, dtype=np.int64)
        a = self._arrays
        order = np.zeros(0, dtype=np.int64)
        if self.block_count and np.all(box_hi > box_lo):
            order = k.box_blocks_in_file_order(a.table, a.block_coords, self._meta, box_lo, box_hi)
        count = order.shape[0]
        coords, logodds, mask = self._copies.block_rows(count)  # copy_blocks writes them all
        cells = 0
        if count:
            cells = int(
                k.copy_blocks(
                    a.block_coords, a.logodds, a.mask, order, box_lo, box_hi, coords, logodds, mask
                )
            )
        return BoxBlocks(coords, logodds, mask, cells)

    def remove_box(self, lo: NDArray[np.int64], hi: NDArray[np.int64]) -> int:
        """Delete the cells in the voxel box [lo, hi) without copying them out.

        The same cells and blocks go as with ``take_box(lo, hi, remove=True)``.

        Returns:
            The number of cells deleted.
        """
        box_lo = np.asarray(lo, dtype=np.int64)
        box_hi = np.asarray(hi, dtype=np.int64)
        if not self.block_count or not np.all(box_hi > box_lo):
            return 0
        return int(k.remove_box(*self.kernel_arrays, box_lo, box_hi))


def _blocks_spanned(voxels: NDArray[np.int32]) -> int:
    """Most blocks ``voxels`` can fall in: their count, or the blocks of their bounding box.

    A chunk read from disk holds up to ``chunk^3`` cells but only ``(chunk / 8)^3`` blocks;
    reserving one block per cell would grow the hash table (written in full) for nothing.
    """
    if not voxels.shape[0]:
        return 0
    blocks = voxels.astype(np.int64) >> 3
    span = blocks.max(axis=0) - blocks.min(axis=0) + 1
    return int(min(voxels.shape[0], int(np.prod(span))))


def _table_size_for(blocks: int) -> int:
    size = 16
    while size < 2 * blocks:
        size *= 2
    return size


def _with_capacity(old: _Storage, capacity: int, used: int) -> _Storage:
    """``old`` with every per-block array resized to ``capacity`` rows (the table kept).

    Inside a reservation this is a longer or shorter view, nothing copied. Otherwise the
    used rows are copied, into a new reservation once the grid is large enough (into plain
    arrays where none can be made).
    """
    per_block: tuple[NDArray[np.generic], ...] = old.arrays[1:]
    room = old.room
    if room is None or room[0].shape[0] < capacity:
        room = _reserve_like(per_block, capacity) if capacity >= _RESERVE_MIN_BLOCKS else None
        if room is None:
            return _Storage(
                _GridArrays._make(
                    (old.arrays.table, *(_regrow(a, capacity, used) for a in per_block))
                ),
                None,
            )
        for target, source in zip(room, per_block, strict=True):
            target[:used] = source[:used]
    return _Storage(_GridArrays._make((old.arrays.table, *(r[:capacity] for r in room))), room)


def _reserve_like(
    arrays: tuple[NDArray[np.generic], ...], capacity: int
) -> tuple[NDArray[np.generic], ...] | None:
    """One reservation per array, of at least ``capacity`` rows; None if one is refused."""
    rows = max(capacity, min(physical_memory_bytes() // 2, _RESERVE_MAX_BYTES) // BLOCK_BYTES)
    room = tuple(reserve(rows, a.shape[1:], a.dtype) for a in arrays)
    return None if any(r is None for r in room) else room  # type: ignore[return-value]


def _with_table(arrays: _GridArrays, table_size: int, used: int) -> _GridArrays:
    """``arrays`` with a new hash table of ``table_size`` slots holding the used blocks."""
    table = np.full((table_size, 4), k.EMPTY_SLOT, dtype=np.int32)
    k.rebuild_table(table, arrays.block_coords, used)
    return arrays._replace(table=table)


def _regrow(array: NDArray[_Scalar], capacity: int, used: int) -> NDArray[_Scalar]:
    grown = np.zeros((capacity, *array.shape[1:]), dtype=array.dtype)
    grown[:used] = array[:used]
    return grown
