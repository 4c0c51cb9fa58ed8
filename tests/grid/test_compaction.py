"""Append mode and compaction: new blocks take new rows; ``compact`` fills the gaps with the
last blocks, in their order."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rolling_bonxai.grid import _kernels as k
from rolling_bonxai.grid.occupancy import OccupancyMap
from rolling_bonxai.grid.voxel_grid import VoxelGrid
from tests._inject import assert_sound

Cells = dict[tuple[int, int, int], int]


def random_cells(
    rng: np.random.Generator, n: int, span: int = 400
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` distinct voxels in [-span, span)^3 and a value for each."""
    voxels = np.unique(rng.integers(-span, span, (n, 3)).astype(np.int32), axis=0)
    values = rng.integers(-3_000_000, 3_000_000, (voxels.shape[0],), dtype=np.int32)
    return voxels, values


def as_dict(voxels: np.ndarray, values: np.ndarray) -> Cells:
    return {(int(v[0]), int(v[1]), int(v[2])): int(x) for v, x in zip(voxels, values, strict=True)}


def block_order(grid: VoxelGrid) -> list[tuple[int, int, int]]:
    """The grid's block coordinates, row by row (free rows skipped)."""
    coords = grid._arrays.block_coords[: grid.row_count]
    return [(int(c[0]), int(c[1]), int(c[2])) for c in coords if c[0] != k.FREE_ROW]


def rows_of(grid: VoxelGrid) -> list[tuple[int, int, int] | None]:
    """Every row's block coordinate, None for a free row."""
    coords = grid._arrays.block_coords[: grid.row_count]
    return [None if c[0] == k.FREE_ROW else (int(c[0]), int(c[1]), int(c[2])) for c in coords]


def compacted(rows: list[tuple[int, int, int] | None]) -> list[tuple[int, int, int]]:
    """The rows one whole pass leaves: below the block count, blocks stay and the free rows
    take the blocks above it, in order."""
    boundary = sum(row is not None for row in rows)
    movers = iter([row for row in rows[boundary:] if row is not None])
    return [row if row is not None else next(movers) for row in rows[:boundary]]


def box(lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    return np.array([lo, -1000, -1000], np.int64), np.array([hi, 1000, 1000], np.int64)


def test_an_appending_grid_never_reuses_a_free_row() -> None:
    rng = np.random.default_rng(1)
    grid = VoxelGrid(append_rows=True)
    grid.set_cells(*random_cells(rng, 3000))
    rows = grid.row_count
    grid.remove_box(*box(0, 1000))
    assert grid.free_row_count > 1000 and grid.reusable_row_count == 0
    assert_sound(grid)
    more, values = random_cells(rng, 3000)
    new_blocks = {tuple(b) for b in (more.astype(np.int64) >> 3).tolist()} - set(block_order(grid))
    grid.set_cells(more, values)
    assert_sound(grid)
    assert grid.row_count == rows + len(new_blocks)  # every new block in a new row
    appended = grid._arrays.block_coords[rows : grid.row_count]
    assert {tuple(c) for c in appended.tolist()} == new_blocks


def test_a_grid_reusing_rows_refuses_a_sliced_compaction() -> None:
    grid = VoxelGrid()
    with pytest.raises(ValueError, match="append_rows=True"):
        grid.compact(10)
    with pytest.raises(ValueError, match="at least 1"):
        VoxelGrid(append_rows=True).compact(0)


@pytest.mark.parametrize("append", [False, True], ids=["reuse", "append"])
def test_compacting_keeps_every_cell_and_moves_only_the_blocks_above_the_count(
    append: bool,
) -> None:
    """A pass moves one block per free row below the block count: the last ones, in order."""
    rng = np.random.default_rng(2)
    grid = VoxelGrid(append_rows=append)
    grid.set_cells(*random_cells(rng, 4000))
    grid.remove_box(*box(-200, 0))
    grid.remove_box(*box(150, 250))
    cells_before = as_dict(*grid.cells())
    rows_before = rows_of(grid)
    assert grid.free_row_count > 500
    assert grid.compact()
    assert_sound(grid)
    assert grid.row_count == grid.block_count and grid.free_row_count == 0
    assert rows_of(grid) == compacted(rows_before)
    moved = sum(a != b for a, b in zip(rows_before, rows_of(grid), strict=False))
    assert moved == rows_before[: grid.block_count].count(None)  # one move per free row
    assert as_dict(*grid.cells()) == cells_before


@pytest.mark.parametrize("append", [False, True], ids=["reuse", "append"])
def test_a_new_block_in_the_row_of_a_removed_or_moved_one_starts_empty(append: bool) -> None:
    """New blocks take free rows (reuse) or rows a compaction gave up (append) as zeros."""
    rng = np.random.default_rng(7)
    grid = VoxelGrid(append_rows=append)
    grid.set_cells(*random_cells(rng, 3000))
    rows = grid.row_count
    assert np.count_nonzero(grid._arrays.logodds[:rows]) > 2000  # values the rows held
    grid.remove_box(*box(-1000, 0))
    if append:
        assert grid.compact()
    taken = rows - grid.block_count
    assert taken > 100
    far = np.zeros((taken, 3), np.int32)
    far[:, 0] = 5000 + 8 * np.arange(taken)  # one cell in each of as many new blocks
    grid.set_cells(far, np.full(taken, 7, np.int32))
    assert_sound(grid)
    assert grid.row_count == rows  # the new blocks took exactly those rows
    new_rows = grid.copy_box(np.array([5000, -8, -8]), np.array([5000 + 8 * taken, 8, 8]))
    assert new_rows.coords.shape[0] == taken
    assert np.count_nonzero(new_rows.logodds) == taken and new_rows.logodds.max() == 7


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    slice_blocks=st.integers(1, 300),
    steps=st.lists(st.sampled_from(["add", "remove", "grow", "slice"]), min_size=1, max_size=25),
)
def test_a_compaction_in_slices_survives_changes_between_the_slices(
    seed: int, slice_blocks: int, steps: list[str]
) -> None:
    """Whatever happens between slices, the grid stays whole and ends compact."""
    rng = np.random.default_rng(seed)
    grid = VoxelGrid(append_rows=True)
    expected: Cells = {}

    def add() -> None:
        voxels, values = random_cells(rng, int(rng.integers(1, 400)))
        grid.set_cells(voxels, values)
        expected.update(as_dict(voxels, values))

    def remove() -> None:
        lo = int(rng.integers(-400, 400))
        lo_box, hi_box = box(lo, lo + int(rng.integers(1, 200)))
        grid.remove_box(lo_box, hi_box)
        for key in [v for v in expected if lo_box[0] <= v[0] < hi_box[0]]:
            del expected[key]

    add()
    add()
    remove()
    for step in steps:
        if step == "add":
            add()
        elif step == "remove":
            remove()
        elif step == "grow":
            grid.grow(2 * grid.row_count)
        else:
            grid.compact(slice_blocks)
        assert_sound(grid)
        voxels = np.array(list(expected), np.int32).reshape(-1, 3)
        got, exists = grid.lookup(voxels)
        assert exists.all() and got.tolist() == list(expected.values())
    while grid.free_row_count:  # a pass leaves the rows freed behind it to the next
        while not grid.compact(slice_blocks):
            pass
        assert_sound(grid)
    assert grid.row_count == grid.block_count
    assert as_dict(*grid.cells()) == expected


