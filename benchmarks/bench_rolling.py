"""Rolling map against the single map, memory over distance, latency around transitions.

Usage:
    .venv/bin/python benchmarks/bench_rolling.py                 # 2 km, 16x1024 lidar, 10 Hz
    .venv/bin/python benchmarks/bench_rolling.py --distance 600 --rows 16 --cols 512 --quick

Three measurements on one synthetic city drive (`sim.city_world`, `sim.city_path`):

1. **Speed ratio**: the first ``--ratio-scans`` scans inserted into a plain `OccupancyMap`
   and into a `RollingOccupancyMap` (disk on), alternating runs; medians of per-scan insert
   times. ratio = single / rolling (>= 0.8 is the target).
2. **Memory**: process RSS (``/proc/self/statm``) and the map's own memory after every scan of
   the full drive; flatness = max RSS after 2 km / RSS at 200 m (target <= 1.1).
3. **Latency**: per-scan wall time of ``insert_point_cloud`` (includes loads merged, window
   updates and eviction work); worst scan on a transition / median scan (target <= 1.2).
Chunk save and load throughput come from the I/O workers' own timers (MB/s).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import machine_info, window_params

from rolling_bonxai import OccupancyMap, RollingOccupancyMap, RollingParams, sim, warmup
from rolling_bonxai.rolling_map import occupancy_options

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    with Path("/proc/self/statm").open() as stream:
        return int(stream.read().split()[1]) * PAGE


def make_params(root: Path, args: argparse.Namespace) -> RollingParams:
    return window_params(root, args)


def scans(args: argparse.Namespace, count: int | None = None):  # type: ignore[no-untyped-def]
    world = sim.city_world(seed=0)
    path = sim.city_path(world, args.distance, step_m=args.step)
    poses = path.world_from_sensor if count is None else path.world_from_sensor[:count]
    for i, pose in enumerate(poses):
        points = sim.spinning_lidar(
            world, pose, rows=args.rows, cols=args.cols, max_range_m=args.max_range
        )
        yield float(path.distance_m[i]), points, pose[:3, 3].copy()


def speed_ratio(args: argparse.Namespace) -> dict[str, float]:
    cached = list(scans(args, args.ratio_scans))
    single_times: list[float] = []
    rolling_times: list[float] = []
    for _ in range(args.runs):
        root = Path(tempfile.mkdtemp(prefix="bench-rolling-"))
        params = make_params(root, args)
        single = OccupancyMap(args.resolution, occupancy_options(params))
        for _, points, origin in cached:
            t0 = time.perf_counter()
            single.insert_point_cloud(points, origin, args.max_range)
            single_times.append(time.perf_counter() - t0)
        del single
        with RollingOccupancyMap(params) as rolling:
            for _, points, origin in cached:
                t0 = time.perf_counter()
                rolling.insert_point_cloud(points, origin)
                rolling_times.append(time.perf_counter() - t0)
        shutil.rmtree(root)
    single_ms = 1e3 * statistics.median(single_times)
    rolling_ms = 1e3 * statistics.median(rolling_times)
    return {"single_ms": single_ms, "rolling_ms": rolling_ms, "ratio": single_ms / rolling_ms}


def long_drive(args: argparse.Namespace) -> dict[str, object]:
    root = Path(tempfile.mkdtemp(prefix="bench-rolling-"))
    rows: list[dict[str, float]] = []
    period_s = 1.0 / args.rate_hz if args.rate_hz > 0 else 0.0
    with RollingOccupancyMap(make_params(root, args)) as rolling:
        next_scan = time.perf_counter()
        for distance, points, origin in scans(args):
            if period_s:  # the sensor's pace: a real robot gets a scan every period
                time.sleep(max(0.0, next_scan - time.perf_counter()))
                next_scan = max(next_scan + period_s, time.perf_counter() - period_s)
            stats = rolling.insert_point_cloud(points, origin)
            rows.append(
                {
                    "distance_m": distance,
                    "ms": 1e3 * stats.duration_s,
                    "integrate_ms": 1e3 * stats.integrate_s,
                    "maintenance_ms": 1e3 * stats.maintenance_s,
                    "transition": float(stats.transition),
                    "rss_mb": rss_bytes() / 2**20,
                    "map_mb": rolling.stats().occupancy.total_memory_bytes / 2**20,
                    "loaded": float(stats.chunks_loaded),
                    "pending_saves": float(rolling.stats().pending_saves),
                    "evicting": float(rolling.stats().evicting_chunks),
                }
            )
        io = rolling.stats().io
    shutil.rmtree(root)
    assert io is not None
    times = [r["ms"] for r in rows]
    transition_times = [r["ms"] for r in rows if r["transition"]]
    at_200 = next(r["rss_mb"] for r in rows if r["distance_m"] >= min(200.0, args.distance / 2))
    after = [r["rss_mb"] for r in rows if r["distance_m"] >= min(200.0, args.distance / 2)]
    return {
        "scans": len(rows),
        "median_ms": statistics.median(times),
        "median_non_transition_ms": statistics.median(
            [r["ms"] for r in rows if not r["transition"]]
        ),
        "p99_ms": float(np.percentile(times, 99)),
        "worst_transition_ms": max(transition_times),
        "worst_over_median": max(transition_times) / statistics.median(times),
        "transitions": len(transition_times),
        "rss_at_200m_mb": at_200,
        "rss_max_after_200m_mb": max(after),
        "rss_flatness": max(after) / at_200,
        "map_mb_max": max(r["map_mb"] for r in rows),
        "save_mb_s": io.bytes_written / 2**20 / max(io.save_seconds, 1e-9),
        "load_mb_s": io.bytes_read / 2**20 / max(io.load_seconds, 1e-9),
        "saved_mb": io.bytes_written / 2**20,
        "loaded_mb": io.bytes_read / 2**20,
        "chunks_saved": io.saves_completed,
        "chunks_loaded": io.loads_completed,
        "trace": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--distance", type=float, default=2000.0, help="drive length, m")
    parser.add_argument("--step", type=float, default=0.5, help="metres between scans")
    parser.add_argument(
        "--rate-hz", type=float, default=10.0, help="sensor rate of the long drive (0: flat out)"
    )
    parser.add_argument("--rows", type=int, default=16)
    parser.add_argument("--cols", type=int, default=1024)
    parser.add_argument("--resolution", type=float, default=0.1, help="voxel size, m")
    parser.add_argument("--chunk-size", type=float, default=8.0, help="chunk edge, m")
    parser.add_argument("--radius", type=int, default=2, help="neighbourhood radius, chunks")
    parser.add_argument("--max-range", type=float, default=30.0, help="sensor range, m")
    parser.add_argument("--ratio-scans", type=int, default=60)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="1 ratio run")
    parser.add_argument("--json", type=Path, help="write all figures (and the trace) here")
    args = parser.parse_args()
    if args.quick:
        args.runs = 1
    warmup()
    sim.warmup()
    ratio = speed_ratio(args)
    drive = long_drive(args)
    print("machine:", json.dumps(machine_info()))
    print(
        f"config: {args.rows}x{args.cols} lidar, {args.max_range:g} m range, "
        f"{args.resolution:g} m voxels, {args.chunk_size:g} m chunks, radius {args.radius}, "
        f"{args.distance:g} m drive, a scan every {args.step:g} m at {args.rate_hz:g} Hz"
    )
    print("| measure | value | target |\n|---|---|---|")
    print(f"| single map median insert | {ratio['single_ms']:.1f} ms | |")
    print(f"| rolling map median insert (same scans) | {ratio['rolling_ms']:.1f} ms | |")
    print(f"| speed ratio single/rolling | {ratio['ratio']:.2f} | >= 0.8 |")
    print(f"| scans in the drive | {drive['scans']} ({drive['transitions']} transitions) | |")
    print(f"| median / p99 scan | {drive['median_ms']:.1f} / {drive['p99_ms']:.1f} ms | |")
    print(f"| worst transition scan | {drive['worst_transition_ms']:.1f} ms | |")
    print(f"| worst transition / median | {drive['worst_over_median']:.2f} | <= 1.2 |")
    rss = f"{drive['rss_at_200m_mb']:.0f} / {drive['rss_max_after_200m_mb']:.0f} MiB"
    print(f"| RSS at 200 m / max after | {rss} | |")
    print(f"| RSS flatness | {drive['rss_flatness']:.2f} | <= 1.1 |")
    print(f"| map memory (max) | {drive['map_mb_max']:.0f} MiB | |")
    saved = f"{drive['saved_mb']:.0f} MiB, {drive['chunks_saved']} chunks"
    loaded = f"{drive['loaded_mb']:.0f} MiB, {drive['chunks_loaded']} chunks"
    print(f"| chunk save throughput | {drive['save_mb_s']:.0f} MB/s ({saved}) | |")
    print(f"| chunk load throughput | {drive['load_mb_s']:.0f} MB/s ({loaded}) | |")
    if args.json:
        args.json.write_text(
            json.dumps(
                {"args": vars(args) | {"json": str(args.json)}, "ratio": ratio, "drive": drive},
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
