"""Every numba kernel of the grid package.

Data layout (one ``VoxelGrid``):

* ``block_coords``  int32  (B, 3)   block coordinate = voxel >> 3 per axis
* ``logodds``       int32  (B, 512) fixed-point log-odds of each cell of the 8^3 block
* ``mask``          uint64 (B, 8)   bit i set <=> cell i exists (was observed)
* ``touched``       uint64 (B, 8)   bit i set <=> cell i was updated in scan ``touched_scan[b]``
* ``touched_scan``  int64  (B,)     scan id for which ``touched[b]`` is valid (lazy reset)
* ``table``         int32  (T, 4)   open-addressing hash table (linear probing): block coordinate
                                    and block index per slot (index -1 = empty slot); keys are
                                    stored inline so a probe touches one cache line. T is a
                                    power of two, load <= 1/2
* ``meta``          int64  (5,)     [rows in use, existing cells, free rows, first free row,
                                    append mode (1: new blocks never take free rows)]

Cell index inside a block: ``(x & 7) | (y & 7) << 3 | (z & 7) << 6`` (Bonxai's leaf index).
Rows ``0 .. meta[0]-1`` hold a block each or are free. Removing a block frees its row in
place (nothing moves): the row's coordinate becomes ``(FREE_ROW, next free row or -1, 0)``,
a stack of free rows that new blocks take first, so a free row never matches a lookup (block
coordinates of int32 voxels lie in [-2^28, 2^28)) and its masks are zero. In append mode no
row goes on the stack (its next row is -1): new blocks always take the row after the last,
next to the blocks created just before them, and ``compact_rows`` fills the gaps.

A new block's row is all zeros already (``logodds``, ``mask``, ``touched``, ``touched_scan``),
so creating one writes nothing but its coordinate. That spares a cold scan a 2 KiB write
per new block, and its creating loop the code of that write, which made it slower even
where it did not run (see benchmarks/README.md). Rows past the last one in use are zeros:
never written, or cleared by the compaction that gave them up. A free row has empty masks;
it is cleared when freed where new blocks take free rows, and keeps its old log-odds in
append mode, where only a compaction's move, which overwrites it whole, ever fills it.

Kernels trust their inputs (dtypes, contiguity, capacity); ``voxel_grid.py`` checks them.
Capacity is never grown inside a kernel: long kernels check before each step that the
worst case fits, and otherwise return early with their progress so the caller can grow
the arrays and call again (the result is identical to an uninterrupted run).
"""

from __future__ import annotations

from typing import Any, TypeAlias

import numpy as np
from numba import njit, prange
from numba.cpython.unsafe.numbers import trailing_zeros

Int: TypeAlias = int | np.integer[Any]
"""Integer scalars: kernels are called with Python ints and numpy integers alike."""

LEAF_CELLS = 512
MASK_WORDS = 8
EMPTY_SLOT = -1

# Indices into the ``meta`` array.
META_ROWS = 0
META_CELLS = 1
META_FREE_ROWS = 2
META_FIRST_FREE = 3
META_APPEND = 4
META_SIZE = 5
FREE_ROW = -(2**31)  # block_coords[row, 0] of a free row
INT32_LIMIT = 2.0**31  # voxel indices lie in [-2^31, 2^31)

# Indices into the ``counters`` array of ``insert_scan``.
COUNT_DROPPED = 0
COUNT_CHANGED = 1
COUNT_RAY_VOXELS = 2
N_COUNTERS = 3

# ``ray_todo`` states.
RAY_SKIP = 0
RAY_CAST = 1


@njit(cache=True, nogil=True, inline="always")
def _block_hash(bx: Int, by: Int, bz: Int, table_mask: Int) -> Int:
    h = (
        np.int64(bx) * np.int64(73856093)
        ^ np.int64(by) * np.int64(19349669)
        ^ np.int64(bz) * np.int64(83492791)
    )
    h = h * np.int64(-7046029254386353131)
    h = h ^ (h >> np.int64(29))
    return h & table_mask


@njit(cache=True, nogil=True, inline="always")
def _find_slot(table: np.ndarray, block_coords: np.ndarray, bx: Int, by: Int, bz: Int) -> Int:
    """Slot holding block (bx, by, bz), or the empty slot where it would go."""
    table_mask = table.shape[0] - 1
    slot = _block_hash(bx, by, bz, table_mask)
    while True:
        if table[slot, 3] < 0:
            return slot
        if table[slot, 0] == bx and table[slot, 1] == by and table[slot, 2] == bz:
            return slot
        slot = (slot + 1) & table_mask


@njit(cache=True, nogil=True, inline="always")
def _find_block(table: np.ndarray, block_coords: np.ndarray, bx: Int, by: Int, bz: Int) -> Int:
    return table[_find_slot(table, block_coords, bx, by, bz), 3]


@njit(cache=True, nogil=True)
def _create_block(
    table: np.ndarray,
    block_coords: np.ndarray,
    meta: np.ndarray,
    slot: Int,
    bx: Int,
    by: Int,
    bz: Int,
) -> Int:
    """Allocate an empty block in ``slot``, in the last freed row if any (capacity checked).

    The row is all zeros already (see the module docstring).
    """
    b = meta[META_FIRST_FREE]
    if b >= 0:
        meta[META_FIRST_FREE] = block_coords[b, 1]
        meta[META_FREE_ROWS] -= 1
    else:
        b = meta[META_ROWS]
        meta[META_ROWS] = b + 1
    table[slot, 0] = bx
    table[slot, 1] = by
    table[slot, 2] = bz
    table[slot, 3] = b
    block_coords[b, 0] = bx
    block_coords[b, 1] = by
    block_coords[b, 2] = bz
    return b


@njit(cache=True, nogil=True, inline="always")
def _get_or_create_block(
    table: np.ndarray,
    block_coords: np.ndarray,
    meta: np.ndarray,
    bx: Int,
    by: Int,
    bz: Int,
) -> Int:
    slot = _find_slot(table, block_coords, bx, by, bz)
    b = table[slot, 3]
    if b >= 0:
        return b
    return _create_block(table, block_coords, meta, slot, bx, by, bz)


@njit(cache=True, nogil=True)
def rebuild_table(table: np.ndarray, block_coords: np.ndarray, n_rows: Int) -> None:
    """Fill an all-empty ``table`` with the blocks of rows ``0 .. n_rows-1`` (free rows skipped)."""
    for b in range(n_rows):
        if block_coords[b, 0] == FREE_ROW:
            continue
        slot = _find_slot(
            table, block_coords, block_coords[b, 0], block_coords[b, 1], block_coords[b, 2]
        )
        table[slot, 0] = block_coords[b, 0]
        table[slot, 1] = block_coords[b, 1]
        table[slot, 2] = block_coords[b, 2]
        table[slot, 3] = b


@njit(cache=True, nogil=True)
def _table_remove_slot(table: np.ndarray, block_coords: np.ndarray, slot: Int) -> None:
    """Delete ``slot`` with backward-shift deletion (no tombstones)."""
    table_mask = table.shape[0] - 1
    hole = slot
    j = slot
    while True:
        j = (j + 1) & table_mask
        if table[j, 3] < 0:
            break
        home = _block_hash(table[j, 0], table[j, 1], table[j, 2], table_mask)
        # The entry at j may move into the hole only if its home is not in (hole, j].
        stays = (hole < home <= j) if hole <= j else (home > hole or home <= j)
        if not stays:
            table[hole, :] = table[j, :]
            hole = j
    table[hole, 3] = EMPTY_SLOT


@njit(cache=True, nogil=True, inline="always")
def _clear_row(
    logodds: np.ndarray, mask: np.ndarray, touched: np.ndarray, touched_scan: np.ndarray, b: Int
) -> None:
    """Zero row ``b`` of the arrays a new block must find empty."""
    for i in range(LEAF_CELLS):
        logodds[b, i] = 0
    for w in range(MASK_WORDS):
        mask[b, w] = 0
        touched[b, w] = 0
    touched_scan[b] = 0


@njit(cache=True, nogil=True)
def _free_block(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    touched: np.ndarray,
    touched_scan: np.ndarray,
    meta: np.ndarray,
    b: Int,
) -> None:
    """Remove block ``b``, whose masks are empty, and free its row; no other row moves.

    The row is cleared where a new block may take it (not in append mode).
    """
    slot = _find_slot(
        table, block_coords, block_coords[b, 0], block_coords[b, 1], block_coords[b, 2]
    )
    _table_remove_slot(table, block_coords, slot)
    block_coords[b, 0] = FREE_ROW
    block_coords[b, 2] = 0
    if meta[META_APPEND]:
        block_coords[b, 1] = -1
    else:
        _clear_row(logodds, mask, touched, touched_scan, b)
        block_coords[b, 1] = meta[META_FIRST_FREE]
        meta[META_FIRST_FREE] = b
    meta[META_FREE_ROWS] += 1


@njit(cache=True, nogil=True)
def compact_rows(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    touched: np.ndarray,
    touched_scan: np.ndarray,
    meta: np.ndarray,
    cursor: np.ndarray,
    max_moves: Int,
) -> bool:
    """Fill the free rows below the boundary with the blocks above it, in order; resumable.

    The boundary is the block count when a pass begins: the blocks above it, in their row
    order, move into the free rows below it, in theirs. Each move closes one free row, so
    a pass moves as many blocks as there were free rows below the boundary (sliding every
    block above the first free row down moved them all).

    ``cursor`` is int64 (3,): [next row to fill, next row to read, boundary], zeros to
    begin. Moves at most ``max_moves`` blocks, then returns False; the table, counts and
    masks are right after every call, and a later call with the same cursor goes on.
    Between calls, cells may change, blocks may go and new blocks may be appended, but a
    new block must not take a free row (append mode). Returns True once no free row below
    the boundary or no block above it is left, with the cursor back at zeros: the free
    rows past the last block are cleared and given up, and the free-row stack is empty.
    """
    if cursor[2] == 0:
        cursor[2] = meta[META_ROWS] - meta[META_FREE_ROWS]
        cursor[0] = 0
        cursor[1] = cursor[2]
    boundary = cursor[2]
    dst = cursor[0]
    src = cursor[1]
    end = meta[META_ROWS]
    moves = 0
    while True:
        while dst < boundary and block_coords[dst, 0] != FREE_ROW:
            dst += 1
        while src < end and block_coords[src, 0] == FREE_ROW:
            src += 1
        if dst >= boundary or src >= end:
            break
        if moves >= max_moves:
            cursor[0] = dst
            cursor[1] = src
            return False
        slot = _find_slot(
            table, block_coords, block_coords[src, 0], block_coords[src, 1], block_coords[src, 2]
        )
        table[slot, 3] = dst
        for a in range(3):
            block_coords[dst, a] = block_coords[src, a]
        for i in range(LEAF_CELLS):
            logodds[dst, i] = logodds[src, i]
        for w in range(MASK_WORDS):
            mask[dst, w] = mask[src, w]
            touched[dst, w] = touched[src, w]
            mask[src, w] = 0
        touched_scan[dst] = touched_scan[src]
        block_coords[src, 0] = FREE_ROW
        block_coords[src, 1] = -1
        block_coords[src, 2] = 0
        moves += 1
        dst += 1
        src += 1
    last = end
    while last > 0 and block_coords[last - 1, 0] == FREE_ROW:
        last -= 1
    for row in range(last, end):  # moved away or free: one contiguous clear
        _clear_row(logodds, mask, touched, touched_scan, row)
    meta[META_FREE_ROWS] -= end - last
    meta[META_ROWS] = last
    meta[META_FIRST_FREE] = -1
    cursor[0] = 0
    cursor[1] = 0
    cursor[2] = 0
    return True


@njit(cache=True, nogil=True, inline="always")
def _cell_index(x: Int, y: Int, z: Int) -> Int:
    return (x & 7) | ((y & 7) << 3) | ((z & 7) << 6)


@njit(cache=True, nogil=True, inline="always")
def _chunk_active(
    c0: Int, c1: Int, c2: Int, active: np.ndarray, lut_lo: np.ndarray
) -> tuple[bool, int, int, int]:
    i0 = c0 - lut_lo[0]
    i1 = c1 - lut_lo[1]
    i2 = c2 - lut_lo[2]
    if (
        i0 < 0
        or i1 < 0
        or i2 < 0
        or i0 >= active.shape[0]
        or i1 >= active.shape[1]
        or i2 >= active.shape[2]
    ):
        return False, 0, 0, 0
    return active[i0, i1, i2] != 0, i0, i1, i2


@njit(cache=True, nogil=True, inline="always")
def _ray_step(
    x: Int,
    y: Int,
    z: Int,
    ex: Int,
    ey: Int,
    ez: Int,
    dx: Int,
    dy: Int,
    dz: Int,
    sx: Int,
    sy: Int,
    sz: Int,
    n_steps: Int,
) -> tuple[Any, Any, Any, Any, Any, Any]:
    """One step of the original's integer ray walk (C §2.6): position and error terms.

    The original keeps an error ``e`` per axis, adds ``d`` each step and moves the axis
    when ``2 e >= n`` (then ``e -= n``). Here each error term is ``2 e - n`` (it starts at
    ``_ray_error_start``), so the test is its sign bit and the step needs no branch and no
    compare: the same walk, with a shorter chain of dependent operations.
    """
    ex += 2 * dx
    ey += 2 * dy
    ez += 2 * dz
    mx = ~(ex >> 63)  # all ones where the axis moves
    my = ~(ey >> 63)
    mz = ~(ez >> 63)
    n2 = 2 * n_steps
    return (
        x + (sx & mx), y + (sy & my), z + (sz & mz),
        ex - (n2 & mx), ey - (n2 & my), ez - (n2 & mz),
    )  # fmt: skip


@njit(cache=True, nogil=True, inline="always")
def _ray_error_start(n_steps: Int) -> Any:
    """Error term of every axis before the first ``_ray_step`` of a ray of ``n_steps``."""
    return -np.int64(n_steps)


@njit(cache=True, nogil=True, inline="always")
def _enter_chunk(
    x: Int, y: Int, z: Int, chunk_n: Int, chunk_offset: Int, active: np.ndarray, lut_lo: np.ndarray
) -> tuple[Any, Any, Any, bool, Any, Any, Any]:
    """Chunk of voxel (x, y, z): its lowest voxel per axis, whether it is active, LUT index."""
    c0 = (x + chunk_offset) // chunk_n
    c1 = (y + chunk_offset) // chunk_n
    c2 = (z + chunk_offset) // chunk_n
    is_active, d0, d1, d2 = _chunk_active(c0, c1, c2, active, lut_lo)
    lo0 = c0 * chunk_n - chunk_offset
    lo1 = c1 * chunk_n - chunk_offset
    lo2 = c2 * chunk_n - chunk_offset
    return lo0, lo1, lo2, is_active, d0, d1, d2


@njit(cache=True, nogil=True)
def active_box(
    x: Int, y: Int, z: Int, chunk_n: Int, chunk_offset: Int, active: np.ndarray, lut_lo: np.ndarray
) -> tuple[Any, Any, Any, Any, Any, Any]:
    """A box of active chunks around the chunk of voxel (x, y, z), in voxels.

    Grown from that chunk one face at a time while the next slab of chunks is all active,
    so it is maximal (no face can grow) but not necessarily the largest such box. A ray
    from (x, y, z) whose endpoint lies in it stays in active space: every voxel of the
    integer walk lies in the bounding box of its two ends.

    Returns:
        (lo0, lo1, lo2, hi0, hi1, hi2): voxels ``lo <= v < hi``; empty when the chunk of
        (x, y, z) is inactive or there is no filter (``chunk_n`` 0).
    """
    if chunk_n <= 0:
        return 1, 1, 1, 0, 0, 0
    c0 = (x + chunk_offset) // chunk_n
    c1 = (y + chunk_offset) // chunk_n
    c2 = (z + chunk_offset) // chunk_n
    is_active, i0, i1, i2 = _chunk_active(c0, c1, c2, active, lut_lo)
    if not is_active:
        return 1, 1, 1, 0, 0, 0
    lo = np.array([i0, i1, i2], dtype=np.int64)
    hi = lo.copy()  # inclusive
    grown = True
    while grown:
        grown = False
        for face in range(6):
            axis = face >> 1
            new = hi[axis] + 1 if face & 1 else lo[axis] - 1
            if new < 0 or new >= active.shape[axis]:
                continue
            a = lo.copy()
            b = hi.copy()
            a[axis] = new
            b[axis] = new
            if np.all(active[a[0] : b[0] + 1, a[1] : b[1] + 1, a[2] : b[2] + 1]):
                if face & 1:
                    hi[axis] = new
                else:
                    lo[axis] = new
                grown = True
    return (
        (lo[0] + lut_lo[0]) * chunk_n - chunk_offset,
        (lo[1] + lut_lo[1]) * chunk_n - chunk_offset,
        (lo[2] + lut_lo[2]) * chunk_n - chunk_offset,
        (hi[0] + lut_lo[0] + 1) * chunk_n - chunk_offset,
        (hi[1] + lut_lo[1] + 1) * chunk_n - chunk_offset,
        (hi[2] + lut_lo[2] + 1) * chunk_n - chunk_offset,
    )


@njit(cache=True, nogil=True, inline="always")
def _lowest_bit_index(word: np.uint64) -> Int:
    """Index of the lowest set bit of a non-zero ``word`` (LLVM's cttz: one instruction)."""
    return trailing_zeros(word)  # type: ignore[call-arg]  # a numba intrinsic, typed by numba


@njit(cache=True, nogil=True)
def _begin_block_scan(
    b: Int,
    scan_id: Int,
    touched: np.ndarray,
    endpoint_mask: np.ndarray,
    touched_scan: np.ndarray,
    scan_blocks: np.ndarray,
    progress: np.ndarray,
) -> None:
    """Reset block ``b``'s per-scan masks; call when ``touched_scan[b] != scan_id``."""
    for w in range(MASK_WORDS):
        touched[b, w] = 0
        endpoint_mask[b, w] = 0
    touched_scan[b] = scan_id
    scan_blocks[progress[2]] = b
    progress[2] += 1


@njit(cache=True, nogil=True)
def insert_scan(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    touched: np.ndarray,
    touched_scan: np.ndarray,
    meta: np.ndarray,
    endpoint_mask: np.ndarray,
    scan_blocks: np.ndarray,
    endpoints: np.ndarray,
    n_hits: Int,
    origin: np.ndarray,
    ray_todo: np.ndarray,
    scan_id: Int,
    hit_logodds: Int,
    miss_logodds: Int,
    clamp_min: Int,
    clamp_max: Int,
    chunk_n: Int,
    chunk_offset: Int,
    active: np.ndarray,
    lut_lo: np.ndarray,
    box: np.ndarray,
    dirty: np.ndarray,
    progress: np.ndarray,
    counters: np.ndarray,
    endpoints_only: bool,
) -> bool:
    """Apply one scan: hit endpoints, then miss endpoints, then free space along every ray.

    Phase 0 updates endpoint cells at once. Phase 1 walks the rays and only marks the cells
    they pass in the per-scan ``touched`` mask (a cell already marked, e.g. an endpoint, is
    left alone: one update per cell per scan, hits win). The caller then runs
    ``apply_ray_misses`` on the ``progress[2]`` blocks in ``scan_blocks``, which applies the
    miss update block by block (keeping the ray walk in cache, and parallel).

    Args:
        endpoint_mask: (B, 8) uint64 per-scan mask of endpoint cells (scratch).
        scan_blocks: (B,) int32 blocks touched by this scan, ``progress[2]`` of them (scratch).
        endpoints: (E, 3) int32 endpoint voxels; rows ``0 .. n_hits-1`` are hits, the rest
            are max-range misses.
        origin: (3,) int32 sensor voxel.
        ray_todo: (E,) uint8 scratch, written in phase 0 and read in phase 1.
        scan_id: id of this scan, larger than any earlier one of this grid.
        chunk_n: voxels per chunk edge, or 0 to disable the chunk filter.
        chunk_offset: floor(chunk_n / 2); chunk c owns voxels [c*n - offset, (c+1)*n - offset).
        active: (X, Y, Z) uint8 lookup table of active chunks starting at chunk ``lut_lo``.
        box: (6,) int64 voxel box (lo, hi excluded) from ``active_box`` around the sensor:
            rays that end in it never leave active space and skip the filter.
        dirty: same shape as ``active``; set to 1 for every chunk whose endpoint cells
            changed (``mark_ray_chunks`` adds the chunks the rays passed).
        progress: (4,) int64 [phase, index, len(scan_blocks), blocks holding endpoints (the
            first of ``scan_blocks``, set after phase 0)]; in: where to resume, out: where
            it stopped.
        counters: (N_COUNTERS,) int64 accumulated statistics.
        endpoints_only: stop after phase 0 (the rays may then be marked by
            ``mark_rays_two_way`` before phase 1 handles whatever is left).

    Returns:
        True when phases 0 and 1 are done, False when capacity ran short (grow, call again).
    """
    n_end = endpoints.shape[0]
    cap_blocks = block_coords.shape[0]
    cap_table = table.shape[0]
    use_filter = chunk_n > 0

    # Cached chunk of the last visited voxel (chunk filter only).
    clo0 = clo1 = clo2 = np.int64(1)
    chi0 = chi1 = chi2 = np.int64(0)
    c_active = False
    d0 = d1 = d2 = 0
    changed = np.int64(0)
    dropped = np.int64(0)
    ray_voxels = np.int64(0)

    if progress[0] == 0:
        for i in range(progress[1], n_end):
            if (meta[META_ROWS] + 1) > cap_blocks or 2 * (meta[META_ROWS] + 1) > cap_table:
                progress[1] = i
                counters[COUNT_DROPPED] += dropped
                counters[COUNT_CHANGED] += changed
                return False
            x = np.int64(endpoints[i, 0])
            y = np.int64(endpoints[i, 1])
            z = np.int64(endpoints[i, 2])
            if use_filter:
                if x < clo0 or x >= chi0 or y < clo1 or y >= chi1 or z < clo2 or z >= chi2:
                    clo0, clo1, clo2, c_active, d0, d1, d2 = _enter_chunk(
                        x, y, z, chunk_n, chunk_offset, active, lut_lo
                    )
                    chi0, chi1, chi2 = clo0 + chunk_n, clo1 + chunk_n, clo2 + chunk_n
                if not c_active:
                    dropped += 1
                    ray_todo[i] = RAY_CAST
                    continue
            b = _get_or_create_block(table, block_coords, meta, x >> 3, y >> 3, z >> 3)
            if touched_scan[b] != scan_id:
                _begin_block_scan(
                    b, scan_id, touched, endpoint_mask, touched_scan, scan_blocks, progress
                )
            ci = _cell_index(x, y, z)
            word = ci >> 6
            bit = np.uint64(1) << np.uint64(ci & 63)
            if touched[b, word] & bit:
                ray_todo[i] = RAY_SKIP  # same endpoint voxel seen before: same ray
                continue
            touched[b, word] |= bit
            endpoint_mask[b, word] |= bit
            ray_todo[i] = RAY_CAST
            old = logodds[b, ci]
            created = not (mask[b, word] & bit)
            if created:
                mask[b, word] |= bit
                meta[META_CELLS] += 1
                old = 0
            if i < n_hits:
                new = min(old + hit_logodds, clamp_max)
            else:
                new = max(old + miss_logodds, clamp_min)
            logodds[b, ci] = new
            if created or new != old:
                changed += 1
                if use_filter:
                    dirty[d0, d1, d2] = 1
        progress[0] = 1
        progress[1] = 0
        progress[3] = progress[2]
        clo0 = clo1 = clo2 = np.int64(1)
        chi0 = chi1 = chi2 = np.int64(0)
        if endpoints_only:
            counters[COUNT_DROPPED] += dropped
            counters[COUNT_CHANGED] += changed
            return True

    if progress[0] == 1:
        stopped_at, visited = _mark_rays_range(
            table, block_coords, logodds, mask, meta, True,
            endpoints, origin, ray_todo, progress[1], n_end, scan_id,
            chunk_n, chunk_offset, active, lut_lo, box,
            touched, endpoint_mask, touched_scan, scan_blocks, progress[2:],
            touched_scan, scan_id, dirty,
        )  # fmt: skip
        ray_voxels += visited
        if stopped_at < n_end:
            progress[1] = stopped_at
            counters[COUNT_DROPPED] += dropped
            counters[COUNT_CHANGED] += changed
            counters[COUNT_RAY_VOXELS] += ray_voxels
            return False
        progress[0] = 2
        progress[1] = 0

    counters[COUNT_DROPPED] += dropped
    counters[COUNT_CHANGED] += changed
    counters[COUNT_RAY_VOXELS] += ray_voxels
    return True


