"""Removing blocks frees their rows in place; new blocks take the freed rows first."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from rolling_bonxai.grid import _kernels as k
from rolling_bonxai.grid.occupancy import OccupancyMap
from rolling_bonxai.grid.voxel_grid import VoxelGrid
from tests._inject import assert_sound

BOX_LO = np.array([0, -800, -800], np.int64)
BOX_HI = np.array([800, 800, 800], np.int64)


def filled_grid(seed: int, n: int = 3000) -> tuple[VoxelGrid, np.ndarray, np.ndarray]:
    """A grid of ``n`` cells, one block each, half of them in the box; and the cells."""
    rng = np.random.default_rng(seed)
    flat = rng.choice(200**3, size=n, replace=False)
    blocks = np.stack([flat // 40_000, (flat // 200) % 200, flat % 200], axis=1) - 100
    voxels = (blocks * 8 + rng.integers(0, 8, (n, 3))).astype(np.int32)
    voxels[0] = -(2**31)  # the lowest block coordinate, -2^28, is no free row's mark
    values = rng.integers(-3_000_000, 3_000_000, n, dtype=np.int32)
    grid = VoxelGrid()
    grid.set_cells(voxels, values)
    return grid, voxels, values


def rows_of(grid: VoxelGrid, voxels: np.ndarray) -> np.ndarray:
    """The row holding each voxel's block (-1 for none)."""
    table = grid._arrays.table
    blocks = voxels.astype(np.int64) >> 3
    return np.array([k._find_block(table, grid._arrays.block_coords, *map(int, b)) for b in blocks])


def remove_with_take_box(grid: VoxelGrid) -> None:
    grid.take_box(BOX_LO, BOX_HI, remove=True)


def remove_with_remove_box(grid: VoxelGrid) -> None:
    grid.remove_box(BOX_LO, BOX_HI)


REMOVALS = [remove_with_take_box, remove_with_remove_box]


@pytest.mark.parametrize("remove", REMOVALS, ids=["take_box", "remove_box"])
def test_removing_a_box_frees_its_rows_and_moves_no_other_block(
    remove: Callable[[VoxelGrid], None],
) -> None:
    grid, voxels, values = filled_grid(1)
    kept = voxels[:, 0] < 0
    rows_before = rows_of(grid, voxels)
    remove(grid)
    assert_sound(grid)
    assert grid.row_count == voxels.shape[0]
    assert grid.block_count == int(kept.sum())
    rows_after = rows_of(grid, voxels)
    assert np.array_equal(rows_after[kept], rows_before[kept])  # nothing moved
    assert np.all(rows_after[~kept] == -1)
    got, exists = grid.lookup(voxels)
    assert np.array_equal(exists, kept) and np.array_equal(got[kept], values[kept])


def test_new_blocks_take_the_freed_rows_and_start_empty() -> None:
    grid, voxels, values = filled_grid(2)
    kept = voxels[:, 0] < 0
    freed = set(rows_of(grid, voxels[~kept]).tolist())
    grid.remove_box(BOX_LO, BOX_HI)
    # One cell in each of the freed blocks' old places, another cell of the same block.
    again = voxels[~kept] ^ 1
    grid.set_cells(again, values[~kept])
    assert_sound(grid)
    assert grid.row_count == voxels.shape[0]  # no new row
    assert set(rows_of(grid, again).tolist()) == freed
    got, exists = grid.lookup(again)
    assert exists.all() and np.array_equal(got, values[~kept])
    _, exists = grid.lookup(voxels[~kept])  # the old cells of those rows are gone
    assert not exists.any()
    assert grid.cell_count == voxels.shape[0]


def test_block_rows_copied_into_freed_rows_are_whole() -> None:
    grid, _, _ = filled_grid(3)
    source, _, _ = filled_grid(4)
    blocks = source.copy_box(BOX_LO, BOX_HI)
    grid.remove_box(BOX_LO, BOX_HI)
    grid.set_blocks(blocks)
    assert_sound(grid)
    expected = source.take_box(BOX_LO, BOX_HI, remove=False)
    got = grid.take_box(BOX_LO, BOX_HI, remove=False)
    assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])


def test_a_grid_grows_its_table_around_free_rows() -> None:
    grid, voxels, values = filled_grid(5)
    grid.remove_box(BOX_LO, BOX_HI)
    table_size = grid._arrays.table.shape[0]
    grid.grow(4 * table_size)  # a new table, filled from the rows
    assert grid._arrays.table.shape[0] > table_size
    assert_sound(grid)
    kept = voxels[:, 0] < 0
    got, exists = grid.lookup(voxels)
    assert np.array_equal(exists, kept) and np.array_equal(got[kept], values[kept])


