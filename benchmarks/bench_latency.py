"""Per-scan latency of the rolling map on real data and a synthetic drive, against the single map.

Usage:
    .venv/bin/python benchmarks/bench_latency.py                    # real data, 3 runs
    .venv/bin/python benchmarks/bench_latency.py --workload drive   # synthetic 32x512 drive
    .venv/bin/python benchmarks/bench_latency.py --runs 1 --max-scans 150
    .venv/bin/python benchmarks/bench_latency.py --rate-hz 10      # paced like a 10 Hz sensor

Workloads:

- **real** (default): the 457 Livox Avia keyframes of ``hku_avia_main_building`` (read
  with ``ScanDataset``, world frame, origin = pose translation) at 5 cm voxels, 4 m chunks,
  neighbourhood radius 4, 15 m range, disk on.
- **drive**: ``sim.city_world`` driven along ``sim.city_path`` with a 32x512 spinning LiDAR
  at 0.1 m voxels, 8 m range, 5 m chunks, radius 2, a scan every 2 m.

Each run inserts every scan into a plain ``OccupancyMap`` and into a
``RollingOccupancyMap``. Flat out (the default), scan by scan: which map goes first
alternates every scan, so both see the same machine load, and the rolling map's
idle-maintenance thread is off (a stream sent flat out has no idle time; the thread would
work while the single map inserts). Paced like a sensor (``--rate-hz``), each map takes its
turn at that pace, half a period apart, each on an idle machine as it would live, with
the idle thread on. Per-scan times are wall times of ``insert_point_cloud``. Reported:
the median, p95, p99 and worst rolling scan and their ratios to the median, the p95 of
scans that crossed a chunk border (transitions) against the p95 of the others, and
rolling / single total time. Figures are medians over the runs; the 1-minute load average
is printed with each run (the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from _common import AVIA_DIR, machine_info, window_params

from rolling_bonxai import OccupancyMap, RollingOccupancyMap, RollingParams, sim, warmup
from rolling_bonxai.adapters import ScanDataset
from rolling_bonxai.rolling_map import occupancy_options

Scans = list[tuple[np.ndarray, np.ndarray]]


def real_scans(max_scans: int | None) -> Scans:
    dataset = ScanDataset(AVIA_DIR)
    count = len(dataset) if max_scans is None else min(max_scans, len(dataset))
    return [(dataset[i].points, dataset[i].world_from_body[:3, 3].copy()) for i in range(count)]


def drive_scans(args: argparse.Namespace) -> Scans:
    world = sim.city_world(seed=0)
    path = sim.city_path(world, args.distance, step_m=args.step)
    out: Scans = []
    for pose in path.world_from_sensor[: args.max_scans]:
        points = sim.spinning_lidar(world, pose, rows=32, cols=512, max_range_m=args.max_range)
        out.append((points, pose[:3, 3].copy()))
    return out


def make_params(root: Path, args: argparse.Namespace) -> RollingParams:
    limit_mib = getattr(args, "save_backlog_limit_mib", None)
    if limit_mib is None:
        return window_params(root, args)
    return window_params(root, args, **{"rolling.asyncio.save_backlog_limit_mib": limit_mib})


def run_side_by_side(
    scans: Scans, args: argparse.Namespace, params: RollingParams, rolling_first: bool
) -> tuple[list[float], list[float], list[bool], list[float], list[float], dict[str, float]]:
    """Insert every scan into both maps, taking turns, so both see the same load.

    Flat out, one insert follows the other at once. A stream sent flat out leaves no idle
    time between scans, so the rolling map's idle-maintenance thread is off there (it would
    otherwise work while the single map inserts). With ``args.rate_hz`` the first insert of
    scan ``i`` starts at ``i / rate_hz`` s and the second half a period later (at once if
    the last one overran), so each starts on a machine left idle, as it would live, and the
    rolling map's background work runs in its own gap. Which map goes first alternates.
    """
    paced = args.rate_hz > 0
    if not paced:
        params = params.with_overrides(**{"rolling.asyncio.idle_maintenance": False})
    single = OccupancyMap(args.resolution, occupancy_options(params))
    single_times, times, moved, integrate, maintenance = [], [], [], [], []
    rolling_grid_bytes = [0]  # the peak, read between scans (outside the timed calls)

    def insert_single(points: np.ndarray, origin: np.ndarray) -> None:
        t0 = time.perf_counter()
        single.insert_point_cloud(points, origin, args.max_range)
        single_times.append(time.perf_counter() - t0)

    def insert_rolling(
        rolling: RollingOccupancyMap, points: np.ndarray, origin: np.ndarray
    ) -> None:
        t0 = time.perf_counter()
        stats = rolling.insert_point_cloud(points, origin)
        times.append(time.perf_counter() - t0)
        moved.append(stats.transition)
        integrate.append(stats.integrate_s)
        maintenance.append(stats.maintenance_s)
        grid_bytes = rolling.stats().occupancy.grid_memory_bytes
        rolling_grid_bytes[0] = max(rolling_grid_bytes[0], grid_bytes)

    def pace(start: float, index: int) -> None:  # sleep until scan ``index``'s time
        time.sleep(max(0.0, start + index / args.rate_hz - time.perf_counter()))

    with RollingOccupancyMap(params) as rolling:
        start = time.perf_counter()
        for index, (points, origin) in enumerate(scans):
            if paced:
                pace(start, index)
            if rolling_first:
                insert_rolling(rolling, points, origin)
            else:
                insert_single(points, origin)
            if paced:  # the second insert of the period starts half a period later
                pace(start + 0.5 / args.rate_hz, index)
            if rolling_first:
                insert_single(points, origin)
            else:
                insert_rolling(rolling, points, origin)
            rolling_first = not rolling_first
        stats = rolling.stats()
    io = stats.io
    counts = {
        "saves_written": float(io.saves_completed) if io else 0.0,
        "save_backlog_peak_mib": io.peak_save_backlog_bytes / 2**20 if io else 0.0,
        "urgent_saves": float(io.urgent_saves) if io else 0.0,
        "save_waits": float(io.save_waits) if io else 0.0,
        "idle_chunks": float(stats.idle_chunks_evicted + stats.idle_chunks_merged),
        "rolling_grid_peak_mib": rolling_grid_bytes[0] / 2**20,
        "single_grid_mib": single.memory_usage_bytes / 2**20,
    }
    return single_times, times, moved, integrate, maintenance, counts


def summarize(
    single: list[float],
    rolling: list[float],
    moved: list[bool],
    integrate: list[float],
    maintenance: list[float],
    counts: dict[str, float],
) -> dict[str, float]:
    ms = 1e3 * np.asarray(rolling)
    median = float(np.median(ms))
    border = ms[np.asarray(moved)]
    other = ms[~np.asarray(moved)]
    p95_border = float(np.percentile(border, 95)) if border.size else float("nan")
    p95_other = float(np.percentile(other, 95)) if other.size else float("nan")
    return {
        "single_total_s": float(sum(single)),
        "rolling_total_s": float(sum(rolling)),
        "rolling_over_single": float(sum(rolling) / sum(single)),
        "single_median_ms": float(1e3 * statistics.median(single)),
        "single_p99_over_median": float(np.percentile(single, 99) / statistics.median(single)),
        "single_worst_over_median": float(max(single) / statistics.median(single)),
        "median_ms": median,
        "p95_ms": float(np.percentile(ms, 95)),
        "p99_ms": float(np.percentile(ms, 99)),
        "worst_ms": float(ms.max()),
        "p99_over_median": float(np.percentile(ms, 99)) / median,
        "worst_over_median": float(ms.max()) / median,
        "worst_scan": int(ms.argmax()),
        "transitions": int(border.size),
        "p95_border_over_p95_other": p95_border / p95_other,
        "median_border_over_median_other": float(np.median(border)) / float(np.median(other))
        if border.size and other.size
        else float("nan"),
        "integrate_total_s": float(sum(integrate)),
        "maintenance_total_s": float(sum(maintenance)),
    } | counts


def iterate_runs(scans: Scans, args: argparse.Namespace) -> Iterator[dict[str, float]]:
    for run in range(args.runs):
        root = Path(tempfile.mkdtemp(prefix="bench-latency-"))
        params = make_params(root, args)
        load = os.getloadavg()[0]
        figures = run_side_by_side(scans, args, params, rolling_first=run % 2 == 1)
        shutil.rmtree(root)
        yield summarize(*figures) | {"load_1min": load}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--workload", choices=("real", "drive"), default="real")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--max-scans", type=int, default=None, help="first N scans only")
    parser.add_argument("--resolution", type=float, help="voxel size, m")
    parser.add_argument("--chunk-size", type=float, help="chunk edge, m")
    parser.add_argument("--radius", type=int, help="neighbourhood radius, chunks")
    parser.add_argument("--max-range", type=float, help="sensor range, m")
    parser.add_argument("--distance", type=float, default=2000.0, help="drive length, m")
    parser.add_argument("--step", type=float, default=2.0, help="metres between drive scans")
    parser.add_argument(
        "--rate-hz", type=float, default=0.0, help="pace the scans at this rate (0: flat out)"
    )
    parser.add_argument(
        "--save-backlog-limit-mib",
        type=int,
        help="MiB of chunks waiting for the disk past which mapping waits (default: the map's)",
    )
    parser.add_argument("--json", type=Path, help="write every run's figures here")
    args = parser.parse_args()
    defaults = {"real": (0.05, 4.0, 4, 15.0), "drive": (0.1, 5.0, 2, 8.0)}[args.workload]
    for name, value in zip(
        ("resolution", "chunk_size", "radius", "max_range"), defaults, strict=True
    ):
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.workload == "drive" and args.max_scans is None:
        args.max_scans = 150
    warmup()
    if args.workload == "drive":
        sim.warmup()
    scans = real_scans(args.max_scans) if args.workload == "real" else drive_scans(args)
    print("machine:", json.dumps(machine_info()))
    print(
        f"config: {args.workload}, {len(scans)} scans, {args.resolution:g} m voxels, "
        f"{args.chunk_size:g} m chunks, radius {args.radius}, {args.max_range:g} m range, disk on, "
        + (f"paced at {args.rate_hz:g} Hz" if args.rate_hz > 0 else "flat out")
    )
    runs = []
    for figures in iterate_runs(scans, args):
        runs.append(figures)
        print("run:", json.dumps({k: round(v, 3) for k, v in figures.items()}))
    keys = runs[0].keys()
    med = {k: statistics.median(r[k] for r in runs) for k in keys}
    print(f"\nmedians over {len(runs)} runs (load average {med['load_1min']:.2f}):")
    print("| measure | value | target |\n|---|---|---|")
    print(f"| single map median scan | {med['single_median_ms']:.1f} ms | |")
    print(f"| rolling median / p95 / p99 / worst scan | {med['median_ms']:.1f} / "
          f"{med['p95_ms']:.1f} / {med['p99_ms']:.1f} / {med['worst_ms']:.1f} ms | |")  # fmt: skip
    print(
        f"| p99 / median (single map) | {med['p99_over_median']:.2f} "
        f"({med['single_p99_over_median']:.2f}) | <= 2 |"
    )
    print(
        f"| worst / median (single map) | {med['worst_over_median']:.2f} "
        f"({med['single_worst_over_median']:.2f}) | <= 3 |"
    )
    print(f"| border-crossing p95 / other p95 | {med['p95_border_over_p95_other']:.2f} | <= 1.2 |")
    print(f"| rolling / single total time | {med['rolling_over_single']:.2f} | <= 1.1 |")
    print(f"| rolling integrate / maintenance total | {med['integrate_total_s']:.2f} / "
          f"{med['maintenance_total_s']:.2f} s | |")  # fmt: skip
    print(f"| chunks saved, save backlog peak, urgent saves, saves that waited | "
          f"{med['saves_written']:.0f}, {med['save_backlog_peak_mib']:.1f} MiB, "
          f"{med['urgent_saves']:.0f}, {med['save_waits']:.0f} | |")  # fmt: skip
    print(f"| chunks the idle thread took out or merged | {med['idle_chunks']:.0f} | |")
    print(f"| grid memory: rolling peak / single at the end | {med['rolling_grid_peak_mib']:.0f} / "
          f"{med['single_grid_mib']:.0f} MiB | |")  # fmt: skip
    if args.json:
        args.json.write_text(
            json.dumps({"args": vars(args) | {"json": str(args.json)}, "runs": runs})
        )


if __name__ == "__main__":
    main()
