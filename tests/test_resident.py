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
