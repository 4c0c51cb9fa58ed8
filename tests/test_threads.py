"""Queries from other threads (issue 7 item 6): readers during inserts, two maps on two
threads, and the readers-writer lock itself."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai._rwlock import ReadWriteLock
from rolling_bonxai.rolling_map import RollingOccupancyMap
from tests.conftest import rolling_params

WAIT_S = 120.0  # hang guard only


def test_rwlock_writer_excludes_readers_and_waits_for_them() -> None:
    lock = ReadWriteLock()
    lock.acquire_read()
    lock.acquire_read()  # readers share
    writer_in = threading.Event()

    def write() -> None:
        lock.acquire_write()
        writer_in.set()
        lock.acquire_read()  # the writer may read inside its own write
        lock.release_read()
        lock.release_write()

    writer = threading.Thread(target=write)
    writer.start()
    assert not writer_in.wait(0.05)  # two readers hold it
    lock.release_read()
    assert not writer_in.wait(0.05)  # one still does
    lock.release_read()
    assert writer_in.wait(WAIT_S)
    writer.join(WAIT_S)
    lock.acquire_write()  # free again
    lock.release_write()


def test_rwlock_waiting_writer_blocks_new_readers() -> None:
    lock = ReadWriteLock()
    lock.acquire_read()
    writer_waiting = threading.Event()
    order: list[str] = []

    def write() -> None:
        writer_waiting.set()
        lock.acquire_write()
        order.append("writer")
        lock.release_write()

    def read() -> None:
        lock.acquire_read()
        order.append("reader")
        lock.release_read()

    writer = threading.Thread(target=write)
    writer.start()
    assert writer_waiting.wait(WAIT_S)
    while lock._waiting_writers == 0:  # the writer is queued behind our read
        threading.Event().wait(0.001)
    reader = threading.Thread(target=read)
    reader.start()
    lock.release_read()
    writer.join(WAIT_S)
    reader.join(WAIT_S)
    assert order == ["writer", "reader"]


# ---------------------------------------------------------------- readers during inserts

RES = 0.1
WALL_Y = 1.05  # the centre of voxel row 10: every wall voxel is an endpoint of every scan


def _wall_points() -> np.ndarray:
    """Centres of a wall's voxels: x in [-0.6, 0.6), z in [-0.3, 0.3) m, at y = 1.05 m."""
    xs = (np.arange(-6, 6) + 0.5) * RES
    zs = (np.arange(-3, 3) + 0.5) * RES
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    return np.stack([gx.ravel(), np.full(gx.size, WALL_Y), gz.ravel()], axis=1)


def _floor_points(rng: np.random.Generator) -> np.ndarray:
    """Points behind the robot (y = -1.2 m), spread along x so far chunks get dirty."""
    n = 1500
    return np.stack(
        [rng.uniform(-2.4, 4.0, n), rng.uniform(-2.3, -0.9, n), rng.uniform(-0.7, 0.7, n)], axis=1
    )


