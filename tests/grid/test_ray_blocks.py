"""``create_ray_blocks`` creates the blocks the voxel-by-voxel serial pass would, in its order.

The serial pass of ``_mark_rays_range`` (``create=True``) is the reference: it walks every
voxel of every ray and creates a block when it first needs one. The block walk must give the
same rows in the same order (cells come out of a grid in row order), for rays in every
direction, with no chunk filter, chunks on block edges and chunks that cut blocks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from rolling_bonxai.grid import OccupancyMap, _kernels
from rolling_bonxai.grid import scan as scan_module
from rolling_bonxai.grid.voxel_grid import VoxelGrid

CHUNKINGS = [(0, 0), (16, 8), (80, 40), (10, 5), (7, 3)]  # (voxels per chunk, offset)


def rays(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Endpoints in every direction and length (axis-aligned, diagonal, zero), one origin."""
    rng = np.random.default_rng(seed)
    origin = rng.integers(-20, 20, 3).astype(np.int32)
    random = origin + rng.integers(-90, 90, (600, 3))
    axes = origin + np.concatenate([np.eye(3, dtype=np.int64) * s for s in (-70, 1, 45)])
    diagonal = origin + np.array([[33, 33, 33], [-17, 17, -17], [0, 0, 0], [8, -8, 0]])
    endpoints = np.concatenate([random, axes, diagonal]).astype(np.int32)
    return np.ascontiguousarray(endpoints), origin


def active_table(
    chunk_n: int, offset: int, origin: np.ndarray, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """A random pattern of active chunks covering the rays (all active without a filter).

    The chunks around the origin's are all active, so rays that end near it skip the chunk
    test (``active_box``) and the others take it.
    """
    if chunk_n == 0:
        return np.ones((1, 1, 1), np.uint8), np.zeros(3, np.int64)
    span = 220 // chunk_n + 3
    rng = np.random.default_rng(seed)
    active = (rng.random((span, span, span)) < 0.7).astype(np.uint8)
    lut_lo = np.full(3, -(span // 2), np.int64)
    c = (origin.astype(np.int64) + offset) // chunk_n - lut_lo
    active[c[0] - 1 : c[0] + 2, c[1] - 1 : c[1] + 2, c[2] - 1 : c[2] + 2] = 1
    return active, lut_lo


def serial_pass_blocks(
    endpoints: np.ndarray, origin: np.ndarray, chunk_n: int, offset: int, seed: int
) -> np.ndarray:
    grid = VoxelGrid(initial_blocks=200_000)
    active, lut_lo = active_table(chunk_n, offset, origin, seed)
    no_box = np.array([1, 1, 1, 0, 0, 0], np.int64)  # every ray tests its chunks
    todo = np.ones(endpoints.shape[0], np.uint8)
    table, coords, logodds, mask, touched, touched_scan, meta = grid.kernel_arrays
    endpoint_mask, scan_blocks = grid.scan_scratch
    stopped, _ = _kernels._mark_rays_range(
        table, coords, logodds, mask, meta, True, endpoints, origin, todo, 0,
        endpoints.shape[0], 1, chunk_n, offset, active, lut_lo, no_box,
        touched, endpoint_mask, touched_scan, scan_blocks, np.zeros(1, np.int64), touched_scan, 1,
        np.zeros_like(active),
    )  # fmt: skip
    assert stopped == endpoints.shape[0]
    return coords[: grid.block_count].copy()


def block_walk_blocks(
    kernel: Callable[..., Any],
    endpoints: np.ndarray,
    origin: np.ndarray,
    chunk_n: int,
    offset: int,
    seed: int,
) -> np.ndarray:
    grid = VoxelGrid()  # small: the walk must stop for capacity and resume
    active, lut_lo = active_table(chunk_n, offset, origin, seed)
    o = origin.astype(np.int64)
    box = np.array(_kernels.active_box(o[0], o[1], o[2], chunk_n, offset, active, lut_lo))
    if chunk_n:
        assert box[3] - box[0] >= 3 * chunk_n  # some rays skip the chunk test
    todo = np.ones(endpoints.shape[0], np.uint8)
    todo[::7] = _kernels.RAY_SKIP  # skipped rays create nothing
    start, stops = 0, 0
    while True:
        start = int(
            kernel(
                *grid.kernel_arrays,
                endpoints,
                origin,
                todo,
                start,
                chunk_n,
                offset,
                active,
                lut_lo,
                box,
            )
        )
        if start >= endpoints.shape[0]:
            break
        stops += 1
        steps = int(np.abs(endpoints[start].astype(np.int64) - origin).max())
        grid.grow(steps + 1)
    assert stops > 0
    assert np.array_equal(todo[::7], np.zeros_like(todo[::7]))
    assert np.all(todo[np.arange(todo.shape[0]) % 7 != 0] == _kernels.RAY_CAST)
    return grid.kernel_arrays[1][: grid.block_count].copy()


@pytest.mark.parametrize("compiled", [True, False], ids=["jit", "py_func"])
@pytest.mark.parametrize(("chunk_n", "offset"), CHUNKINGS)
def test_block_walk_creates_the_serial_pass_blocks_in_its_order(
    compiled: bool, chunk_n: int, offset: int
) -> None:
    kernel = _kernels.create_ray_blocks if compiled else _kernels.create_ray_blocks.py_func
    for seed in range(3 if compiled else 1):
        endpoints, origin = rays(seed)
        kept = np.arange(endpoints.shape[0]) % 7 != 0
        expected = serial_pass_blocks(
            np.ascontiguousarray(endpoints[kept]), origin, chunk_n, offset, seed
        )
        got = block_walk_blocks(kernel, endpoints, origin, chunk_n, offset, seed)
        assert expected.shape[0] > 500
        assert np.array_equal(got, expected)


def test_a_cold_parallel_scan_keeps_the_serial_block_order(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two threads with the block walk give the serial pass's rows, cells and counts."""
    rng = np.random.default_rng(9)
    directions = rng.normal(size=(12000, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    points = directions * rng.uniform(0.5, 9.0, (12000, 1))
    results = []
    for threshold in (2**62, 1):  # serial, then two threads
        monkeypatch.setattr(scan_module, "_PARALLEL_MIN_RAYS", threshold)
        m = OccupancyMap(0.1)
        m.insert_point_cloud(points, (0.05, 0.05, 0.05), 8.0)
        m.insert_point_cloud(points + 2.0, (2.05, 2.05, 2.05), 8.0)  # half of it new space
        assert m.last_result is not None
        voxels, values = m.cells()
        results.append(
            (
                m.grid.kernel_arrays[1][: m.grid.block_count].tobytes(),
                voxels.tobytes(),
                values.tobytes(),
                m.last_result.ray_voxels,
                m.last_result.changed_cells,
            )
        )
    assert results[0] == results[1]
