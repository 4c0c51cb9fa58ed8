"""The memory of block copies comes back for reuse only once nothing can read it."""

from __future__ import annotations

import gc
import threading

import numpy as np

from rolling_bonxai.grid._copy_pool import _ROW_BYTES, BlockCopyPool, slab_rows
from rolling_bonxai.grid.voxel_grid import VoxelGrid


def address(array: np.ndarray) -> int:
    return int(array.__array_interface__["data"][0])


def test_a_slab_comes_back_only_when_its_last_view_is_gone() -> None:
    pool = BlockCopyPool()
    coords, logodds, mask = pool.block_rows(200)
    first = address(logodds)
    del coords, logodds
    gc.collect()
    assert pool.idle_bytes == 0  # ``mask`` still reads the slab
    _, other, _ = pool.block_rows(200)
    assert address(other) != first and pool.allocated == 2
    del mask
    _, again, _ = pool.block_rows(200)
    assert address(again) == first and pool.reused == 1


def test_a_copy_dropped_on_another_thread_comes_back() -> None:
    pool = BlockCopyPool()
    rows = [pool.block_rows(100)]
    worker = threading.Thread(target=rows.clear)
    worker.start()
    worker.join()
    assert pool.idle_bytes > 0
    pool.block_rows(100)
    assert pool.reused == 1


def test_copies_take_the_smallest_slab_that_fits_but_not_a_far_larger_one() -> None:
    pool = BlockCopyPool()
    for count in (40, 300, 1000):
        pool.give_back(slab_rows(count), np.zeros(slab_rows(count) * _ROW_BYTES, np.uint8))
    held = pool.block_rows(250)  # takes the 300 class, not the 1000 one
    assert pool.reused == 1 and held[1].shape == (250, 512)
    small = pool.block_rows(3)  # the 40 class is over twice a 3-block slab: a new one
    assert pool.allocated == 1 and small[0].shape == (3, 3)


def test_the_idle_slabs_never_exceed_the_bound() -> None:
    one_slab = slab_rows(100) * _ROW_BYTES
    pool = BlockCopyPool(max_idle_bytes=2 * one_slab)
    copies = [pool.block_rows(100) for _ in range(5)]
    copies.clear()
    assert pool.idle_bytes == 2 * one_slab


def test_a_copy_into_reused_memory_equals_one_into_fresh_memory() -> None:
    """The second copy lands in the first one's slab (holding its rows) and is still exact."""
    rng = np.random.default_rng(5)
    voxels = np.unique(rng.integers(-60, 60, (20_000, 3)).astype(np.int32), axis=0)
    values = rng.integers(-3_000_000, 3_000_000, (voxels.shape[0],), dtype=np.int32)
    grid, fresh = VoxelGrid(), VoxelGrid()
    for g in (grid, fresh):
        g.set_cells(voxels, values)
    lo, hi = np.array([-60, -60, -60]), np.array([0, 60, 60])
    first = grid.copy_box(lo, hi)
    del first
    shifted_lo, shifted_hi = np.array([-5, -60, -60]), np.array([45, 60, 60])  # fewer blocks
    reused = grid.copy_box(shifted_lo, shifted_hi)
    assert grid._copies.reused == 1
    expected = fresh.copy_box(shifted_lo, shifted_hi)
    for name in ("coords", "logodds", "mask"):
        assert np.array_equal(getattr(reused, name), getattr(expected, name)), name
    assert reused.cell_count == expected.cell_count > 0


def test_shrinking_the_grid_frees_the_memory_kept_for_copies() -> None:
    grid = VoxelGrid()
    grid.set_cells(np.zeros((1, 3), np.int32), np.ones(1, np.int32))
    grid.copy_box(np.array([0, 0, 0]), np.array([8, 8, 8]))  # dropped at once
    assert grid._copies.idle_bytes > 0
    grid.shrink_to_fit()
    assert grid._copies.idle_bytes == 0