@njit(cache=True, nogil=True, inline="always")
def _ray_of(
    endpoints: np.ndarray, i: Int, ox: Int, oy: Int, oz: Int
) -> tuple[Any, Any, Any, Any, Any, Any, Any]:
    """Ray ``i`` from the origin: |offset| and step sign per axis, and its number of steps."""
    dx = np.int64(endpoints[i, 0]) - ox
    dy = np.int64(endpoints[i, 1]) - oy
    dz = np.int64(endpoints[i, 2]) - oz
    sx = np.int64(1) if dx >= 0 else np.int64(-1)
    sy = np.int64(1) if dy >= 0 else np.int64(-1)
    sz = np.int64(1) if dz >= 0 else np.int64(-1)
    dx = abs(dx)
    dy = abs(dy)
    dz = abs(dz)
    return dx, dy, dz, sx, sy, sz, max(dx, max(dy, dz))


@njit(cache=True, nogil=True, inline="always")
def _ray_fits(n_steps: Int, meta: np.ndarray, block_coords: np.ndarray, table: np.ndarray) -> Any:
    """Whether the worst case of a ray (one new block per step) fits the capacity."""
    worst = meta[META_ROWS] + n_steps + 1
    return worst <= block_coords.shape[0] and 2 * worst <= table.shape[0]


@njit(cache=True, nogil=True, inline="always")
def _ray_filtered(
    use_filter: bool | np.bool_, endpoints: np.ndarray, i: Int, box: np.ndarray
) -> Any:
    """Whether ray ``i`` must test chunks: a filter is on and it ends outside ``box``."""
    return use_filter and not _in_box(endpoints[i, 0], endpoints[i, 1], endpoints[i, 2], box)


@njit(cache=True, nogil=True)
def _mark_rays_range(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    meta: np.ndarray,
    create: bool,
    endpoints: np.ndarray,
    origin: np.ndarray,
    ray_todo: np.ndarray,
    start: Int,
    stop: Int,
    scan_id: Int,
    chunk_n: Int,
    chunk_offset: Int,
    active: np.ndarray,
    lut_lo: np.ndarray,
    box: np.ndarray,
    target: np.ndarray,
    endpoint_target: np.ndarray,
    target_scan: np.ndarray,
    target_blocks: np.ndarray,
    target_count: np.ndarray,
    endpoint_scan: np.ndarray,
    endpoint_mark: Int,
    dirty: np.ndarray,
) -> tuple[Int, Int]:
    """Mark the cells that rays ``start .. stop-1`` pass in ``target`` (phase 1 of a scan).

    With ``create`` (the serial pass, ``target`` = ``touched``) missing blocks are created;
    before each ray the worst case must fit the capacity, else it stops at that ray.
    Without ``create`` it only reads the hash table, so two calls on disjoint ranges with
    disjoint targets can run at the same time; a ray that reaches a missing block is left
    as ``RAY_CAST`` for the serial pass. Every completed ray becomes ``RAY_SKIP``. Blocks
    first marked in this scan get their ``target``/``endpoint_target`` rows reset, their
    ``target_scan`` set to ``scan_id``, and are appended to ``target_blocks``
    (``target_count[0]`` of them).

    With chunks on block edges, a block first marked here that holds no endpoint of the
    scan (``endpoint_scan[b]`` is not ``endpoint_mark``, read before ``target_scan[b]`` is
    set) gets its chunk set in ``dirty``; ``mark_ray_chunks`` does the rest. The serial
    pass and the first thread give ``touched_scan`` and ``scan_id`` (a block they are first
    to mark holds no endpoint); the second thread gives its own ``shadow_scan``, which
    ``mark_endpoint_blocks`` set to ``-scan_id`` for the blocks holding endpoints, so it
    reads nothing the first thread writes.

    Returns:
        (index of the ray it stopped at, ``stop`` when all are done; voxels visited by the
        completed rays).
    """
    use_filter = chunk_n > 0
    ox = np.int64(origin[0])
    oy = np.int64(origin[1])
    oz = np.int64(origin[2])
    clo0 = clo1 = clo2 = np.int64(1)
    chi0 = chi1 = chi2 = np.int64(0)
    c_active = False
    visited = np.int64(0)
    # Rays that end in the active box around the sensor never leave active space and are
    # walked unfiltered. Other rays test their chunk: once per block they enter when chunk
    # edges fall on block edges (a multiple of 8 voxels, the usual case), else per voxel.
    aligned = chunk_n % 8 == 0 and chunk_offset % 8 == 0
    mark_at_touch = use_filter and aligned
    d0 = d1 = d2 = 0
    for i in range(start, stop):
        if ray_todo[i] == RAY_SKIP:
            continue
        dx, dy, dz, sx, sy, sz, n_steps = _ray_of(endpoints, i, ox, oy, oz)
        filtered = _ray_filtered(use_filter, endpoints, i, box)
        per_block_filter = filtered and aligned
        per_voxel_filter = filtered and not aligned
        if create and not _ray_fits(n_steps, meta, block_coords, table):
            return i, visited
        x = ox
        y = oy
        z = oz
        ex_err = ey_err = ez_err = _ray_error_start(n_steps)
        cbx = np.int64(-(2**40))
        cby = cbz = np.int64(0)
        b: Int = -1
        ray_visited = np.int64(0)
        complete = True
        block_inactive = False  # the current block lies in an inactive chunk (per block)
        for step in range(n_steps):
            if step > 0:
                x, y, z, ex_err, ey_err, ez_err = _ray_step(
                    x, y, z, ex_err, ey_err, ez_err, dx, dy, dz, sx, sy, sz, n_steps
                )
            if per_voxel_filter:
                if x < clo0 or x >= chi0 or y < clo1 or y >= chi1 or z < clo2 or z >= chi2:
                    clo0, clo1, clo2, c_active, _, _, _ = _enter_chunk(
                        x, y, z, chunk_n, chunk_offset, active, lut_lo
                    )
                    chi0, chi1, chi2 = clo0 + chunk_n, clo1 + chunk_n, clo2 + chunk_n
                if not c_active:
                    continue
            bx = x >> 3
            by = y >> 3
            bz = z >> 3
            if bx != cbx or by != cby or bz != cbz:
                cbx = bx
                cby = by
                cbz = bz
                if per_block_filter:
                    if x < clo0 or x >= chi0 or y < clo1 or y >= chi1 or z < clo2 or z >= chi2:
                        clo0, clo1, clo2, c_active, d0, d1, d2 = _enter_chunk(
                            x, y, z, chunk_n, chunk_offset, active, lut_lo
                        )
                        chi0, chi1, chi2 = clo0 + chunk_n, clo1 + chunk_n, clo2 + chunk_n
                    block_inactive = not c_active
                    if block_inactive:
                        continue
                if create:
                    b = _get_or_create_block(table, block_coords, meta, bx, by, bz)
                else:
                    b = _find_block(table, block_coords, bx, by, bz)
                    if b < 0:
                        complete = False
                        break
                if target_scan[b] != scan_id:
                    if mark_at_touch and endpoint_scan[b] != endpoint_mark:
                        if x < clo0 or x >= chi0 or y < clo1 or y >= chi1 or z < clo2 or z >= chi2:
                            clo0, clo1, clo2, c_active, d0, d1, d2 = _enter_chunk(
                                x, y, z, chunk_n, chunk_offset, active, lut_lo
                            )
                            chi0, chi1, chi2 = clo0 + chunk_n, clo1 + chunk_n, clo2 + chunk_n
                        dirty[d0, d1, d2] = 1
                    for w in range(MASK_WORDS):
                        target[b, w] = 0
                        endpoint_target[b, w] = 0
                    target_scan[b] = scan_id
                    target_blocks[target_count[0]] = b
                    target_count[0] += 1
            elif block_inactive:
                continue
            ray_visited += 1
            ci = _cell_index(x, y, z)
            target[b, ci >> 6] |= np.uint64(1) << np.uint64(ci & 63)
        if complete:
            ray_todo[i] = RAY_SKIP
            visited += ray_visited
    return stop, visited


