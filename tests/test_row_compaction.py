"""The rolling map's grid appends new blocks and closes the rows evictions free, in slices."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai import rolling_map
from rolling_bonxai._idle import THREAD_NAME
from rolling_bonxai.rolling_map import RollingOccupancyMap
from tests._inject import assert_sound
from tests.conftest import ring_scan, rolling_params

NO_IDLE: dict[str, object] = {"rolling.asyncio.idle_maintenance": False}


def drive(rm: RollingOccupancyMap, steps: int, start: float = 0.0) -> list[tuple[int, int]]:
    """Scans 0.8 m apart along x; (rows, blocks) of the grid after each."""
    seen = []
    for i in range(steps):
        origin = np.array([start + 0.8 * i, 0.05, 0.05])
        rm.insert_point_cloud(ring_scan(origin, 2.5, n=2000, seed=i, z_spread=1.5), origin)
        grid = rm._map.grid
        seen.append((grid.row_count, grid.block_count))
    return seen


def test_a_deterministic_map_never_holds_more_free_rows_than_its_share(store_root: Path) -> None:
    params = rolling_params(store_root, overrides=NO_IDLE)
    with RollingOccupancyMap(params, deterministic=True) as rm:
        assert rm._map.grid.appends_rows
        seen = drive(rm, 30)
        assert_sound(rm._map.grid)
    assert all(rows - blocks <= rolling_map._COMPACT_FREE_SHARE * blocks for rows, blocks in seen)
    shrunk = [i for i in range(1, len(seen)) if seen[i][0] < seen[i - 1][0]]
    assert len(shrunk) >= 2, seen  # compactions ran and gave rows back


def test_a_compaction_is_spread_a_slice_per_scan_and_ends(
    store_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without time to spare, a compaction takes several scans; staying put, it ends."""
    monkeypatch.setattr(rolling_map, "_COMPACT_SLICE_BLOCKS", 8)
    monkeypatch.setattr(rolling_map, "_EVICTION_SHARE", 0.0)  # no budget: one slice a scan
    with RollingOccupancyMap(rolling_params(store_root, overrides=NO_IDLE)) as rm:
        drive(rm, 12)
        grid = rm._map.grid
        scans = 0
        for _ in range(400):
            if not rm._compacting and not rm._evicting:
                break
            origin = np.array([0.8 * 11, 0.05, 0.05])
            rm.insert_point_cloud(np.zeros((0, 3)), origin)  # stays in its chunk
            scans += 1
            assert_sound(grid)
        assert not rm._compacting
        assert scans > 3
        assert grid.free_row_count <= rolling_map._COMPACT_FREE_SHARE * grid.block_count


def test_the_idle_thread_ends_a_compaction_between_scans(
    store_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A scan leaves a compaction under way; the idle thread moves its slices until it ends."""
    monkeypatch.setattr(rolling_map, "_COMPACT_SLICE_BLOCKS", 8)
    monkeypatch.setattr(rolling_map, "_EVICTION_SHARE", 0.0)
    slices_by: list[str] = []  # the thread of each slice
    compact_slice = RollingOccupancyMap._compact_slice

    def spy(rm: RollingOccupancyMap) -> bool:
        slices_by.append(threading.current_thread().name)
        return compact_slice(rm)

    monkeypatch.setattr(RollingOccupancyMap, "_compact_slice", spy)
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        for i in range(40):
            drive(rm, 1, start=0.8 * i)
            if THREAD_NAME in slices_by:
                break
        assert THREAD_NAME in slices_by
        deadline = time.monotonic() + 30
        while rm._compacting and time.monotonic() < deadline:  # no more scans
            time.sleep(0.01)
        assert not rm._compacting
        with rm._writing():
            assert_sound(rm._map.grid)