def test_four_readers_during_inserts_with_evictions_never_wrong(tmp_path: Path) -> None:
    """Four threads query a static wall (occupied) and the free space in front of it while
    the mapper drives back and forth between two chunks (a transition, loads and evictions
    every few scans): every answer is right."""
    rng = np.random.default_rng(0)
    wall = _wall_points()
    positions = [np.array([0.05, 0.05, 0.05]), np.array([1.65, 0.05, 0.05])]
    with RollingOccupancyMap(rolling_params(tmp_path / "map")) as rm:
        for origin in positions * 2:  # the floor first: the wall's blocks come last in the
            rm.insert_point_cloud(_floor_points(rng), origin)  # pool, and evictions move them
        for origin in positions * 6:  # every wall cell reaches its clamp: values stop changing
            rm.insert_point_cloud(np.vstack([wall, _floor_points(rng)]), origin)
        assert rm.is_occupied(wall).all()
        wall_key = (0, 1, 0)  # y in [0.8, 2.4) m: only the wall's rays reach it
        wall_chunk = rm.chunk_cells(wall_key)
        assert wall_chunk[0].shape[0] > 100
        # free voxels in front of the wall, in chunks cx 0 and 1 (always in the window)
        free_voxels = rm.free_voxels()
        keep = (free_voxels[:, 1] >= 2) & (free_voxels[:, 0] >= -8) & (free_voxels[:, 0] < 24)
        free = (free_voxels[keep].astype(np.float64) + 0.5) * RES
        assert free.shape[0] > 100
        stop = threading.Event()
        wrong = [0] * 4
        queries = [0] * 4
        errors: list[BaseException] = []

        def reader(i: int) -> None:
            try:
                while not stop.is_set():
                    wrong[i] += int(np.count_nonzero(~rm.is_occupied(wall)))
                    wrong[i] += int(np.count_nonzero(~rm.is_free(free)))
                    wrong[i] += int(np.count_nonzero(rm.is_unknown(wall)))
                    voxels, values = rm.chunk_cells(wall_key)
                    same = np.array_equal(voxels, wall_chunk[0])
                    wrong[i] += int(not (same and np.array_equal(values, wall_chunk[1])))
                    rm.stats()  # walks the chunk dictionaries
                    queries[i] += 4
            except BaseException as err:
                errors.append(err)

        threads = [threading.Thread(target=reader, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        evicted = loaded = 0
        try:
            for i in range(60):
                stats = rm.insert_point_cloud(
                    np.vstack([wall, _floor_points(rng)]), positions[(i // 2) % 2]
                )
                evicted += stats.chunks_evicted
                loaded += stats.chunks_loaded
        finally:
            stop.set()
            for t in threads:
                t.join(WAIT_S)
        assert errors == []
        assert min(queries) > 0
        assert evicted > 0 and loaded > 0
        assert sum(wrong) == 0, f"{sum(wrong)} wrong answers in {sum(queries)} queries"


# ---------------------------------------------------------------- two maps, two threads

_TWO_MAPS = """
import sys, threading
import numpy as np
from rolling_bonxai.grid import _threading
from rolling_bonxai.rolling_map import RollingOccupancyMap
from tests.conftest import rolling_params

def run(seed, out):
    rng = np.random.default_rng(seed)
    with RollingOccupancyMap(rolling_params(None)) as rm:
        for i in range(12):
            origin = np.array([0.3 * i, 0.0, 0.0])
            cloud = origin + rng.normal(0.0, 3.0, (6000, 3))  # > 4096 rays: two-way marking
            rm.insert_point_cloud(cloud, origin)
        out[seed] = rm.occupied_voxels().shape[0]

out = {}
threads = [threading.Thread(target=run, args=(s, out)) for s in range(2)]
for t in threads:
    t.start()
for t in threads:
    t.join()
assert len(out) == 2 and min(out.values()) > 0, out
print("layer", _threading.threading_layer())
"""


@pytest.mark.parametrize("layer", ["default", "workqueue"])
def test_two_maps_on_two_threads_finish(layer: str) -> None:
    """In a subprocess, so an abort fails the test instead of killing pytest. ``workqueue``
    aborts on concurrent parallel launches unless they are serialized."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(Path(__file__).parents[1] / "src"), str(Path(__file__).parents[1])]
    )
    env["NUMBA_NUM_THREADS"] = "2"
    if layer != "default":
        env["NUMBA_THREADING_LAYER"] = layer
    else:
        env.pop("NUMBA_THREADING_LAYER", None)
    proc = subprocess.run(
        [sys.executable, "-c", _TWO_MAPS],
        capture_output=True,
        text=True,
        timeout=WAIT_S,
        env=env,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    reported = proc.stdout.split()[-1]
    assert reported in {"tbb", "omp", "workqueue"}
    if layer != "default":
        assert reported == layer
