"""Box kernels (``count_box_cells``, ``remove_box``, ``copy_blocks``, the block encoder;
compiled and ``.py_func``) against a dict model, ``take_box`` and ``encode_cells``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from rolling_bonxai.grid import _copy_pool, _kernels
from rolling_bonxai.grid.bonxai_format import encode_blocks, encode_cells
from rolling_bonxai.grid.voxel_grid import VoxelGrid

Voxel = tuple[int, int, int]

# Boxes aligned to blocks, cutting blocks, empty, one voxel, reaching past every cell.
BOXES = [
    ((-16, -16, -16), (16, 16, 16)),
    ((-13, -5, -40), (7, 21, 3)),
    ((3, 3, 3), (3, 9, 9)),
    ((0, 0, 0), (1, 1, 1)),
    ((-200, -200, -200), (200, 200, 200)),
    ((5, -30, -30), (6, 30, 30)),
]


def filled_grid(seed: int) -> tuple[VoxelGrid, dict[Voxel, int]]:
    """A grid with a dense cluster and scattered cells around the origin, and its model."""
    rng = np.random.default_rng(seed)
    dense = np.stack(np.meshgrid(*[np.arange(-12, 12)] * 3, indexing="ij"), -1).reshape(-1, 3)
    dense = dense[rng.random(dense.shape[0]) < 0.4]
    scattered = rng.integers(-60, 60, (3000, 3))
    voxels = np.unique(np.concatenate([dense, scattered]), axis=0).astype(np.int32)
    voxels = voxels[rng.permutation(voxels.shape[0])]  # blocks created in random order
    values = np.asarray(rng.integers(-2_000_000, 2_000_000, voxels.shape[0]), dtype=np.int32)
    grid = VoxelGrid()
    grid.set_cells(np.ascontiguousarray(voxels), values)
    model = {(int(a), int(b), int(c)): int(x) for (a, b, c), x in zip(voxels, values, strict=True)}
    return grid, model


def inside(v: Voxel, lo: Voxel, hi: Voxel) -> bool:
    return all(lo[i] <= v[i] < hi[i] for i in range(3))


def grid_cells(grid: VoxelGrid) -> dict[Voxel, int]:
    voxels, values = grid.cells()
    return {(int(a), int(b), int(c)): int(x) for (a, b, c), x in zip(voxels, values, strict=True)}


def box(lo: Voxel, hi: Voxel) -> tuple[np.ndarray, np.ndarray]:
    return np.array(lo, dtype=np.int64), np.array(hi, dtype=np.int64)


def kernel(name: str, compiled: bool) -> Callable[..., Any]:
    function = getattr(_kernels, name)
    return function if compiled else function.py_func  # type: ignore[no-any-return]


@pytest.mark.parametrize("compiled", [True, False], ids=["jit", "py_func"])
def test_count_box_cells_matches_the_model(compiled: bool) -> None:
    grid, model = filled_grid(3)
    count = kernel("count_box_cells", compiled)
    a = grid._arrays
    for lo, hi in BOXES:
        expected = sum(inside(v, lo, hi) for v in model)
        assert count(a.table, a.block_coords, a.mask, *box(lo, hi)) == expected, (lo, hi)
    assert sum(inside(v, *BOXES[0]) for v in model) > 1000  # the dense case is dense


@pytest.mark.parametrize("compiled", [True, False], ids=["jit", "py_func"])
def test_remove_box_matches_the_model_and_take_box(compiled: bool) -> None:
    remove = kernel("remove_box", compiled)
    for lo, hi in BOXES:
        grid, model = filled_grid(5)
        twin, _ = filled_grid(5)
        removed = remove(*grid.kernel_arrays, *box(lo, hi))
        expected = {v: x for v, x in model.items() if not inside(v, lo, hi)}
        assert removed == len(model) - len(expected)
        assert grid_cells(grid) == expected
        assert grid.cell_count == len(expected)
        # Every remaining cell is still found through the hash table, removed ones are not.
        keys = np.array(list(model), dtype=np.int32)
        values, exists = grid.lookup(keys)
        assert exists.tolist() == [v in expected for v in model]
        assert values[exists].tolist() == [x for v, x in model.items() if v in expected]
        # The same cells and blocks go as with take_box(remove=True).
        taken = twin.take_box(*box(lo, hi), remove=True)[0].shape[0]
        assert taken == removed
        assert grid_cells(twin) == expected
        assert twin.block_count == grid.block_count


def test_take_box_sizes_its_output_exactly_and_keeps_file_order() -> None:
    grid, model = filled_grid(7)
    lo, hi = BOXES[1]
    voxels, values = grid.take_box(*box(lo, hi), remove=False)
    expected = {v: x for v, x in model.items() if inside(v, lo, hi)}
    assert voxels.shape == (len(expected), 3) and values.shape == (len(expected),)
    got = {(int(a), int(b), int(c)): int(x) for (a, b, c), x in zip(voxels, values, strict=True)}
    assert got == expected
    assert _kernels.bonxai_layout(voxels)[2]  # Bonxai file order, as the saver needs
    assert grid_cells(grid) == model  # a read removes nothing


def test_grid_remove_box_ignores_empty_boxes_and_grids() -> None:
    empty = VoxelGrid()
    assert empty.remove_box(*box((0, 0, 0), (8, 8, 8))) == 0
    grid, model = filled_grid(9)
    assert grid.remove_box(*box((4, 4, 4), (4, 9, 9))) == 0
    assert grid_cells(grid) == model
    assert grid.remove_box(*box((-8, -8, -8), (8, 8, 8))) == sum(
        inside(v, (-8, -8, -8), (8, 8, 8)) for v in model
    )


@pytest.mark.parametrize("compiled", [True, False], ids=["jit", "py_func"])
def test_copied_blocks_give_take_box_cells_in_its_order(
    compiled: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What an eviction hands the saver (block copies) turns into exactly the cells and the
    order ``take_box`` gives, for aligned, cutting, empty and oversized boxes."""
    for name in ("box_blocks_in_file_order", "copy_blocks", "cells_of_blocks", "take_box_ordered"):
        monkeypatch.setattr(_kernels, name, kernel(name, compiled))
    grid, model = filled_grid(11)
    for lo, hi in BOXES:
        blocks = grid.copy_box(*box(lo, hi))
        voxels, values = blocks.cells()
        want_voxels, want_values = grid.take_box(*box(lo, hi), remove=False)
        assert np.array_equal(voxels, want_voxels) and np.array_equal(values, want_values)
        assert blocks.cell_count == sum(inside(v, lo, hi) for v in model), (lo, hi)
    assert grid_cells(grid) == model  # copying removes nothing
    assert VoxelGrid().copy_box(*box((0, 0, 0), (8, 8, 8))).cell_count == 0


@pytest.mark.parametrize("compiled", [True, False], ids=["jit", "py_func"])
def test_block_copies_do_not_depend_on_the_memory_they_land_in(
    compiled: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``copy_box`` does not zero its arrays (new slabs or reused ones hold anything):
    ``copy_blocks`` must write every element."""
    monkeypatch.setattr(_kernels, "copy_blocks", kernel("copy_blocks", compiled))
    grid, _ = filled_grid(12)
    copies = []
    for garbage in (0x00, 0x5A, 0xFF):

        def filled(nbytes: int, byte: int = garbage) -> np.ndarray:
            return np.full(nbytes, byte, np.uint8)

        monkeypatch.setattr(_copy_pool, "_new_slab", filled)
        copies.append([grid.copy_box(*box(lo, hi)) for lo, hi in BOXES])
    for blocks in zip(*copies, strict=True):
        for other in blocks[1:]:
            assert np.array_equal(other.coords, blocks[0].coords)
            assert np.array_equal(other.logodds, blocks[0].logodds)
            assert np.array_equal(other.mask, blocks[0].mask)
    assert sum(b.coords.shape[0] for b in copies[0]) > 100


@pytest.mark.parametrize("compiled", [True, False], ids=["jit", "py_func"])
def test_block_copies_encode_to_the_bytes_of_their_cells(
    compiled: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A saver encodes an eviction's copies straight from the rows: the file is byte for
    byte ``encode_cells`` of their cells, for aligned, cutting (rows whose cut mask is
    empty among them), empty and oversized boxes."""
    for name in ("bonxai_blocks_layout", "bonxai_pack_blocks"):
        monkeypatch.setattr(_kernels, name, kernel(name, compiled))
    grid, _ = filled_grid(13)
    empty_rows = 0
    for lo, hi in BOXES:
        blocks = grid.copy_box(*box(lo, hi))
        empty_rows += int(np.sum(~blocks.mask.any(axis=1)))
        data = encode_blocks(blocks.coords, blocks.logodds, blocks.mask, 0.05)
        assert data == encode_cells(*blocks.cells(), 0.05), (lo, hi)
    assert empty_rows > 0  # the cutting boxes left some rows without cells in the box
    # A row without cells, of another root, between two rows of one root: skipped, as the
    # layout count skips it (the root is written once).
    blocks = grid.copy_box(*box((-16, -16, -16), (16, 16, 16)))
    roots = blocks.coords >> 2
    first = int(np.flatnonzero((roots[1:] == roots[:-1]).all(axis=1))[0])
    rows = np.r_[first, first + 1]
    far = np.array([[1000, 1000, 1000]], dtype=np.int32)
    coords = np.concatenate([blocks.coords[rows[:1]], far, blocks.coords[rows[1:]]])
    logodds = np.concatenate(
        [blocks.logodds[rows[:1]], blocks.logodds[:1], blocks.logodds[rows[1:]]]
    )
    mask = np.concatenate(
        [blocks.mask[rows[:1]], np.zeros((1, 8), np.uint64), blocks.mask[rows[1:]]]
    )
    kept = (blocks.coords[rows], blocks.logodds[rows], blocks.mask[rows])
    assert encode_blocks(coords, logodds, mask, 0.05) == encode_blocks(*kept, 0.05)


def test_block_rows_out_of_file_order_are_not_encoded() -> None:
    """Rows out of Bonxai file order, or a row twice, give None (encode the cells then)."""
    grid, _ = filled_grid(14)
    blocks = grid.copy_box(*box((-40, -40, -40), (40, 40, 40)))
    assert blocks.coords.shape[0] > 8
    rows = blocks.mask.any(axis=1)
    coords, logodds, mask = blocks.coords[rows], blocks.logodds[rows], blocks.mask[rows]
    assert encode_blocks(coords, logodds, mask, 0.1) is not None
    for order in (np.arange(coords.shape[0])[::-1], np.r_[0, np.arange(coords.shape[0])]):
        assert encode_blocks(coords[order], logodds[order], mask[order], 0.1) is None
    # Two rows of one root, inner indices swapped.
    roots = coords >> 2
    first = int(np.flatnonzero((roots[1:] == roots[:-1]).all(axis=1))[0])
    pair = np.array([first + 1, first])
    assert encode_blocks(coords[pair], logodds[pair], mask[pair], 0.1) is None
    # One row each of two roots, the later root first.
    other = int(np.flatnonzero((roots != roots[0]).any(axis=1))[0])
    pair = np.array([0, other])
    assert encode_blocks(coords[pair], logodds[pair], mask[pair], 0.1) is not None
    pair = pair[::-1]
    assert encode_blocks(coords[pair], logodds[pair], mask[pair], 0.1) is None
