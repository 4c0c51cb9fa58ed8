"""VoxelGrid growth is all-or-nothing: an exception at any bytecode leaves a sound grid."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from rolling_bonxai.grid.voxel_grid import VoxelGrid
from tests._inject import Injected, assert_sound, count_steps, raise_at_step


def random_voxels(rng: np.random.Generator, n: int) -> np.ndarray:
    flat = rng.choice(200**3, size=n, replace=False)
    return (
        np.stack([flat // 40_000, (flat // 200) % 200, flat % 200], axis=1).astype(np.int32) - 100
    )


@pytest.mark.parametrize("extra", [5, 300])  # table only / arrays and table
def test_grow_interrupted_at_every_bytecode(extra: int) -> None:
    rng = np.random.default_rng(1)
    voxels = random_voxels(rng, 400)
    values = rng.integers(-3_000_000, 3_000_000, 400, dtype=np.int32)
    more = random_voxels(rng, 1000)
    more_values = rng.integers(-3_000_000, 3_000_000, 1000, dtype=np.int32)
    # The helpers grow calls are pure (they return new arrays and touch no state): an
    # exception inside one is the same as one at its call site, so only grow is stepped.
    watched = [VoxelGrid.grow]

    def filled() -> VoxelGrid:
        grid = VoxelGrid(initial_blocks=8)
        grid.set_cells(voxels, values)
        grid.grow(grid._arrays.capacity - grid.block_count)  # full: the next grow reallocates
        return grid

    grid = filled()
    total = count_steps(watched, lambda: grid.grow(extra))
    assert total > 20
    for step in range(total):
        grid = filled()
        before = grid._arrays
        with raise_at_step(watched, step) as steps, pytest.raises(Injected):
            grid.grow(extra)
        assert steps.fired
        if grid._arrays is not before:  # the injection came after the one commit point
            assert grid._arrays.capacity - grid.block_count >= extra
        assert_sound(grid)
        got, exists = grid.lookup(voxels)
        assert exists.all() and np.array_equal(got, values)
        grid.set_cells(more, more_values)  # the grid keeps working
        assert_sound(grid)
        got, exists = grid.lookup(more)
        assert exists.all() and np.array_equal(got, more_values)


def test_set_cells_interrupted_inside_growth_keeps_grid_sound() -> None:
    """An interrupt in a growth triggered by ``set_cells``: partial insert, sound grid."""
    rng = np.random.default_rng(2)
    voxels = random_voxels(rng, 2000)
    values = rng.integers(-3_000_000, 3_000_000, 2000, dtype=np.int32)
    watched: list[Callable[..., object]] = [VoxelGrid.grow, VoxelGrid.set_cells]
    grid = VoxelGrid(initial_blocks=8)
    total = count_steps(watched, lambda: grid.set_cells(voxels, values))
    for step in range(0, total, 3):
        grid = VoxelGrid(initial_blocks=8)
        with raise_at_step(watched, step), pytest.raises(Injected):
            grid.set_cells(voxels, values)
        assert_sound(grid)
        got, exists = grid.lookup(voxels)
        assert np.array_equal(got[exists], values[exists])
        grid.set_cells(voxels, values)  # finishing the job gives the full grid
        assert_sound(grid)
        got, exists = grid.lookup(voxels)
        assert exists.all() and np.array_equal(got, values)


def test_prepared_growth_is_used_and_changes_no_cell() -> None:
    rng = np.random.default_rng(3)
    voxels = random_voxels(rng, 9000) * 8  # one block per cell
    values = rng.integers(-3_000_000, 3_000_000, 9000, dtype=np.int32)
    grid, plain = VoxelGrid(initial_blocks=8192), VoxelGrid(initial_blocks=8192)
    for g in (grid, plain):
        g.set_cells(voxels[:7000], values[:7000])
    grid.prepare_growth()  # 7000 of 8192 blocks in use: the next growth is prepared
    assert grid._spare is not None
    spare = grid._spare[0]
    assert grid.reserved_bytes > plain.reserved_bytes
    for g in (grid, plain):
        g.set_cells(voxels[7000:], values[7000:])  # needs the growth
    assert grid._spare is None and grid._arrays.block_coords is spare.block_coords
    assert grid._arrays.capacity == plain._arrays.capacity
    assert_sound(grid)
    for a, b in zip(grid.cells(), plain.cells(), strict=True):
        assert np.array_equal(a, b)
    got, exists = grid.lookup(voxels)
    assert exists.all() and np.array_equal(got, values)


def test_small_or_roomy_grids_prepare_nothing_and_shrinking_drops_the_spare() -> None:
    rng = np.random.default_rng(4)
    small = VoxelGrid(initial_blocks=64)
    small.set_cells(random_voxels(rng, 60), np.ones(60, dtype=np.int32))
    small.prepare_growth()
    assert small._spare is None
    roomy = VoxelGrid(initial_blocks=8192)
    roomy.set_cells(random_voxels(rng, 1000), np.ones(1000, dtype=np.int32))
    roomy.prepare_growth()
    assert roomy._spare is None
    full = VoxelGrid(initial_blocks=8192)
    full.set_cells(random_voxels(rng, 7500) * 8, np.ones(7500, dtype=np.int32))
    full.prepare_growth()
    assert full._spare is not None
    full.shrink_to_fit()
    assert full._spare is None
    assert_sound(full)