def test_the_compiled_kernel_matches_its_python_source() -> None:
    rng = np.random.default_rng(3)
    grids = [VoxelGrid(append_rows=True) for _ in range(2)]
    voxels, values = random_cells(rng, 2000)
    for grid in grids:
        grid.set_cells(voxels, values)
        grid.remove_box(*box(-100, 100))
    cursors = [np.zeros(3, np.int64), np.zeros(3, np.int64)]
    kernels: list[Any] = [k.compact_rows, k.compact_rows.py_func]
    while True:
        done = [
            bool(f(*g.kernel_arrays, c, 37))
            for f, g, c in zip(kernels, grids, cursors, strict=True)
        ]
        assert done[0] == done[1] and np.array_equal(cursors[0], cursors[1])
        if done[0]:
            break
    a, b = (g._arrays for g in grids)
    for name in ("table", "block_coords", "logodds", "mask", "touched", "touched_scan"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(grids[0]._meta, grids[1]._meta)


def test_mapping_gives_the_same_cells_whether_rows_are_reused_or_appended() -> None:
    """Scans after removals: one map reuses rows, one appends and compacts in slices."""
    rng = np.random.default_rng(7)
    directions = rng.normal(size=(6000, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    maps = [OccupancyMap(0.1), OccupancyMap(0.1, append_rows=True)]
    finished = 0
    for step in range(8):
        origin = np.array([0.05 + 0.7 * step, 0.05, 0.05])
        points = origin + directions * rng.uniform(0.5, 6.0, (6000, 1))
        for m in maps:
            m.insert_point_cloud(points, origin, 8.0)
            m.grid.remove_box(np.array([-200, -200, -200]), np.array([step * 7, 200, 200]))
        had_free = maps[1].grid.free_row_count > 0
        finished += had_free and maps[1].grid.compact(200)  # a slice a scan, as a rolling map
        assert_sound(maps[1].grid)
    assert finished > 0 and maps[1].grid.free_row_count > 0  # some closed, more since
    (v0, l0), (v1, l1) = (m.cells() for m in maps)
    assert v0.shape[0] > 10_000
    assert as_dict(v0, l0) == as_dict(v1, l1)


def test_shrinking_in_the_middle_of_a_compaction_finishes_it() -> None:
    rng = np.random.default_rng(4)
    grid = VoxelGrid(append_rows=True)
    grid.set_cells(*random_cells(rng, 4000))
    grid.remove_box(*box(-400, -100))
    cells_before = as_dict(*grid.cells())
    rows_before = rows_of(grid)
    assert not grid.compact(50)  # under way
    grid.shrink_to_fit()
    assert_sound(grid)
    assert grid.row_count == grid.block_count == grid._arrays.capacity
    assert rows_of(grid) == compacted(rows_before)  # the same as one uninterrupted pass
    assert as_dict(*grid.cells()) == cells_before
    assert grid._compaction.tolist() == [0, 0, 0]  # the next pass starts afresh
