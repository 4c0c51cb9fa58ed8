"""How one insert scales with points per scan and voxel size, on one thread and on two.

Usage:
    .venv/bin/python benchmarks/bench_scaling.py              # both sweeps, 3 runs each
    .venv/bin/python benchmarks/bench_scaling.py --runs 5 --sweep points

The scene is ``sim.street_world(seed=0)`` seen from ``sim.street_path(...)[100]`` at 1.8 m
height with a spinning LiDAR of 64 rows and a growing number of columns, 30 m range (the
street scan of ``bench_insert_scan.py`` at 1024 columns). Each case inserts the cloud into
a fresh ``OccupancyMap`` (**cold**) and once more into the same map (**warm**), with numba
limited to one thread (serial) and then two (the default here). Times are medians over the
runs, ms. ``ray voxels`` is the number of voxels the rays visit (the work of the ray walk),
``blocks`` the 8^3 blocks allocated (the memory a cold insert faults in).

Sweeps: points per scan 10k to 1M at 5 cm; voxel size 0.2 m to 0.02 m at 64x1024 beams.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import time

import numba
import numpy as np
from _common import machine_info

from rolling_bonxai import OccupancyMap, sim, warmup

RANGE_M = 30.0


def street_cloud(cols: int) -> tuple[np.ndarray, np.ndarray]:
    world = sim.street_world(seed=0)
    pose = sim.street_path(world, step_m=0.5).world_from_sensor[100]
    points = sim.spinning_lidar(world, pose, rows=64, cols=cols, max_range_m=RANGE_M)
    return points, pose[:3, 3].copy()


def one_case(
    points: np.ndarray, origin: np.ndarray, resolution: float, runs: int
) -> dict[str, float]:
    out: dict[str, float] = {}
    default_threads = numba.get_num_threads()
    for threads in (1, 2):
        numba.set_num_threads(threads)
        cold, warm = [], []
        for _ in range(runs):
            m = OccupancyMap(resolution)
            gc.collect()
            t0 = time.perf_counter()
            m.insert_point_cloud(points, origin, RANGE_M)
            t1 = time.perf_counter()
            m.insert_point_cloud(points, origin, RANGE_M)
            t2 = time.perf_counter()
            cold.append(t1 - t0)
            warm.append(t2 - t1)
            assert m.last_result is not None
            out["ray_voxels"] = m.last_result.ray_voxels
            out["blocks"] = m.grid.block_count
            del m
        out[f"cold_ms_{threads}t"] = 1e3 * statistics.median(cold)
        out[f"warm_ms_{threads}t"] = 1e3 * statistics.median(warm)
    numba.set_num_threads(default_threads)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--sweep", choices=("points", "voxels", "both"), default="both")
    args = parser.parse_args()
    warmup()
    print("machine:", json.dumps(machine_info()), "load", os.getloadavg()[0])
    header = (
        "| {} | ray voxels | blocks | cold 1 thread | cold 2 threads | warm 1 thread "
        "| warm 2 threads | warm ns / ray voxel (2 threads) |\n|---|---|---|---|---|---|---|---|"
    )
    if args.sweep in ("points", "both"):
        print(header.format("points"))
        for cols in (160, 512, 1600, 5120, 16000):
            points, origin = street_cloud(cols)
            r = one_case(points, origin, 0.05, args.runs)
            print(_row(f"{points.shape[0]:,}", r))
    if args.sweep in ("voxels", "both"):
        points, origin = street_cloud(1024)
        print(header.format(f"voxel, m ({points.shape[0]:,} points)"))
        for resolution in (0.2, 0.1, 0.05, 0.035, 0.02):
            r = one_case(points, origin, resolution, args.runs)
            print(_row(f"{resolution:g}", r))
    print("load after:", os.getloadavg()[0])


def _row(label: str, r: dict[str, float]) -> str:
    per_voxel = 1e6 * r["warm_ms_2t"] / max(r["ray_voxels"], 1)
    return (
        f"| {label} | {r['ray_voxels']:,.0f} | {r['blocks']:,.0f} | {r['cold_ms_1t']:.1f} | "
        f"{r['cold_ms_2t']:.1f} | {r['warm_ms_1t']:.1f} | {r['warm_ms_2t']:.1f} | "
        f"{per_voxel:.2f} |"
    )


if __name__ == "__main__":
    main()
