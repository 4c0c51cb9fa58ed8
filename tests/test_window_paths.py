"""The neighbourhood window worked out from arrays moves the map as asking every chunk does.

``RollingOccupancyMap`` takes the array path (``chunks/window.py``) for the neighbourhood
policy and asks the policy about every chunk for any other; a subclass of the policy takes
the second path with the same answers, so two maps fed the same calls must agree at every
step: the same chunks in memory, the same chunks on their way out, the same loads, the same
cells and the same files. Neither their order nor their dirty flags are compared: after a
return, loads finish on worker threads in any order, and a chunk read back before its save
landed comes from memory and is dirty, one read after it is clean. (The order is checked in
``tests/chunks/test_window.py``.)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from rolling_bonxai.chunks import CubeWanted, NeighborhoodPolicy
from rolling_bonxai.rolling_map import RollingOccupancyMap
from tests.conftest import ring_scan, rolling_params


@dataclasses.dataclass(frozen=True)
class AskedNeighbourhood(NeighborhoodPolicy):
    """The neighbourhood policy, taking the path that asks it about every chunk."""


def state(rm: RollingOccupancyMap) -> tuple[object, ...]:
    voxels, values = rm.cells()
    order = np.lexsort(voxels.T[::-1])
    return (
        sorted(rm._active),
        sorted(rm._evicting),
        sorted(rm._pending),
        voxels[order].tolist(),
        values[order].tolist(),
    )


def test_both_window_paths_move_the_map_alike(tmp_path: Path) -> None:
    maps = []
    for name in ("arrays", "asked"):
        params = rolling_params(tmp_path / name, radius=2, chunk_size=0.8)
        rm = RollingOccupancyMap(params, deterministic=True)
        if name == "asked":
            rm._policy = AskedNeighbourhood(radius=2)
        maps.append(rm)
    # Steps, jumps of several chunks, diagonals, a return to where the map began, a box made
    # resident far away and released, and scans that leave chunks dirty on the way.
    path = [(0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (1.3, 0.2, 0.0), (4.1, -2.5, 0.9)]
    path += [(4.3, -2.2, 1.7), (-3.0, 3.0, -1.0), (0.1, 0.1, 0.1), (0.9, 0.9, 0.9)]
    with maps[0], maps[1]:
        for step, origin in enumerate(path * 2):
            sensor = np.asarray(origin) + 0.05
            points = ring_scan(sensor, 1.0, n=200, seed=step)
            if step == 5:
                for rm in maps:
                    rm.make_resident((8.0, 8.0, 0.0), (9.5, 8.5, 0.5))
            if step == 11:
                for rm in maps:
                    rm.release_resident()
            for rm in maps:
                rm.insert_point_cloud(points, sensor)
            assert state(maps[0]) == state(maps[1]), step
            assert isinstance(maps[0]._wanted, CubeWanted)  # each took its own path
            assert isinstance(maps[1]._wanted, set)
            assert len(maps[0]._wanted) == len(maps[1]._wanted), step
            probes = [
                (x, y, z) for x in range(-8, 14, 3) for y in range(-8, 14, 3) for z in (-1, 0, 2)
            ]
            assert [k in maps[0]._wanted for k in probes] == [k in maps[1]._wanted for k in probes]
    files = [
        sorted(p.relative_to(tmp_path / n) for p in (tmp_path / n).rglob("*.chunk"))
        for n in ("arrays", "asked")
    ]
    assert files[0] == files[1] and len(files[0]) > 20
    for relative in files[0]:
        assert (tmp_path / "arrays" / relative).read_bytes() == (
            tmp_path / "asked" / relative
        ).read_bytes()