@njit(cache=True, nogil=True, inline="always")
def _segment_end(p: Int, block_end: Int, chunk_n: Int, chunk_offset: Int) -> Int:
    """End (excluded) of the run of voxels up from ``p`` in its chunk, at most ``block_end``."""
    return min(block_end, ((p + chunk_offset) // chunk_n + 1) * chunk_n - chunk_offset)


@njit(cache=True, nogil=True, inline="always")
def _axis_edge(
    p: Int, o: Int, s: Int, d: Int, n_steps: Int, chunk_n: Int, chunk_offset: Int
) -> tuple[Any, Any, Any]:
    """The next block (or chunk) edge of one axis of a ray, from voxel ``p``.

    The walk of ``_ray_step`` has a closed form: after ``t`` steps an axis with offset
    ``d`` (of ``n_steps`` on the major axis) has moved ``floor((2 t d + n) / 2n)`` voxels,
    at most one a step, so it first reaches ``m`` voxels from the origin ``o`` at step
    ``t = ceil((2m - 1) n / 2d)``, and is then at ``o + s m``. ``chunk_n > 0`` adds the
    chunk edges (offset ``chunk_offset``) to the block edges.

    Returns:
        (``m``: voxels from the origin to the first voxel past the edge; ``t``, or
        ``n_steps`` when the axis never gets there; ``2d t - (2m - 1) n``, the remainder
        ``_axis_next_block_edge`` carries on).
    """
    if d == 0:
        return np.int64(0), n_steps, np.int64(0)
    if s > 0:
        edge = ((p >> 3) + 1) << 3
        if chunk_n > 0:
            edge = _segment_end(p, edge, chunk_n, chunk_offset)
        moves = edge - o
    else:
        edge = (p >> 3) << 3
        if chunk_n > 0:
            edge = max(edge, ((p + chunk_offset) // chunk_n) * chunk_n - chunk_offset)
        moves = o - (edge - 1)
    if moves > d:
        return moves, n_steps, np.int64(0)
    reach = (2 * moves - 1) * n_steps
    t = (reach + 2 * d - 1) // (2 * d)
    return moves, t, 2 * d * t - reach


@njit(cache=True, nogil=True, inline="always")
def _axis_next_block_edge(
    moves: Int, t: Int, rest: Int, d: Int, n_steps: Int, q: Int, r: Int
) -> tuple[Any, Any, Any]:
    """``_axis_edge`` for the block edge 8 voxels past the one at ``moves``, without a division.

    ``(q, r) = divmod(16 n, 2d)``, once per ray: 8 more voxels take ``16 n / 2d`` more
    steps, so ``t`` grows by ``q``, or ``q + 1`` where the remainder borrows.
    """
    moves += 8
    if moves > d:
        return moves, n_steps, rest
    t += q
    rest -= r
    if rest < 0:
        t += 1
        rest += 2 * d
    return moves, t, rest


@njit(cache=True, nogil=True, inline="always")
def _block_edge_stride(d: Int, n_steps: Int) -> tuple[Any, Any]:
    """``divmod(16 n, 2d)`` for ``_axis_next_block_edge`` (zeros for an axis that never moves)."""
    if d == 0:
        return np.int64(0), np.int64(0)
    q = (16 * n_steps) // (2 * d)
    return q, 16 * n_steps - 2 * d * q


@njit(cache=True, nogil=True, inline="always")
def _axis_cross(
    o: Int,
    s: Int,
    d: Int,
    n_steps: Int,
    edge: tuple[Any, Any, Any],
    stride: tuple[Any, Any],
    chunk_n: Int,
    chunk_offset: Int,
) -> tuple[Any, tuple[Any, Any, Any]]:
    """At the step an axis reaches its ``edge`` (``_axis_edge``): its voxel, its next edge.

    The axis is then exactly ``moves`` voxels from the origin. With block edges only
    (``chunk_n`` 0) the next edge is 8 voxels on and found without a division.
    """
    moves, t, rest = edge
    p = o + s * moves
    if chunk_n:
        return p, _axis_edge(p, o, s, d, n_steps, chunk_n, chunk_offset)
    return p, _axis_next_block_edge(moves, t, rest, d, n_steps, stride[0], stride[1])


# Blocks a block walk met lately, by hash (48 KiB): neighbouring rays cross the same blocks,
# and a hit here skips a probe of the hash table, which is megabytes and rarely in cache.
_SEEN_SLOTS = 4096


@njit(cache=True, nogil=True)
def create_ray_blocks(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    touched: np.ndarray,
    touched_scan: np.ndarray,
    meta: np.ndarray,
    endpoints: np.ndarray,
    origin: np.ndarray,
    ray_todo: np.ndarray,
    start: Int,
    chunk_n: Int,
    chunk_offset: Int,
    active: np.ndarray,
    lut_lo: np.ndarray,
    box: np.ndarray,
) -> Int:
    """Create the missing blocks of the ``RAY_CAST`` rays from ``start`` on, in ray order.

    Creates exactly the blocks, in exactly the order, that the serial pass of
    ``_mark_rays_range`` would (a ray's blocks in walk order, skipping voxels of inactive
    chunks), but walks from block edge to block edge (and chunk edge to chunk edge) instead
    of voxel by voxel. Marks nothing: the rays stay ``RAY_CAST`` for a marking pass. A
    block this call has already met is not looked up again while it stays in ``seen``
    (blocks are only created during a call, never removed or moved).

    Returns:
        The ray it stopped at when the worst case of a ray did not fit the capacity (grow,
        call again from there), else ``endpoints.shape[0]``.
    """
    use_filter = chunk_n > 0
    aligned = chunk_n % 8 == 0 and chunk_offset % 8 == 0
    ox = np.int64(origin[0])
    oy = np.int64(origin[1])
    oz = np.int64(origin[2])
    clo0 = clo1 = clo2 = np.int64(1)
    chi0 = chi1 = chi2 = np.int64(0)
    c_active = True
    n_end = endpoints.shape[0]
    seen = np.full((_SEEN_SLOTS, 3), FREE_ROW, dtype=np.int32)  # blocks met; FREE_ROW: none
    for i in range(start, n_end):
        if ray_todo[i] == RAY_SKIP:
            continue
        dx, dy, dz, sx, sy, sz, n_steps = _ray_of(endpoints, i, ox, oy, oz)
        if not _ray_fits(n_steps, meta, block_coords, table):
            return i
        filtered = _ray_filtered(use_filter, endpoints, i, box)
        edge_n = chunk_n if filtered and not aligned else 0
        x = ox
        y = oy
        z = oz
        edge_x = _axis_edge(x, ox, sx, dx, n_steps, edge_n, chunk_offset)
        edge_y = _axis_edge(y, oy, sy, dy, n_steps, edge_n, chunk_offset)
        edge_z = _axis_edge(z, oz, sz, dz, n_steps, edge_n, chunk_offset)
        stride_x = _block_edge_stride(dx, n_steps)
        stride_y = _block_edge_stride(dy, n_steps)
        stride_z = _block_edge_stride(dz, n_steps)
        step: Int = 0
        while step < n_steps:
            # Voxels up to the next edge step of any axis share one block and one chunk.
            if filtered and (
                x < clo0 or x >= chi0 or y < clo1 or y >= chi1 or z < clo2 or z >= chi2
            ):
                clo0, clo1, clo2, c_active, _, _, _ = _enter_chunk(
                    x, y, z, chunk_n, chunk_offset, active, lut_lo
                )
                chi0, chi1, chi2 = clo0 + chunk_n, clo1 + chunk_n, clo2 + chunk_n
            if c_active or not filtered:
                bx, by, bz = x >> 3, y >> 3, z >> 3
                h = _block_hash(bx, by, bz, _SEEN_SLOTS - 1)
                if seen[h, 0] != bx or seen[h, 1] != by or seen[h, 2] != bz:
                    _get_or_create_block(table, block_coords, meta, bx, by, bz)
                    seen[h, 0] = bx
                    seen[h, 1] = by
                    seen[h, 2] = bz
            step = min(edge_x[1], min(edge_y[1], edge_z[1]))
            if step >= n_steps:
                break
            if edge_x[1] == step:
                x, edge_x = _axis_cross(ox, sx, dx, n_steps, edge_x, stride_x, edge_n, chunk_offset)
            if edge_y[1] == step:
                y, edge_y = _axis_cross(oy, sy, dy, n_steps, edge_y, stride_y, edge_n, chunk_offset)
            if edge_z[1] == step:
                z, edge_z = _axis_cross(oz, sz, dz, n_steps, edge_z, stride_z, edge_n, chunk_offset)
    return n_end


@njit(cache=True, nogil=True)
def mark_endpoint_blocks(
    scan_blocks: np.ndarray, n_endpoint_blocks: Int, shadow_scan: np.ndarray, scan_id: Int
) -> None:
    """Set ``shadow_scan`` to ``-scan_id`` for the blocks holding the scan's endpoints.

    For ``mark_rays_two_way``'s second thread (see ``_mark_rays_range``); any value other
    than ``scan_id`` still means "shadow row not reset in this scan".
    """
    for j in range(n_endpoint_blocks):
        shadow_scan[scan_blocks[j]] = -scan_id


@njit(cache=True, nogil=True, parallel=True)
def mark_rays_two_way(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    meta: np.ndarray,
    endpoints: np.ndarray,
    origin: np.ndarray,
    ray_todo: np.ndarray,
    split: Int,
    scan_id: Int,
    chunk_n: Int,
    chunk_offset: Int,
    active: np.ndarray,
    lut_lo: np.ndarray,
    box: np.ndarray,
    dirty: np.ndarray,
    dirty_shadow: np.ndarray,
    touched: np.ndarray,
    endpoint_mask: np.ndarray,
    touched_scan: np.ndarray,
    scan_blocks: np.ndarray,
    scan_count: np.ndarray,
    shadow: np.ndarray,
    shadow_scan: np.ndarray,
    shadow_blocks: np.ndarray,
    shadow_count: np.ndarray,
    visited: np.ndarray,
) -> None:
    """Mark rays on two threads: ``0 .. split-1`` into ``touched``, the rest into ``shadow``.

    Neither half creates blocks (rays that need one stay for the serial pass) and each half
    writes only its own arrays (``dirty`` and ``dirty_shadow`` too), so the outcome does
    not depend on timing; ``apply_ray_misses`` reads both. Call ``mark_endpoint_blocks``
    once per scan first.
    """
    n_end = endpoints.shape[0]
    for half in prange(2):
        if half == 0:
            visited[0] = _mark_rays_range(
                table, block_coords, logodds, mask, meta, False,
                endpoints, origin, ray_todo, 0, split, scan_id,
                chunk_n, chunk_offset, active, lut_lo, box,
                touched, endpoint_mask, touched_scan, scan_blocks, scan_count,
                touched_scan, scan_id, dirty,
            )[1]  # fmt: skip
        else:
            visited[1] = _mark_rays_range(
                table, block_coords, logodds, mask, meta, False,
                endpoints, origin, ray_todo, split, n_end, scan_id,
                chunk_n, chunk_offset, active, lut_lo, box,
                shadow, shadow, shadow_scan, shadow_blocks, shadow_count,
                shadow_scan, -scan_id, dirty_shadow,
            )[1]  # fmt: skip


@njit(cache=True, nogil=True, inline="always")
def _apply_word_misses(
    b: Int,
    w: Int,
    bits: np.uint64,
    mask: np.ndarray,
    logodds: np.ndarray,
    miss_logodds: Int,
    clamp_min: Int,
) -> tuple[Int, Int]:
    """One miss update for the cells ``bits`` of word ``w`` of block ``b``: (created, changed)."""
    created = 0
    changed = 0
    new_cells = bits & ~mask[b, w]
    mask[b, w] |= bits
    while bits:
        k = _lowest_bit_index(bits)
        bits &= bits - np.uint64(1)
        ci = w * 64 + k
        bit = np.uint64(1) << np.uint64(k)
        fresh = (new_cells & bit) != 0
        old = 0 if fresh else logodds[b, ci]
        new = max(old + miss_logodds, clamp_min)
        logodds[b, ci] = new
        if fresh:
            created += 1
            changed += 1
        elif new != old:
            changed += 1
    return created, changed


@njit(cache=True, nogil=True, inline="always")
def _ray_marked_block(
    j: Int,
    scan_blocks: np.ndarray,
    n_scan_blocks: Int,
    shadow_blocks: np.ndarray,
    touched_scan: np.ndarray,
    shadow_scan: np.ndarray,
    scan_id: Int,
) -> tuple[Any, bool, bool]:
    """Block ``j`` of the scan's two block lists: (row, in the first list, marked by the second).

    The row is -1 for a block of the second list that is in the first too (it is handled
    there).
    """
    if j < n_scan_blocks:
        b = np.int64(scan_blocks[j])
        return b, True, shadow_scan[b] == scan_id
    b = np.int64(shadow_blocks[j - n_scan_blocks])
    if touched_scan[b] == scan_id:
        return np.int64(-1), False, False
    return b, False, True


@njit(cache=True, nogil=True, inline="always")
def _ray_marks(
    b: Int,
    w: Int,
    first: bool,
    second: bool,
    touched: np.ndarray,
    endpoint_mask: np.ndarray,
    shadow: np.ndarray,
) -> np.uint64:
    """Word ``w`` of block ``b``'s cells marked by rays and not endpoints of the scan."""
    bits = touched[b, w] if first else np.uint64(0)
    if second:
        bits |= shadow[b, w]
    if first:  # a block only the second thread marked holds no endpoint of this scan
        bits &= ~endpoint_mask[b, w]
    return bits


@njit(cache=True, nogil=True, parallel=True)
def apply_ray_misses(
    scan_blocks: np.ndarray,
    n_scan_blocks: Int,
    shadow_blocks: np.ndarray,
    n_shadow_blocks: Int,
    touched: np.ndarray,
    touched_scan: np.ndarray,
    endpoint_mask: np.ndarray,
    shadow: np.ndarray,
    shadow_scan: np.ndarray,
    scan_id: Int,
    mask: np.ndarray,
    logodds: np.ndarray,
    miss_logodds: Int,
    clamp_min: Int,
) -> tuple[Int, Int]:
    """One miss update for every ray-marked, non-endpoint cell of the scan's blocks.

    A cell is ray-marked when its bit is set in ``touched`` or, for blocks whose
    ``shadow_scan`` is ``scan_id``, in ``shadow`` (the second marking thread's marks, read
    here instead of being merged first). Every block of either list is updated once: a
    block in both lists with the first, a block only the second thread marked (it holds no
    endpoint) with the second. Blocks are independent, so they are shared out between
    threads; the result does not depend on the thread count.

    Returns:
        (cells created, cells created or changed).
    """
    created = 0
    changed = 0
    for j in prange(n_scan_blocks + n_shadow_blocks):
        b, first, second = _ray_marked_block(
            j, scan_blocks, n_scan_blocks, shadow_blocks, touched_scan, shadow_scan, scan_id
        )
        if b < 0:
            continue
        for w in range(MASK_WORDS):
            bits = _ray_marks(b, w, first, second, touched, endpoint_mask, shadow)
            if bits:
                c, x = _apply_word_misses(b, w, bits, mask, logodds, miss_logodds, clamp_min)
                created += c
                changed += x
    return created, changed


@njit(cache=True, nogil=True)
def mark_ray_chunks(
    scan_blocks: np.ndarray,
    n_scan_blocks: Int,
    shadow_blocks: np.ndarray,
    n_shadow_blocks: Int,
    touched: np.ndarray,
    touched_scan: np.ndarray,
    endpoint_mask: np.ndarray,
    shadow: np.ndarray,
    shadow_scan: np.ndarray,
    scan_id: Int,
    n_endpoint_blocks: Int,
    block_coords: np.ndarray,
    chunk_n: Int,
    chunk_offset: Int,
    lut_lo: np.ndarray,
    dirty: np.ndarray,
) -> None:
    """Set ``dirty`` for every chunk holding a ray-marked, non-endpoint cell of the scan.

    The cells are those ``apply_ray_misses`` updates; rays mark active chunks only, so each
    lies in ``dirty``'s table. With chunks on block edges the marking pass set the chunks
    of the blocks without endpoints already, so only the ``n_endpoint_blocks`` blocks that
    hold endpoints (the first of ``scan_blocks``) are left. The blocks come in ray order,
    so most lie in the chunk of the block before: a block inside a chunk already dirty is
    not read at all. A block that chunk edges cut (chunks that are not a multiple of 8
    voxels) is split into its per-chunk parts, each tested against its bit pattern.
    """
    n_blocks = n_scan_blocks + n_shadow_blocks
    if chunk_n % 8 == 0 and chunk_offset % 8 == 0:
        n_blocks = n_endpoint_blocks
    clo0 = clo1 = clo2 = np.int64(1)  # the chunk of the last block that lay inside one
    chi0 = chi1 = chi2 = np.int64(0)
    d0 = d1 = d2 = 0
    for j in range(n_blocks):
        b = np.int64(scan_blocks[j] if j < n_scan_blocks else shadow_blocks[j - n_scan_blocks])
        x0 = np.int64(block_coords[b, 0]) << 3
        y0 = np.int64(block_coords[b, 1]) << 3
        z0 = np.int64(block_coords[b, 2]) << 3
        if not (clo0 <= x0 and x0 + 8 <= chi0 and clo1 <= y0 and y0 + 8 <= chi1
                and clo2 <= z0 and z0 + 8 <= chi2):  # fmt: skip
            clo0, clo1, clo2, _, d0, d1, d2 = _enter_chunk(
                x0, y0, z0, chunk_n, chunk_offset, dirty, lut_lo
            )
            chi0, chi1, chi2 = clo0 + chunk_n, clo1 + chunk_n, clo2 + chunk_n
            cut = x0 + 8 > chi0 or y0 + 8 > chi1 or z0 + 8 > chi2  # by chunk edges
            if cut:
                clo0 = clo1 = clo2 = np.int64(1)
                chi0 = chi1 = chi2 = np.int64(0)
        else:
            cut = False
        if not cut and dirty[d0, d1, d2]:
            continue  # read no further: the common case
        b, first, second = _ray_marked_block(
            j, scan_blocks, n_scan_blocks, shadow_blocks, touched_scan, shadow_scan, scan_id
        )
        if b < 0:
            continue
        if cut:
            _mark_cut_block(
                b, first, second, touched, endpoint_mask, shadow, x0, y0, z0,
                chunk_n, chunk_offset, lut_lo, dirty,
            )  # fmt: skip
            continue
        for w in range(MASK_WORDS):
            if _ray_marks(b, w, first, second, touched, endpoint_mask, shadow):
                dirty[d0, d1, d2] = 1
                break


@njit(cache=True, nogil=True)
def _mark_cut_block(
    b: Int,
    first: bool,
    second: bool,
    touched: np.ndarray,
    endpoint_mask: np.ndarray,
    shadow: np.ndarray,
    x0: Int,
    y0: Int,
    z0: Int,
    chunk_n: Int,
    chunk_offset: Int,
    lut_lo: np.ndarray,
    dirty: np.ndarray,
) -> None:
    """``mark_ray_chunks`` for block ``b`` (lowest voxel x0, y0, z0) that chunk edges cut.

    A part whose chunk is dirty already is not read.
    """
    xa = x0
    while xa < x0 + 8:
        xb = _segment_end(xa, x0 + 8, chunk_n, chunk_offset)
        i = (xa + chunk_offset) // chunk_n - lut_lo[0]
        ya = y0
        while ya < y0 + 8:
            yb = _segment_end(ya, y0 + 8, chunk_n, chunk_offset)
            j = (ya + chunk_offset) // chunk_n - lut_lo[1]
            plane = _plane_bits(xa - x0, xb - x0, ya - y0, yb - y0)
            za = z0
            while za < z0 + 8:
                zb = _segment_end(za, z0 + 8, chunk_n, chunk_offset)
                m = (za + chunk_offset) // chunk_n - lut_lo[2]
                if not dirty[i, j, m]:
                    for w in range(za - z0, zb - z0):  # word w holds the cells with z = w
                        marks = _ray_marks(b, w, first, second, touched, endpoint_mask, shadow)
                        if marks & plane:
                            dirty[i, j, m] = 1
                            break
                za = zb
            ya = yb
        xa = xb


@njit(cache=True, nogil=True)
def lookup_cells(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    voxels: np.ndarray,
    out_logodds: np.ndarray,
    out_exists: np.ndarray,
) -> None:
    """Log-odds of each voxel (0 where the cell does not exist) and whether it exists."""
    for i in range(voxels.shape[0]):
        x = np.int64(voxels[i, 0])
        y = np.int64(voxels[i, 1])
        z = np.int64(voxels[i, 2])
        b = _find_block(table, block_coords, x >> 3, y >> 3, z >> 3)
        out_logodds[i] = 0
        out_exists[i] = False
        if b < 0:
            continue
        ci = _cell_index(x, y, z)
        if mask[b, ci >> 6] & (np.uint64(1) << np.uint64(ci & 63)):
            out_logodds[i] = logodds[b, ci]
            out_exists[i] = True


@njit(cache=True, nogil=True, inline="always")
def _in_box(x: Int, y: Int, z: Int, box: tuple[Int, Int, Int, Int, Int, Int] | np.ndarray) -> bool:
    """Whether (x, y, z) lies in the half-open box (lo0, lo1, lo2, hi0, hi1, hi2)."""
    return not (x < box[0] or y < box[1] or z < box[2] or x >= box[3] or y >= box[4] or z >= box[5])


@njit(cache=True, nogil=True, inline="always")
def _box(lo: np.ndarray, hi: np.ndarray) -> tuple[Int, Int, Int, Int, Int, Int]:
    """The box [lo, hi) as six scalars (kept in registers by the callers' loops)."""
    return (
        np.int64(lo[0]),
        np.int64(lo[1]),
        np.int64(lo[2]),
        np.int64(hi[0]),
        np.int64(hi[1]),
        np.int64(hi[2]),
    )


@njit(cache=True, nogil=True, inline="always")
def _squared_distance(cloud: np.ndarray, i: Int, sensor: np.ndarray) -> float:
    """Squared distance of point ``i`` from the sensor, or -1 if a coordinate is not finite."""
    x, y, z = cloud[i, 0], cloud[i, 1], cloud[i, 2]
    if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
        return -1.0
    dx, dy, dz = x - sensor[0], y - sensor[1], z - sensor[2]
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True)
def scan_endpoint_voxels(
    cloud: np.ndarray, sensor: np.ndarray, max_range: float, inv_resolution: float
) -> tuple[np.ndarray, Int, Int, bool]:
    """Endpoint voxels of a cloud: hits first, then max-range misses, each in cloud order.

    The arithmetic of the numpy steps it replaces, operation for operation (the same
    float64 results): a point whose squared distance from the sensor is at least
    ``max_range^2`` becomes ``sensor + (delta / sqrt(squared)) * max_range``; every
    endpoint becomes ``floor(p * inv_resolution)`` per axis. Points with a non-finite
    coordinate are dropped.

    Args:
        cloud: (N, 3) float64 points; sensor: (3,) float64, finite.

    Returns:
        (endpoints (E, 3) int32, hits, non-finite points, whether every endpoint index
        fits int32; if not, the endpoints are not all written and must not be used).
    """
    n = cloud.shape[0]
    limit_sq = max_range * max_range
    hits = 0
    misses = 0
    for i in range(n):
        squared = _squared_distance(cloud, i, sensor)
        if squared >= limit_sq:
            misses += 1
        elif squared >= 0.0:
            hits += 1
    nonfinite = n - hits - misses
    out = np.zeros((hits + misses, 3), dtype=np.int32)
    hit = 0
    miss = hits
    for i in range(n):
        squared = _squared_distance(cloud, i, sensor)
        if squared < 0.0:
            continue
        x, y, z = cloud[i, 0], cloud[i, 1], cloud[i, 2]
        if squared >= limit_sq:
            root = np.sqrt(squared)
            x = sensor[0] + ((x - sensor[0]) / root) * max_range
            y = sensor[1] + ((y - sensor[1]) / root) * max_range
            z = sensor[2] + ((z - sensor[2]) / root) * max_range
            row = miss
            miss += 1
        else:
            row = hit
            hit += 1
        for axis, value in enumerate((x, y, z)):
            scaled = np.floor(value * inv_resolution)
            if not (scaled >= -INT32_LIMIT and scaled < INT32_LIMIT):
                return out, hits, nonfinite, False
            out[row, axis] = np.int32(scaled)
    return out, hits, nonfinite, True


@njit(cache=True, nogil=True)
def count_outside_heights(points: np.ndarray, min_z: float, max_z: float) -> Int:
    """Number of (N, 3) points with z < min_z or z > max_z (a NaN z is neither)."""
    outside = 0
    for i in range(points.shape[0]):
        z = points[i, 2]
        if z < min_z or z > max_z:
            outside += 1
    return outside


@njit(cache=True, nogil=True)
def take_touched(
    active: np.ndarray,
    touched: np.ndarray,
    lut_lo: np.ndarray,
    clean_entry: Int,
    dirty_entry: Int,
    box_lo: np.ndarray,
    box_hi: np.ndarray,
) -> np.ndarray:
    """Chunks an update touched whose ``active`` entry is ``clean_entry``; clears ``touched``.

    Args:
        active: (X, Y, Z) uint8 table of chunks from chunk ``lut_lo``; the entries returned
            are set to ``dirty_entry``.
        touched: (X, Y, Z) uint8, nonzero where the update touched a chunk; all zero after,
            provided every nonzero entry lies in the box.
        box_lo, box_hi: (3,) int64 table indices, the box [box_lo, box_hi) to look in
            (within the table).

    Returns:
        (K, 3) int64 chunk keys, in the table's C order.
    """
    keys = np.zeros((0, 3), dtype=np.int64)
    count = 0
    for i in range(box_lo[0], box_hi[0]):
        for j in range(box_lo[1], box_hi[1]):
            for m in range(box_lo[2], box_hi[2]):
                if touched[i, j, m] and active[i, j, m] == clean_entry:
                    if count == keys.shape[0]:
                        grown = np.zeros((2 * count + 8, 3), dtype=np.int64)
                        grown[:count] = keys[:count]
                        keys = grown
                    active[i, j, m] = dirty_entry
                    keys[count, 0] = i + lut_lo[0]
                    keys[count, 1] = j + lut_lo[1]
                    keys[count, 2] = m + lut_lo[2]
                    count += 1
                touched[i, j, m] = 0
    return keys[:count]


@njit(cache=True, nogil=True)
def count_outside_box(voxels: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> Int:
    """Number of (K, 3) voxels outside the half-open box [lo, hi)."""
    outside = 0
    box = _box(lo, hi)
    for i in range(voxels.shape[0]):
        if not _in_box(voxels[i, 0], voxels[i, 1], voxels[i, 2], box):
            outside += 1
    return outside


@njit(cache=True, nogil=True)
def gather_cells(
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    n_blocks: Int,
    lo_logodds: Int,
    hi_logodds: Int,
    out_voxels: np.ndarray,
    out_logodds: np.ndarray,
) -> Int:
    """Write every existing cell with lo_logodds <= value <= hi_logodds.

    ``out_voxels``/``out_logodds`` may have zero rows to only count. Returns the count.
    """
    count = 0
    capacity = out_voxels.shape[0]
    for b in range(n_blocks):
        bx = np.int64(block_coords[b, 0]) << 3
        by = np.int64(block_coords[b, 1]) << 3
        bz = np.int64(block_coords[b, 2]) << 3
        for w in range(MASK_WORDS):
            word = mask[b, w]
            if word == 0:
                continue
            for k in range(64):
                if not ((word >> np.uint64(k)) & np.uint64(1)):
                    continue
                ci = w * 64 + k
                x = bx + (ci & 7)
                y = by + ((ci >> 3) & 7)
                z = bz + (ci >> 6)
                value = logodds[b, ci]
                if value < lo_logodds or value > hi_logodds:
                    continue
                if count < capacity:
                    out_voxels[count, 0] = x
                    out_voxels[count, 1] = y
                    out_voxels[count, 2] = z
                    out_logodds[count] = value
                count += 1
    return count


@njit(cache=True, nogil=True)
def set_cells(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    touched: np.ndarray,
    touched_scan: np.ndarray,
    meta: np.ndarray,
    voxels: np.ndarray,
    values: np.ndarray,
    progress: np.ndarray,
) -> bool:
    """Create or overwrite cells (e.g. a chunk read from disk). Resumable like ``insert_scan``."""
    cap_blocks = block_coords.shape[0]
    cap_table = table.shape[0]
    for i in range(progress[0], voxels.shape[0]):
        if (meta[META_ROWS] + 1) > cap_blocks or 2 * (meta[META_ROWS] + 1) > cap_table:
            progress[0] = i
            return False
        x = np.int64(voxels[i, 0])
        y = np.int64(voxels[i, 1])
        z = np.int64(voxels[i, 2])
        b = _get_or_create_block(table, block_coords, meta, x >> 3, y >> 3, z >> 3)
        ci = _cell_index(x, y, z)
        w = ci >> 6
        bit = np.uint64(1) << np.uint64(ci & 63)
        if not (mask[b, w] & bit):
            mask[b, w] |= bit
            meta[META_CELLS] += 1
        logodds[b, ci] = values[i]
    progress[0] = voxels.shape[0]
    return True


@njit(cache=True, nogil=True)
def count_block_runs(voxels: np.ndarray) -> Int:
    """Number of runs of consecutive cells of ``voxels`` (K, 3) that share a block."""
    runs = 0
    pbx = pby = pbz = np.int64(0)
    for i in range(voxels.shape[0]):
        bx = np.int64(voxels[i, 0]) >> 3
        by = np.int64(voxels[i, 1]) >> 3
        bz = np.int64(voxels[i, 2]) >> 3
        if i == 0 or bx != pbx or by != pby or bz != pbz:
            runs += 1
            pbx, pby, pbz = bx, by, bz
    return runs


@njit(cache=True, nogil=True)
def group_cells(
    voxels: np.ndarray,
    values: np.ndarray,
    out_coords: np.ndarray,
    out_logodds: np.ndarray,
    out_mask: np.ndarray,
) -> Int:
    """One block row per run of ``count_block_runs``: coordinates, log-odds row, mask.

    ``out_logodds`` (R, 512) and ``out_mask`` (R, 8) must be zero. Returns the cells set
    (a voxel given twice in one run counts once; its last value wins).
    """
    j = -1
    cells = 0
    pbx = pby = pbz = np.int64(0)
    for i in range(voxels.shape[0]):
        x = np.int64(voxels[i, 0])
        y = np.int64(voxels[i, 1])
        z = np.int64(voxels[i, 2])
        bx, by, bz = x >> 3, y >> 3, z >> 3
        if j < 0 or bx != pbx or by != pby or bz != pbz:
            j += 1
            out_coords[j, 0] = bx
            out_coords[j, 1] = by
            out_coords[j, 2] = bz
            pbx, pby, pbz = bx, by, bz
        ci = _cell_index(x, y, z)
        bit = np.uint64(1) << np.uint64(ci & 63)
        if not (out_mask[j, ci >> 6] & bit):
            out_mask[j, ci >> 6] |= bit
            cells += 1
        out_logodds[j, ci] = values[i]
    return cells


@njit(cache=True, nogil=True)
def set_blocks(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    touched: np.ndarray,
    touched_scan: np.ndarray,
    meta: np.ndarray,
    coords: np.ndarray,
    values: np.ndarray,
    cells_mask: np.ndarray,
) -> None:
    """Create or overwrite the cells of block rows (``set_cells`` a block at a time).

    A block that does not exist yet takes the row as a whole (``values`` rows are zero
    outside their mask); in an existing one only the masked cells are written. The caller
    made room for ``len(coords)`` more blocks.

    Args:
        coords: (B, 3) int32 block coordinates; values (B, 512) int32; cells_mask (B, 8)
            uint64.
    """
    for j in range(coords.shape[0]):
        slot = _find_slot(table, block_coords, coords[j, 0], coords[j, 1], coords[j, 2])
        b = table[slot, 3]
        if b < 0:  # a new block: copy the row
            b = _create_block(
                table, block_coords, meta, slot, coords[j, 0], coords[j, 1], coords[j, 2]
            )
            for i in range(LEAF_CELLS):
                logodds[b, i] = values[j, i]
            for w in range(MASK_WORDS):
                mask[b, w] = cells_mask[j, w]
                meta[META_CELLS] += _popcount(cells_mask[j, w])
            continue
        for w in range(MASK_WORDS):
            bits = cells_mask[j, w]
            meta[META_CELLS] += _popcount(bits & ~mask[b, w])
            mask[b, w] |= bits
            while bits:
                k = _lowest_bit_index(bits)
                bits &= bits - np.uint64(1)
                ci = w * 64 + k
                logodds[b, ci] = values[j, ci]


@njit(cache=True, nogil=True)
def ray_walk(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> Int:
    """Write the voxels of the integer walk from ``a`` to ``b`` (``a`` included, ``b`` not).

    ``out`` needs ``max(|b - a|)`` rows. Returns the number of voxels written.
    """
    dx = np.int64(b[0]) - a[0]
    dy = np.int64(b[1]) - a[1]
    dz = np.int64(b[2]) - a[2]
    sx = 1 if dx >= 0 else -1
    sy = 1 if dy >= 0 else -1
    sz = 1 if dz >= 0 else -1
    dx = abs(dx)
    dy = abs(dy)
    dz = abs(dz)
    n_steps = max(dx, max(dy, dz))
    x = np.int64(a[0])
    y = np.int64(a[1])
    z = np.int64(a[2])
    ex = ey = ez = _ray_error_start(n_steps)
    for step in range(n_steps):
        if step > 0:
            x, y, z, ex, ey, ez = _ray_step(x, y, z, ex, ey, ez, dx, dy, dz, sx, sy, sz, n_steps)
        out[step, 0] = x
        out[step, 1] = y
        out[step, 2] = z
    return n_steps


@njit(cache=True, nogil=True)
def box_blocks_in_file_order(
    table: np.ndarray, block_coords: np.ndarray, meta: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """Indices of the existing blocks that intersect the voxel box [lo, hi), in file order.

    Bonxai's order: 32^3 roots lexicographically by (x, y, z), then the inner index
    ascending. Blocks are found through the hash table (cost ~ blocks in the box, not in
    the grid).
    """
    span = 1
    for axis in range(3):
        span *= ((hi[axis] - 1) >> 3) - (lo[axis] >> 3) + 1
    order = np.zeros(min(span, meta[META_ROWS]), dtype=np.int64)
    n = 0
    for rx in range(lo[0] >> 5, ((hi[0] - 1) >> 5) + 1):
        for ry in range(lo[1] >> 5, ((hi[1] - 1) >> 5) + 1):
            for rz in range(lo[2] >> 5, ((hi[2] - 1) >> 5) + 1):
                for inner in range(64):
                    bx = rx * 4 + (inner & 3)
                    by = ry * 4 + ((inner >> 2) & 3)
                    bz = rz * 4 + (inner >> 4)
                    x0, y0, z0 = bx << 3, by << 3, bz << 3
                    if x0 + 8 <= lo[0] or x0 >= hi[0] or y0 + 8 <= lo[1] or y0 >= hi[1]:
                        continue
                    if z0 + 8 <= lo[2] or z0 >= hi[2]:
                        continue
                    b = _find_block(table, block_coords, bx, by, bz)
                    if b >= 0:
                        order[n] = b
                        n += 1
    return order[:n]


@njit(cache=True, nogil=True, inline="always")
def _plane_bits(x_lo: Int, x_hi: Int, y_lo: Int, y_hi: Int) -> np.uint64:
    """Bits of one mask word (a z layer of a block: bit x + 8 y) in a rectangle of it.

    The rectangle is x in [x_lo, x_hi), y in [y_lo, y_hi), relative to the block, with
    x_lo, y_lo >= 0 and x_hi, y_hi <= 8.
    """
    if x_lo >= x_hi or y_lo >= y_hi:
        return np.uint64(0)
    row = np.uint64(((1 << x_hi) - 1) ^ ((1 << x_lo) - 1))
    plane = np.uint64(0)
    for y in range(y_lo, y_hi):
        plane |= row << np.uint64(8 * y)
    return plane


@njit(cache=True, nogil=True, inline="always")
def _box_cut(
    x0: Int, y0: Int, z0: Int, box: tuple[Int, Int, Int, Int, Int, Int]
) -> tuple[np.uint64, Int, Int]:
    """The part of the block at (x0, y0, z0) inside ``box``, as mask words.

    Returns:
        (plane, w_lo, w_hi): the in-box bits of mask words (z layers) w_lo <= w < w_hi are
        ``plane``; the other words have none.
    """
    plane = _plane_bits(
        max(box[0] - x0, 0), min(box[3] - x0, 8), max(box[1] - y0, 0), min(box[4] - y0, 8)
    )
    return plane, max(box[2] - z0, 0), min(box[5] - z0, 8)


@njit(cache=True, nogil=True, inline="always")
def _emit_cells(
    word: np.uint64,
    w: Int,
    x0: Int,
    y0: Int,
    z0: Int,
    logodds: np.ndarray,
    row: Int,
    out_voxels: np.ndarray,
    out_logodds: np.ndarray,
    count: Int,
) -> Int:
    """Write the cells of mask word ``w`` of the block at (x0, y0, z0), bits ascending.

    Log-odds come from ``logodds[row]``; output rows from ``count`` on. Returns the next row.
    """
    while word:
        k = _lowest_bit_index(word)
        word &= word - np.uint64(1)
        ci = w * 64 + k
        out_voxels[count, 0] = x0 + (ci & 7)
        out_voxels[count, 1] = y0 + ((ci >> 3) & 7)
        out_voxels[count, 2] = z0 + (ci >> 6)
        out_logodds[count] = logodds[row, ci]
        count += 1
    return count


@njit(cache=True, nogil=True)
def take_box_ordered(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    touched: np.ndarray,
    touched_scan: np.ndarray,
    meta: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    out_voxels: np.ndarray,
    out_logodds: np.ndarray,
    remove: bool,
) -> Int:
    """Collect (and optionally delete) the cells in the voxel box [lo, hi) in Bonxai file order.

    Order: the blocks of ``box_blocks_in_file_order``, then leaf index ascending, which is
    the order the Bonxai writer emits.

    Args:
        lo, hi: (3,) int64 half-open voxel box.
        out_voxels: (K, 3) int32, K >= number of cells in the box.
        out_logodds: (K,) int32.
        remove: delete the collected cells and drop blocks left empty.

    Returns:
        The number of cells written.
    """
    box = _box(lo, hi)
    order = box_blocks_in_file_order(table, block_coords, meta, lo, hi)
    count: Int = 0
    for b in order:
        x0 = np.int64(block_coords[b, 0]) << 3
        y0 = np.int64(block_coords[b, 1]) << 3
        z0 = np.int64(block_coords[b, 2]) << 3
        plane, w_lo, w_hi = _box_cut(x0, y0, z0, box)
        plane = np.uint64(plane)  # a Python int when this kernel runs as .py_func
        any_left = False
        for w in range(MASK_WORDS):
            word = mask[b, w]
            taken = word & (plane if w_lo <= w < w_hi else np.uint64(0))
            count = _emit_cells(taken, w, x0, y0, z0, logodds, b, out_voxels, out_logodds, count)
            if remove:
                meta[META_CELLS] -= _popcount(taken)
                mask[b, w] = word ^ taken
                if word ^ taken:
                    any_left = True
        if remove and not any_left:
            _free_block(table, block_coords, logodds, mask, touched, touched_scan, meta, b)
    return count


@njit(cache=True, nogil=True, inline="always")
def _popcount(word: np.uint64) -> Int:
    count = 0
    while word:
        word &= word - np.uint64(1)
        count += 1
    return count


@njit(cache=True, nogil=True, inline="always")
def _box_block_cells(
    mask: np.ndarray,
    b: Int,
    x0: Int,
    y0: Int,
    z0: Int,
    box: tuple[Int, Int, Int, Int, Int, Int],
    remove: bool,
) -> Int:
    """Cells of block ``b`` (lowest voxel x0, y0, z0) inside ``box``; ``remove`` clears them."""
    plane, w_lo, w_hi = _box_cut(x0, y0, z0, box)
    found = 0
    for w in range(w_lo, w_hi):
        word = mask[b, w]
        found += _popcount(word & plane)
        if remove:
            mask[b, w] = word & ~plane
    return found


@njit(cache=True, nogil=True)
def count_box_cells(
    table: np.ndarray, block_coords: np.ndarray, mask: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> Int:
    """Number of existing cells in the half-open voxel box [lo, hi) (hash lookups per block).

    Sizes the outputs of ``take_box_ordered`` exactly, so no oversized buffer is written.
    """
    box = _box(lo, hi)
    count = 0
    for bx in range(box[0] >> 3, ((box[3] - 1) >> 3) + 1):
        for by in range(box[1] >> 3, ((box[4] - 1) >> 3) + 1):
            for bz in range(box[2] >> 3, ((box[5] - 1) >> 3) + 1):
                b = _find_block(table, block_coords, bx, by, bz)
                if b >= 0:
                    count += _box_block_cells(mask, b, bx << 3, by << 3, bz << 3, box, False)
    return count


@njit(cache=True, nogil=True)
def copy_blocks(
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    order: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    out_coords: np.ndarray,
    out_logodds: np.ndarray,
    out_mask: np.ndarray,
) -> Int:
    """Copy blocks ``order`` (from ``box_blocks_in_file_order``), masks cut to [lo, hi).

    ``cells_of_blocks`` on the copies yields exactly the cells ``take_box_ordered`` would,
    in the same order: a row copy per block instead of four writes per cell, cheap enough
    for the mapping thread.

    Args:
        out_coords: (B, 3) int32 block coordinates, B = len(order).
        out_logodds: (B, 512) int32.
        out_mask: (B, 8) uint64.

    Returns:
        The number of cells in the copied masks.
    """
    box = _box(lo, hi)
    cells = 0
    for j in range(order.shape[0]):
        b = order[j]
        for axis in range(3):
            out_coords[j, axis] = block_coords[b, axis]
        x0 = np.int64(block_coords[b, 0]) << 3
        y0 = np.int64(block_coords[b, 1]) << 3
        z0 = np.int64(block_coords[b, 2]) << 3
        plane, w_lo, w_hi = _box_cut(x0, y0, z0, box)
        plane = np.uint64(plane)  # a Python int when this kernel runs as .py_func
        for w in range(MASK_WORDS):
            word = mask[b, w] & (plane if w_lo <= w < w_hi else np.uint64(0))
            out_mask[j, w] = word
            cells += _popcount(word)
        for i in range(LEAF_CELLS):
            out_logodds[j, i] = logodds[b, i]
    return cells


@njit(cache=True, nogil=True)
def cells_of_blocks(
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    out_voxels: np.ndarray,
    out_logodds: np.ndarray,
) -> Int:
    """The cells of copied blocks, block by block, mask words and bits ascending.

    Args:
        block_coords: (B, 3) int32; logodds (B, 512) int32; mask (B, 8) uint64.
        out_voxels: (K, 3) int32 and out_logodds (K,) int32, K = the masks' cell count.

    Returns:
        The number of cells written.
    """
    count: Int = 0
    for j in range(block_coords.shape[0]):
        x0 = np.int64(block_coords[j, 0]) << 3
        y0 = np.int64(block_coords[j, 1]) << 3
        z0 = np.int64(block_coords[j, 2]) << 3
        for w in range(MASK_WORDS):
            count = _emit_cells(
                mask[j, w], w, x0, y0, z0, logodds, j, out_voxels, out_logodds, count
            )
    return count


@njit(cache=True, nogil=True)
def remove_box(
    table: np.ndarray,
    block_coords: np.ndarray,
    logodds: np.ndarray,
    mask: np.ndarray,
    touched: np.ndarray,
    touched_scan: np.ndarray,
    meta: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
) -> Int:
    """Delete every cell in the voxel box [lo, hi) and the blocks left empty; no output.

    The same cells and blocks go as with ``take_box_ordered(..., remove=True)``, and their
    rows are freed. Returns the number of cells deleted.
    """
    box = _box(lo, hi)
    removed = 0
    for bx in range(box[0] >> 3, ((box[3] - 1) >> 3) + 1):
        for by in range(box[1] >> 3, ((box[4] - 1) >> 3) + 1):
            for bz in range(box[2] >> 3, ((box[5] - 1) >> 3) + 1):
                b = _find_block(table, block_coords, bx, by, bz)
                if b < 0:
                    continue
                removed += _box_block_cells(mask, b, bx << 3, by << 3, bz << 3, box, True)
                if not _mask_any(mask, b):
                    _free_block(table, block_coords, logodds, mask, touched, touched_scan, meta, b)
    meta[META_CELLS] -= removed
    return removed


@njit(cache=True, nogil=True)
def bonxai_layout(voxels: np.ndarray) -> tuple[Int, Int, bool]:
    """Count roots and leaves of cells in Bonxai file order (see ``take_box_ordered``).

    Returns:
        (roots, leaves, in_order); in_order is False if the cells are out of file order or
        repeat a voxel (the counts are then meaningless).
    """
    n = voxels.shape[0]
    roots = 0
    leaves = 0
    prev_r0 = prev_r1 = prev_r2 = np.int64(0)
    prev_inner = np.int64(-1)
    prev_leaf = np.int64(-1)
    for i in range(n):
        x, y, z = np.int64(voxels[i, 0]), np.int64(voxels[i, 1]), np.int64(voxels[i, 2])
        r0, r1, r2 = x >> 5, y >> 5, z >> 5
        inner = ((x >> 3) & 3) | (((y >> 3) & 3) << 2) | (((z >> 3) & 3) << 4)
        leaf = (x & 7) | ((y & 7) << 3) | ((z & 7) << 6)
        if i == 0 or r0 != prev_r0 or r1 != prev_r1 or r2 != prev_r2:
            if i > 0 and (r0, r1, r2) < (prev_r0, prev_r1, prev_r2):
                return roots, leaves, False
            roots += 1
            leaves += 1
        elif inner != prev_inner:
            if inner < prev_inner:
                return roots, leaves, False
            leaves += 1
        elif leaf <= prev_leaf:
            return roots, leaves, False
        prev_r0, prev_r1, prev_r2 = r0, r1, r2
        prev_inner = inner
        prev_leaf = leaf
    return roots, leaves, True


@njit(cache=True, nogil=True)
def bonxai_pack(
    voxels: np.ndarray, logodds: np.ndarray, update_ids: np.ndarray, out: np.ndarray
) -> Int:
    """Write the Bonxai body (root count, roots, masks, cells) of in-order cells into ``out``.

    ``out`` is an int32 buffer of exactly the body size (every field of the body starts at
    a multiple of 4 bytes, so it is written a 32-bit word at a time; ``encode_cells`` turns
    the words into little-endian bytes); returns the bytes written.
    """
    n = voxels.shape[0]
    pos = 4
    roots = 0
    i = 0
    while i < n:
        r0 = np.int64(voxels[i, 0]) >> 5
        r1 = np.int64(voxels[i, 1]) >> 5
        r2 = np.int64(voxels[i, 2]) >> 5
        j = i
        inner_mask = np.uint64(0)
        while (
            j < n
            and (np.int64(voxels[j, 0]) >> 5) == r0
            and (np.int64(voxels[j, 1]) >> 5) == r1
            and (np.int64(voxels[j, 2]) >> 5) == r2
        ):
            x, y, z = np.int64(voxels[j, 0]), np.int64(voxels[j, 1]), np.int64(voxels[j, 2])
            inner = ((x >> 3) & 3) | (((y >> 3) & 3) << 2) | (((z >> 3) & 3) << 4)
            inner_mask |= np.uint64(1) << np.uint64(inner)
            j += 1
        _put_word(out, pos, r0 << 5)
        _put_word(out, pos + 4, r1 << 5)
        _put_word(out, pos + 8, r2 << 5)
        _put_u64_words(out, pos + 12, inner_mask)
        pos += 20
        roots += 1
        # Leaves of this root, each: 8 mask words then its cells.
        a = i
        while a < j:
            x, y, z = np.int64(voxels[a, 0]), np.int64(voxels[a, 1]), np.int64(voxels[a, 2])
            inner = ((x >> 3) & 3) | (((y >> 3) & 3) << 2) | (((z >> 3) & 3) << 4)
            e = a
            leaf_words = np.zeros(MASK_WORDS, dtype=np.uint64)
            while e < j:
                x, y, z = np.int64(voxels[e, 0]), np.int64(voxels[e, 1]), np.int64(voxels[e, 2])
                if (((x >> 3) & 3) | (((y >> 3) & 3) << 2) | (((z >> 3) & 3) << 4)) != inner:
                    break
                leaf = (x & 7) | ((y & 7) << 3) | ((z & 7) << 6)
                leaf_words[leaf >> 6] |= np.uint64(1) << np.uint64(leaf & 63)
                e += 1
            for w in range(MASK_WORDS):
                _put_u64_words(out, pos, leaf_words[w])
                pos += 8
            for c in range(a, e):
                _put_word(out, pos, update_ids[c])
                _put_word(out, pos + 4, logodds[c])
                pos += 8
            a = e
        i = j
    _put_word(out, 0, roots)
    return pos


@njit(cache=True, nogil=True, inline="always")
def _mask_any(mask: np.ndarray, b: Int) -> bool:
    """Whether row ``b`` of (B, 8) uint64 ``mask`` has any bit set."""
    for w in range(MASK_WORDS):  # noqa: SIM110 - numba compiles no generator in any()
        if mask[b, w]:
            return True
    return False


@njit(cache=True, nogil=True, inline="always")
def _block_inner(block_coords: np.ndarray, b: Int) -> Int:
    """Inner index (0..63) of block ``b`` within its 32^3 root."""
    return (
        (np.int64(block_coords[b, 0]) & 3)
        | ((np.int64(block_coords[b, 1]) & 3) << 2)
        | ((np.int64(block_coords[b, 2]) & 3) << 4)
    )


@njit(cache=True, nogil=True, inline="always")
def _same_root(block_coords: np.ndarray, a: Int, b: Int) -> bool:
    for axis in range(3):
        if (np.int64(block_coords[a, axis]) >> 2) != (np.int64(block_coords[b, axis]) >> 2):
            return False
    return True


@njit(cache=True, nogil=True)
def bonxai_blocks_layout(block_coords: np.ndarray, mask: np.ndarray) -> tuple[Int, Int, Int, bool]:
    """Count roots, leaves and cells of block rows, skipping rows with an empty mask.

    Args:
        block_coords: (B, 3) int32 block coordinates; mask: (B, 8) uint64.

    Returns:
        (roots, leaves, cells, in_order); in_order is False if the non-empty rows are out of
        Bonxai file order (roots by (x, y, z), then inner index) or repeat a block.
    """
    roots = 0
    leaves = 0
    cells = 0
    prev_root = (np.int64(0), np.int64(0), np.int64(0))
    prev_inner: Int = -1
    for b in range(block_coords.shape[0]):
        if not _mask_any(mask, b):
            continue
        for w in range(MASK_WORDS):
            cells += _popcount(mask[b, w])
        root = (
            np.int64(block_coords[b, 0]) >> 2,
            np.int64(block_coords[b, 1]) >> 2,
            np.int64(block_coords[b, 2]) >> 2,
        )
        inner = _block_inner(block_coords, b)
        if leaves == 0 or root != prev_root:
            if leaves > 0 and root < prev_root:
                return roots, leaves, cells, False
            roots += 1
        elif inner <= prev_inner:
            return roots, leaves, cells, False
        leaves += 1
        prev_root = root
        prev_inner = inner
    return roots, leaves, cells, True


@njit(cache=True, nogil=True)
def bonxai_pack_blocks(
    block_coords: np.ndarray, logodds: np.ndarray, mask: np.ndarray, out: np.ndarray
) -> Int:
    """``bonxai_pack`` from block rows in file order (``bonxai_blocks_layout`` in_order).

    The same words as ``bonxai_pack`` on the rows' cells (``cells_of_blocks``) with update
    ids 0, with no per-cell coordinates: a leaf's mask is the row's mask. Writes every word
    of ``out`` (int32, exactly the body size); returns the bytes written.
    """
    n = block_coords.shape[0]
    pos = 4
    roots = 0
    b = 0
    while b < n:
        if not _mask_any(mask, b):
            b += 1
            continue
        end = b  # rows b .. end-1 with cells share b's root (as bonxai_blocks_layout reads)
        inner_mask = np.uint64(0)
        while end < n:
            if _mask_any(mask, end):
                if not _same_root(block_coords, b, end):
                    break
                inner_mask |= np.uint64(1) << np.uint64(_block_inner(block_coords, end))
            end += 1
        for axis in range(3):
            _put_word(out, pos + 4 * axis, (np.int64(block_coords[b, axis]) >> 2) << 5)
        _put_u64_words(out, pos + 12, inner_mask)
        pos += 20
        roots += 1
        for row in range(b, end):
            if not _mask_any(mask, row):
                continue
            for w in range(MASK_WORDS):
                _put_u64_words(out, pos, mask[row, w])
                pos += 8
            for w in range(MASK_WORDS):
                word = mask[row, w]
                while word:
                    ci = w * 64 + _lowest_bit_index(word)
                    word &= word - np.uint64(1)
                    out[pos >> 2] = 0  # update id
                    out[(pos >> 2) + 1] = logodds[row, ci]
                    pos += 8
        b = end
    _put_word(out, 0, roots)
    return pos


@njit(cache=True, nogil=True, inline="always")
def _as_int32(value: Int) -> Int:
    """``value``'s low 32 bits as a signed int32 (two's complement)."""
    v = np.int64(value) & 0xFFFFFFFF
    return v - ((v >> 31) << 32)


@njit(cache=True, nogil=True, inline="always")
def _put_word(out: np.ndarray, pos: Int, value: Int) -> None:
    out[pos >> 2] = _as_int32(value)


@njit(cache=True, nogil=True, inline="always")
def _put_u64_words(out: np.ndarray, pos: Int, value: np.uint64) -> None:
    out[pos >> 2] = _as_int32(np.int64(value & np.uint64(0xFFFFFFFF)))
    out[(pos >> 2) + 1] = _as_int32(np.int64(value >> np.uint64(32)))


# ``bonxai_unpack`` error codes (status[0]); status = [code, offset, needed, root, slot, key].
UNPACK_OK = 0
UNPACK_TRUNCATED_ROOT = 1
UNPACK_TRUNCATED_LEAF = 2
UNPACK_TRUNCATED_CELLS = 3
UNPACK_MISALIGNED_ROOT = 4


@njit(cache=True, nogil=True, inline="always")
def _get_u64(buf: np.ndarray, pos: Int) -> np.uint64:
    value = np.uint64(0)
    for b in range(8):
        value |= np.uint64(buf[pos + b]) << np.uint64(8 * b)
    return value


@njit(cache=True, nogil=True, inline="always")
def _get_i32(buf: np.ndarray, pos: Int) -> Int:
    value = (
        np.int64(buf[pos])
        | (np.int64(buf[pos + 1]) << 8)
        | (np.int64(buf[pos + 2]) << 16)
        | (np.int64(buf[pos + 3]) << 24)
    )
    return value - (np.int64(1) << 32) if value >= (np.int64(1) << 31) else value


@njit(cache=True, nogil=True)
def bonxai_unpack(
    buf: np.ndarray,
    pos: Int,
    n_roots: Int,
    out_voxels: np.ndarray,
    out_logodds: np.ndarray,
    out_update_ids: np.ndarray,
    root_keys: np.ndarray,
    status: np.ndarray,
) -> Int:
    """Walk a Bonxai body (after the root count) checking every length against the buffer.

    With zero-row outputs it only counts and validates. ``root_keys`` (n_roots, 3) receives
    each root key. On an error ``status`` holds [code, offset, bytes needed, root, slot, 0]
    and the return value is -1; otherwise it returns the number of cells and ``status[1]`` is
    the offset just past the body.
    """
    size = buf.shape[0]
    fill = out_voxels.shape[0] > 0
    count = 0
    for r in range(n_roots):
        if pos + 20 > size:
            status[0], status[1], status[2], status[3] = UNPACK_TRUNCATED_ROOT, pos, 20, r
            return -1
        kx, ky, kz = _get_i32(buf, pos), _get_i32(buf, pos + 4), _get_i32(buf, pos + 8)
        root_keys[r, 0], root_keys[r, 1], root_keys[r, 2] = kx, ky, kz
        if (kx & 31) or (ky & 31) or (kz & 31):
            status[0], status[1], status[3] = UNPACK_MISALIGNED_ROOT, pos, r
            return -1
        inner_mask = _get_u64(buf, pos + 12)
        pos += 20
        for slot in range(64):
            if not ((inner_mask >> np.uint64(slot)) & np.uint64(1)):
                continue
            if pos + 64 > size:
                status[0], status[1], status[2] = UNPACK_TRUNCATED_LEAF, pos, 64
                status[3], status[4] = r, slot
                return -1
            n_cells = 0
            for w in range(MASK_WORDS):
                word = _get_u64(buf, pos + 8 * w)
                while word:
                    word &= word - np.uint64(1)
                    n_cells += 1
            if pos + 64 + 8 * n_cells > size:
                status[0], status[1], status[2] = UNPACK_TRUNCATED_CELLS, pos + 64, 8 * n_cells
                status[3], status[4], status[5] = r, slot, n_cells
                return -1
            if fill:
                ox = kx + ((slot & 3) << 3)
                oy = ky + (((slot >> 2) & 3) << 3)
                oz = kz + ((slot >> 4) << 3)
                cell_pos = pos + 64
                c = count
                for w in range(MASK_WORDS):
                    word = _get_u64(buf, pos + 8 * w)
                    while word:
                        k = _lowest_bit_index(word)
                        word &= word - np.uint64(1)
                        ci = w * 64 + k
                        out_voxels[c, 0] = ox + (ci & 7)
                        out_voxels[c, 1] = oy + ((ci >> 3) & 7)
                        out_voxels[c, 2] = oz + (ci >> 6)
                        out_update_ids[c] = _get_i32(buf, cell_pos)
                        out_logodds[c] = _get_i32(buf, cell_pos + 4)
                        cell_pos += 8
                        c += 1
            count += n_cells
            pos += 64 + 8 * n_cells
    status[0] = UNPACK_OK
    status[1] = pos
    return count
