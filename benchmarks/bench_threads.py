"""What thread-safe queries cost: query throughput alone and during inserts, insert time with
and without reader threads.

Usage:
    .venv/bin/python benchmarks/bench_threads.py                  # 120 scans, 1 and 4 readers
    .venv/bin/python benchmarks/bench_threads.py --scans 60 --readers 1

One synthetic city drive (`sim.city_world`, 16x512 lidar, 0.1 m voxels, 8 m chunks, disk on).

1. **Queries alone**: a reader thread calls ``is_occupied`` on batches of 1 and of 1,000
   points near the robot for ``--seconds``, nothing else running; queries/s. The 1-point
   batch shows the per-call cost of the lock, the 1,000-point batch a useful query.
2. **Queries during inserts**: the same readers while the mapping thread inserts the drive.
3. **Insert time**: median and p99 of ``insert_point_cloud`` over the drive, with no reader
   and with ``--readers`` threads querying 1,000-point batches flat out.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from _common import machine_info

from rolling_bonxai import RollingOccupancyMap, RollingParams, sim, warmup


def make_params(root: Path) -> RollingParams:
    return RollingParams().with_overrides(
        **{
            "occupancy.resolution": 0.1,
            "rolling.coordinate_system.chunk_size": 8.0,
            "rolling.loading_policy.neighborhood.radius": 2,
            "rolling.asyncio.enable_io": True,
            "rolling.storage.full_save_folder_path": str(root),
            "sensor_model.max_range": 30.0,
        }
    )


def drive(count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    world = sim.city_world(seed=0)
    path = sim.city_path(world, 0.5 * count + 1.0, step_m=0.5)
    out = []
    for pose in path.world_from_sensor[:count]:
        points = sim.spinning_lidar(world, pose, rows=16, cols=512, max_range_m=30.0)
        out.append((points, pose[:3, 3].copy()))
    return out


class Readers:
    """``n`` threads calling ``is_occupied`` on a fixed batch until stopped."""

    def __init__(self, rm: RollingOccupancyMap, batch: np.ndarray, n: int) -> None:
        self._rm = rm
        self._batch = batch
        self._stop = threading.Event()
        self.calls = [0] * n
        self._threads = [threading.Thread(target=self._run, args=(i,)) for i in range(n)]

    def _run(self, i: int) -> None:
        while not self._stop.is_set():
            self._rm.is_occupied(self._batch)
            self.calls[i] += 1

    def __enter__(self) -> Readers:
        self.started = time.perf_counter()
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self._threads:
            t.join()
        self.elapsed = time.perf_counter() - self.started

    @property
    def rate(self) -> float:
        return sum(self.calls) / self.elapsed


def insert_all(rm: RollingOccupancyMap, cached: list[tuple[np.ndarray, np.ndarray]]) -> list[float]:
    times = []
    for points, origin in cached:
        t0 = time.perf_counter()
        rm.insert_point_cloud(points, origin)
        times.append(time.perf_counter() - t0)
    return times


def p99(values: list[float]) -> float:
    return float(np.percentile(values, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=120)
    parser.add_argument("--readers", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    warmup()
    cached = drive(args.scans)
    rng = np.random.default_rng(0)
    results: dict[str, float] = {}
    root = Path(tempfile.mkdtemp(prefix="bench-threads-"))
    try:
        # insert time without readers (also fills the map for the query-only runs)
        with RollingOccupancyMap(make_params(root / "alone")) as rm:
            times = insert_all(rm, cached)
            results["insert median ms, no reader"] = 1e3 * statistics.median(times)
            results["insert p99 ms, no reader"] = 1e3 * p99(times)
            centre = cached[-1][1]
            batches = {
                1: centre + rng.uniform(-10, 10, (1, 3)),
                1000: centre + rng.uniform(-10, 10, (1000, 3)),
            }
            for size, batch in batches.items():
                with Readers(rm, batch, 1) as readers:
                    time.sleep(args.seconds)
                results[f"queries/s alone, {size}-point batch"] = readers.rate
        for n in args.readers:
            with RollingOccupancyMap(make_params(root / f"readers{n}")) as rm:
                batch = cached[0][1] + rng.uniform(-10, 10, (1000, 3))
                with Readers(rm, batch, n) as readers:
                    times = insert_all(rm, cached)
                results[f"insert median ms, {n} readers"] = 1e3 * statistics.median(times)
                results[f"insert p99 ms, {n} readers"] = 1e3 * p99(times)
                results[f"queries/s during inserts, {n} readers, 1000-point batch"] = readers.rate
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"machine: {json.dumps(machine_info())}")
    print(f"config: {args.scans} scans of 16x512 lidar, 0.1 m voxels, 8 m chunks, radius 2")
    print("| measure | value |")
    print("|---|---|")
    for name, value in results.items():
        print(f"| {name} | {value:,.1f} |")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2), encoding="utf-8")


if __name__ == "__main__":
    main()
