"""Evictions are spread over scans: a count, a time budget, and a window-sized backlog bound.

These tests look at the backlog a scan leaves, so the idle-maintenance thread (which would
take it between the scans) is off: ``tests/test_idle_maintenance.py`` covers that thread.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai import rolling_map
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.rolling_map import RollingOccupancyMap
from tests.conftest import ring_scan, rolling_params

Cells = dict[tuple[int, int, int], int]
NO_IDLE: dict[str, object] = {"rolling.asyncio.idle_maintenance": False}


def as_dict(voxels: np.ndarray, values: np.ndarray) -> Cells:
    return {(int(v[0]), int(v[1]), int(v[2])): int(x) for v, x in zip(voxels, values, strict=True)}


def jump(rm: RollingOccupancyMap, x: float) -> None:
    rm.insert_point_cloud(np.zeros((0, 3)), (x, 0.05, 0.05))


def test_budget_takes_one_chunk_and_the_saver_gets_its_cells(store_root: Path) -> None:
    with RollingOccupancyMap(rolling_params(store_root, overrides=NO_IDLE)) as rm:
        origin = np.array([0.0, 0.05, 0.05])
        rm.insert_point_cloud(ring_scan(origin, 1.2), origin)
        before = {key: as_dict(*rm.chunk_cells(key)) for key in rm.active_chunks()}
        jump(rm, 40.0)  # the transition scan deactivates all 27 chunks and takes none
        assert rm.stats().evicting_chunks == 27 == rm._eviction_backlog_bound()
        rm._drain_evictions(5, budget_s=0.0)  # an exhausted budget still takes one chunk
        assert rm.stats().evicting_chunks == 26
        rm._drain_evictions(5)
        assert rm.stats().evicting_chunks == 21
        rm._drain_evictions(21)
        assert rm.flush(timeout_s=30)
        store = rm.store
        assert store is not None
        for key, cells in before.items():
            if cells:  # every chunk that held cells reached the disk unchanged
                decoded = decode_cells(store.read(key, 0))
                assert as_dict(decoded.voxels, decoded.logodds) == cells, key
        assert sum(map(len, before.values())) > 300


def test_backlog_over_the_window_is_drained_on_the_transition_scan(store_root: Path) -> None:
    with RollingOccupancyMap(rolling_params(store_root, overrides=NO_IDLE)) as rm:
        jump(rm, 0.0)
        jump(rm, 40.0)
        assert rm.stats().evicting_chunks == 27
        jump(rm, 80.0)  # 54 waiting, more than the window: the excess goes at once
        assert rm.stats().evicting_chunks == rm._eviction_backlog_bound() == 27
        jump(rm, 80.01)  # same chunk: its share of ceil(27 / 8), within the time budget
        assert 23 <= rm.stats().evicting_chunks <= 26


def test_deterministic_mode_takes_the_whole_share(store_root: Path) -> None:
    with RollingOccupancyMap(
        rolling_params(store_root, overrides=NO_IDLE), deterministic=True
    ) as rm:
        jump(rm, 0.0)
        jump(rm, 40.0)
        assert rm._eviction_budget_s() == math.inf
        jump(rm, 40.01)
        assert rm.stats().evicting_chunks == 27 - math.ceil(27 / 8)


def test_a_scan_whose_load_merges_used_the_budget_takes_no_eviction(
    store_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Load merges come out of the eviction budget: a scan that merged loads and has no
    budget left takes no chunk while the backlog is within its bound."""
    with RollingOccupancyMap(rolling_params(store_root, overrides=NO_IDLE)) as rm:
        origin = np.array([0.0, 0.05, 0.05])
        rm.insert_point_cloud(ring_scan(origin, 1.2), origin)
        jump(rm, 40.0)
        rm._drain_evictions(27)
        assert rm.flush(timeout_s=30)
        jump(rm, 0.0)  # back: loads of the saved chunks requested, the 27 at 40 m deactivated
        io = rm._io
        assert io is not None and io.wait_for_loads(timeout_s=30)  # finished, not merged yet
        waiting = rm.stats().evicting_chunks
        assert waiting == 27
        monkeypatch.setattr(rolling_map, "_EVICTION_SHARE", 0.0)  # no budget at all
        stats = rm.insert_point_cloud(np.zeros((0, 3)), (0.01, 0.05, 0.05))
        assert stats.chunks_loaded > 0 and not stats.transition
        assert rm.stats().evicting_chunks == waiting  # the merges took the scan's budget
        assert rm.wait_for_loads(timeout_s=30)  # merges what is left
        jump(rm, 0.02)  # nothing merged: at least one chunk, as before
        assert rm.stats().evicting_chunks < waiting


def test_a_heavy_scan_does_not_enlarge_the_next_budgets(store_root: Path) -> None:
    """The maintenance budgets follow the median of the recent updates, not the last one:
    a scan that was heavy must not hand the next one more transition work."""
    with RollingOccupancyMap(rolling_params(store_root, overrides=NO_IDLE)) as rm:
        origin = np.array([0.0, 0.05, 0.05])
        for _ in range(5):
            rm.insert_point_cloud(ring_scan(origin, 1.2, n=8), origin)
        light = list(rm._recent_integrate_s)
        rm.insert_point_cloud(ring_scan(origin, 1.2, n=200_000), origin)
        heavy = rm._last_integrate_s
        # 25,000x the rays; the map's first scan also pays one-off costs (kernels loaded from
        # the cache, the chunk table built), which can exceed a heavy scan's whole update
        assert heavy > max(light[1:])
        budget = rm._eviction_budget_s()
        assert budget == rolling_map._EVICTION_SHARE * float(np.median([*light, heavy]))
        assert budget < rolling_map._EVICTION_SHARE * heavy