def test_shrinking_moves_blocks_into_the_free_rows() -> None:
    grid, voxels, values = filled_grid(6)
    grid.remove_box(BOX_LO, BOX_HI)
    cells_before = grid.cells()
    grid.shrink_to_fit()
    assert_sound(grid)
    assert grid.row_count == grid.block_count == grid._arrays.capacity
    cells_after = grid.cells()
    assert sorted(map(tuple, cells_after[0].tolist())) == sorted(
        map(tuple, cells_before[0].tolist())
    )
    kept = voxels[:, 0] < 0
    got, exists = grid.lookup(voxels)
    assert np.array_equal(exists, kept) and np.array_equal(got[kept], values[kept])


def test_mapping_into_freed_rows_gives_the_cells_of_a_compacted_grid() -> None:
    """Scans after a removal: the same cells whether new blocks reuse rows or append."""
    rng = np.random.default_rng(7)
    directions = rng.normal(size=(6000, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    scans = []
    for step in range(6):
        origin = np.array([0.05 + 0.7 * step, 0.05, 0.05])
        scans.append((origin + directions * rng.uniform(0.5, 6.0, (6000, 1)), origin))
    results = []
    for compact in (False, True):
        m = OccupancyMap(0.1)
        for step, (points, origin) in enumerate(scans):
            m.insert_point_cloud(points, origin, 8.0)
            m.grid.remove_box(np.array([-200, -200, -200]), np.array([step * 7, 200, 200]))
            if compact:
                m.grid.shrink_to_fit()
        voxels, values = m.cells()
        order = np.lexsort(voxels.T[::-1])
        results.append((voxels[order], values[order], m.grid.row_count - m.grid.block_count))
    (v0, l0, free0), (v1, l1, free1) = results
    assert free0 > 0 and free1 == 0  # one map mapped into free rows, the other never had any
    assert v0.shape[0] > 10_000
    assert np.array_equal(v0, v1) and np.array_equal(l0, l1)


def _spy_on_faulting_threads(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The ``rows_ahead`` of every faulting thread a grid starts from now on."""
    faulted: list[int] = []
    faulting_ahead = VoxelGrid.faulting_ahead

    def spy(grid: VoxelGrid, rows_ahead: int) -> Any:
        faulted.append(rows_ahead)
        return faulting_ahead(grid, rows_ahead)

    monkeypatch.setattr(VoxelGrid, "faulting_ahead", spy)
    return faulted


def _sphere_scan() -> NDArray[np.float64]:
    """(3000, 3) points 7.5 m around the origin: at 5 cm, long rays of many blocks each."""
    directions = np.random.default_rng(8).normal(size=(3000, 3))
    points: NDArray[np.float64] = 7.5 * directions / np.linalg.norm(directions, axis=1)[:, None]
    return points


@pytest.mark.parametrize("append", [False, True], ids=["reuse", "append"])
def test_new_space_faults_rows_in_ahead_only_past_the_free_rows(
    monkeypatch: pytest.MonkeyPatch, append: bool
) -> None:
    """A scan into new space faults new rows in on a thread, unless free rows can hold it.

    An appending grid's free rows hold no new block: it faults its new rows in again.
    """
    faulted = _spy_on_faulting_threads(monkeypatch)
    points = _sphere_scan()
    m = OccupancyMap(0.05, append_rows=append)  # fine voxels: long rays, many blocks each
    m.insert_point_cloud(points, (0.05, 0.05, 0.05), 8.0)
    assert len(faulted) == 1  # a cold scan: new rows
    blocks = m.grid.block_count
    assert blocks > 2 * points.shape[0]  # more than the scan's estimate of new blocks
    m.grid.remove_box(np.full(3, -1000, np.int64), np.full(3, 1000, np.int64))
    m.insert_point_cloud(points, (0.05, 0.05, 0.05), 8.0)
    if append:  # the same blocks again, in new rows: a thread again
        assert len(faulted) == 2
        assert m.grid.block_count == blocks and m.grid.row_count == 2 * blocks
    else:  # the same blocks again, all in free rows: no thread
        assert len(faulted) == 1
        assert m.grid.block_count == blocks and m.grid.row_count == blocks


def test_the_faulting_thread_expects_as_many_new_blocks_as_the_last_block_walk_made(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A grid expects of a scan's block walk what its last walk made per ray, not a constant.

    A drive's scans wait on a few new blocks each (about 0.03 per waiting ray), a first scan
    on thousands: only the second is worth the faulting thread's start and join.
    """
    faulted = _spy_on_faulting_threads(monkeypatch)
    points = _sphere_scan()
    m = OccupancyMap(0.05, append_rows=True)
    m.grid.walk_blocks_per_ray = 0.01  # as if the last walks had made few blocks per ray
    m.insert_point_cloud(points, (0.05, 0.05, 0.05), 8.0)
    assert faulted == []  # a cold scan, but the grid expected a few new blocks: no thread
    per_ray = m.grid.walk_blocks_per_ray
    assert per_ray is not None and per_ray > 2.0  # what this walk made
    m.grid.remove_box(np.full(3, -1000, np.int64), np.full(3, 1000, np.int64))
    m.insert_point_cloud(points, (0.05, 0.05, 0.05), 8.0)  # the same blocks in new rows
    assert len(faulted) == 1
