"""Making a saved region resident without driving there."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.rolling_map import MAX_RESIDENT_CHUNKS, RollingOccupancyMap
from tests.conftest import ring_scan, rolling_params


def test_a_reopened_map_answers_for_a_resident_region_without_moving(store_root: Path) -> None:
    params = rolling_params(store_root, radius=1)
    wall = ring_scan(np.array([10.0, 0.0, 0.0]), 1.2, n=600)
    with RollingOccupancyMap(params) as rm:
        for _ in range(3):
            rm.insert_point_cloud(wall, (10.0, 0.0, 0.0))
        hit = rm.is_occupied(wall)
        assert hit.mean() > 0.5
    with RollingOccupancyMap(params) as rm:
        rm.insert_point_cloud(np.zeros((0, 3)), (-20.0, 0.0, 0.0))  # far from the wall
        assert not rm.is_occupied(wall).any()
        keys = rm.make_resident((8.5, -1.5, -1.0), (11.5, 1.5, 1.0))
        assert set(keys) <= set(rm.active_chunks())
        np.testing.assert_array_equal(rm.is_occupied(wall), hit)
        rm.insert_point_cloud(np.zeros((0, 3)), (-30.0, 0.0, 0.0))  # moving keeps them
        np.testing.assert_array_equal(rm.is_occupied(wall), hit)
        rm.release_resident()
        rm.insert_point_cloud(np.zeros((0, 3)), (-40.0, 0.0, 0.0))
        assert not set(keys) & set(rm.active_chunks())


def test_make_resident_refuses_bad_or_huge_boxes() -> None:
    with RollingOccupancyMap(rolling_params(None)) as rm:
        with pytest.raises(ValueError, match="below"):
            rm.make_resident((1, 1, 1), (0, 0, 0))
        with pytest.raises(ValueError, match="finite"):
            rm.make_resident((np.nan, 0, 0), (1, 1, 1))
        with pytest.raises(ValueError, match=str(MAX_RESIDENT_CHUNKS)):
            rm.make_resident((-1000, -1000, -10), (1000, 1000, 10))


def test_an_offline_run_stops_on_a_chunk_it_cannot_read_and_keeps_the_file(
    store_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Deterministic mode waits for reads, but not forever, and never maps a chunk empty."""
    import rolling_bonxai.rolling_map as rolling_map
    from rolling_bonxai.errors import StorageError

    params = rolling_params(store_root, radius=1)
    wall = ring_scan(np.array([0.0, 0.0, 0.0]), 1.2, n=600)
    with RollingOccupancyMap(params) as rm:
        rm.insert_point_cloud(wall, (0.0, 0.0, 0.0))
    victim = store_root / "0_0_0" / "0_0_0.chunk"
    good = victim.read_bytes()
    kept = victim.with_name("kept.bin")
    monkeypatch.setattr(rolling_map, "DETERMINISTIC_READ_TIMEOUT_S", 1.5)
    with RollingOccupancyMap(params, deterministic=True) as rm:  # the store knows the chunk
        victim.rename(kept)
        victim.mkdir()  # a real read error (EISDIR) that is not the file's fault
        try:
            with pytest.raises(StorageError, match=r"\(0, 0, 0\).*could not be read"):
                rm.insert_point_cloud(wall, (0.0, 0.0, 0.0))
            assert (0, 0, 0) not in rm.active_chunks()
        finally:
            victim.rmdir()
            kept.rename(victim)
    assert victim.read_bytes() == good
