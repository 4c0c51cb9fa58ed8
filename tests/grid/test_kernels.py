"""Each kernel run through its Python function (``.py_func``) agrees with the compiled one."""

from __future__ import annotations

import numpy as np
import pytest

from rolling_bonxai.grid import OccupancyMap, _kernels

TOP_LEVEL_KERNELS = [
    "insert_scan",
    "lookup_cells",
    "gather_cells",
    "take_box_ordered",
    "count_box_cells",
    "remove_box",
    "set_cells",
    "rebuild_table",
    "ray_walk",
]


def scenario() -> tuple[dict[tuple[int, int, int], int], list[bool]]:
    rng = np.random.default_rng(11)
    m = OccupancyMap(0.25)
    for _ in range(3):
        m.insert_point_cloud(rng.uniform(-4, 4, (40, 3)), (0.1, 0.2, -0.3), 3.0)
    m.grid.take_box(np.array([0, 0, 0]), np.array([6, 6, 6]), remove=True)
    m.grid.remove_box(np.array([-3, -9, -9]), np.array([-1, 9, 9]))
    m.set_cells([[1, 2, 3], [-9, 0, 40]], [5, -7])
    voxels, values = m.cells()
    cells = {(int(v[0]), int(v[1]), int(v[2])): int(x) for v, x in zip(voxels, values, strict=True)}
    occupied: list[bool] = m.is_occupied(rng.uniform(-4, 4, (50, 3))).tolist()
    return cells, occupied


def test_python_functions_match_compiled_kernels(monkeypatch: pytest.MonkeyPatch) -> None:
    compiled = scenario()
    for name in TOP_LEVEL_KERNELS:
        monkeypatch.setattr(_kernels, name, getattr(_kernels, name).py_func)
    interpreted = scenario()
    assert interpreted == compiled
    assert len(compiled[0]) > 100


@pytest.mark.parametrize("compiled", [True, False], ids=["jit", "py_func"])
def test_height_band_keeps_what_the_array_rule_keeps(
    compiled: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``within_heights``: both bounds inclusive, a NaN height kept (the scan drops it)."""
    from rolling_bonxai.grid.scan import within_heights

    kernel = _kernels.count_outside_heights
    monkeypatch.setattr(_kernels, "count_outside_heights", kernel if compiled else kernel.py_func)
    rng = np.random.default_rng(4)
    points = rng.uniform(-2.0, 2.0, (500, 3))
    points[:4, 2] = [-0.5, 0.5, np.nan, 0.5000001]  # on each bound, NaN, just past
    kept, dropped = within_heights(points, -0.5, 0.5)
    z = points[:, 2]
    want = points[~((z < -0.5) | (z > 0.5))]
    assert np.array_equal(kept, want, equal_nan=True) and dropped == 500 - want.shape[0]
    assert kept.shape[0] > 100 and dropped > 100 and np.isnan(kept[2, 2])
    inside = np.ascontiguousarray(kept[~np.isnan(kept[:, 2])])
    same, none = within_heights(inside, -0.5, 0.5)
    assert same is inside and none == 0  # nothing dropped: no copy


@pytest.mark.parametrize("compiled", [True, False])
def test_take_touched_claims_the_clean_touched_chunks(
    monkeypatch: pytest.MonkeyPatch, compiled: bool
) -> None:
    """Touched and clean (1) become dirty (2) and come back as keys; every mark is cleared."""
    from rolling_bonxai.grid.scan import ChunkFilter

    kernel = _kernels.take_touched
    monkeypatch.setattr(_kernels, "take_touched", kernel if compiled else kernel.py_func)
    rng = np.random.default_rng(5)
    lut_lo = np.array([-1, 2, -3], dtype=np.int64)
    active = rng.integers(0, 3, (3, 4, 5)).astype(np.uint8)  # 0 inactive, 1 clean, 2 dirty
    before = active.copy()
    chunk_filter = ChunkFilter(8, 4, lut_lo, active)
    chunk_filter.dirty[...] = rng.integers(0, 2, active.shape)
    claimed = (chunk_filter.dirty == 1) & (before == 1)
    want = [tuple(int(c) for c in index + lut_lo) for index in np.argwhere(claimed)]
    assert len(want) > 3 and np.any(chunk_filter.dirty & (before == 2))
    assert chunk_filter.take_touched(1, 2) == want
    assert np.array_equal(active, np.where(claimed, 2, before))
    assert not chunk_filter.dirty.any() and chunk_filter.dirty_chunks() == []


@pytest.mark.parametrize("compiled", [True, False])
def test_take_touched_within_a_box_reads_only_the_box(
    monkeypatch: pytest.MonkeyPatch, compiled: bool
) -> None:
    """Marks inside the box (keys, inclusive, clipped to the table) are claimed and cleared;
    those outside stay as they were."""
    from rolling_bonxai.grid.scan import ChunkFilter

    kernel = _kernels.take_touched
    monkeypatch.setattr(_kernels, "take_touched", kernel if compiled else kernel.py_func)
    rng = np.random.default_rng(6)
    lut_lo = np.array([-1, 2, -3], dtype=np.int64)
    active = rng.integers(0, 3, (4, 5, 6)).astype(np.uint8)
    before = active.copy()
    chunk_filter = ChunkFilter(8, 4, lut_lo, active)
    chunk_filter.dirty[...] = rng.integers(0, 2, active.shape)
    marks = chunk_filter.dirty.copy()
    inside = np.zeros(active.shape, dtype=bool)
    inside[1:3, :3, 2:] = True  # keys x 0..1, y 2..4 (from below the table), z -1..9 (past it)
    claimed = inside & (marks == 1) & (before == 1)
    want = [tuple(int(c) for c in index + lut_lo) for index in np.argwhere(claimed)]
    assert len(want) > 2
    assert chunk_filter.take_touched(1, 2, ((0, -5, -1), (1, 4, 9))) == want
    assert np.array_equal(active, np.where(claimed, 2, before))
    assert np.array_equal(chunk_filter.dirty, np.where(inside, 0, marks))
