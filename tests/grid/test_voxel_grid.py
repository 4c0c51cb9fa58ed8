"""VoxelGrid growth is all-or-nothing: an exception at any bytecode leaves a sound grid."""

from __future__ import annotations

import subprocess
import sys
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


def test_grids_grow_inside_one_reservation_without_copying() -> None:
    rng = np.random.default_rng(3)
    voxels = random_voxels(rng, 40_000) * 8  # one block per cell
    values = rng.integers(-3_000_000, 3_000_000, 40_000, dtype=np.int32)
    grid = VoxelGrid(initial_blocks=8)
    room = grid._storage.room  # reserved from the start
    assert room is not None and room[0].shape[0] >= 40_000
    for part in (slice(0, 500), slice(500, 9000), slice(9000, None)):
        capacity, logodds = grid._arrays.capacity, grid._arrays.logodds
        grid.set_cells(voxels[part], values[part])  # grows, inside the same reservation
        assert grid._storage.room is room and grid._arrays.capacity > capacity
        assert np.shares_memory(grid._arrays.logodds, logodds)  # a longer view, no copy
    assert_sound(grid)
    got, exists = grid.lookup(voxels)
    assert exists.all() and np.array_equal(got, values)


def test_shrinking_a_reserved_grid_gives_pages_back_and_keeps_cells() -> None:
    rng = np.random.default_rng(4)
    voxels = random_voxels(rng, 12_000) * 8
    values = rng.integers(1, 3_000_000, 12_000, dtype=np.int32)
    grid = VoxelGrid(initial_blocks=8)
    grid.set_cells(voxels, values)
    room = grid._storage.room
    assert room is not None
    kept = voxels[:, 0] < 0
    grid.remove_box(np.array([0, -800, -800]), np.array([800, 800, 800]))
    used = grid.block_count
    assert used == int(kept.sum())
    assert np.any(room[1][used:12_000])  # removed blocks leave stale rows past the used ones
    before = grid.reserved_bytes
    grid.shrink_to_fit()
    assert grid.reserved_bytes < before and grid._arrays.capacity == used
    page_rows = -(-4096 // room[1][0].nbytes)  # the partly used page stays
    assert not np.any(room[1][used + page_rows : 12_000])  # released: reads as zeros again
    assert_sound(grid)
    got, exists = grid.lookup(voxels[kept])
    assert exists.all() and np.array_equal(got, values[kept])
    grid.set_cells(voxels[~kept], values[~kept])  # and it grows back into the same room
    assert grid._storage.room is room
    got, exists = grid.lookup(voxels)
    assert exists.all() and np.array_equal(got, values)


def test_a_refused_reservation_falls_back_to_copying() -> None:
    """Under a real address-space limit (``RLIMIT_AS``) the reservation is refused."""
    code = """
import resource, numpy as np
from rolling_bonxai.grid.voxel_grid import VoxelGrid
from rolling_bonxai.grid._reserve import reserve
resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))
assert reserve(1 << 24, (512,), np.int32) is None  # 32 GiB of address space: refused
rng = np.random.default_rng(5)
flat = rng.choice(200**3, size=20_000, replace=False)
voxels = (np.stack([flat // 40_000, (flat // 200) % 200, flat % 200], 1) * 8).astype(np.int32)
grid = VoxelGrid(initial_blocks=8)
grid.set_cells(voxels, np.arange(20_000, dtype=np.int32))
assert grid._storage.room is None and grid._arrays.capacity >= 20_000
got, exists = grid.lookup(voxels)
assert exists.all() and np.array_equal(got, np.arange(20_000))
print("ok")
"""
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr
