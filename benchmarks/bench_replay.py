"""Bag replay against the same inserts through the API, on the real HKU Livox scans.

Usage:
    .venv/bin/python benchmarks/make_hku_bag.py /tmp/hku_bag        # once: the bag (mcap)
    .venv/bin/python benchmarks/bench_replay.py /tmp/hku_bag [--runs 3] [--scans N]

Both sides use the same parameters (5 cm voxels and the original's default window unless
``--set`` says otherwise) with disk I/O into a fresh temporary store, in deterministic mode.

- *replay*: ``rolling_bonxai.replay.run_replay`` on the bag: reading, deserializing,
  PointCloud2 decoding, TF lookups, the server core and the map.
- *API*: the same clouds, decoded and transformed beforehand (not timed), inserted with
  ``RollingOccupancyMap.insert_point_cloud``; only the inserts and the final close are timed.

The ratio replay / API is what decoding, TF and dispatch add (target <= 1.15), as wall time
and as process CPU time (workers included; steadier when other jobs share the machine).
Medians of ``--runs`` runs, alternating the two sides; the machine is noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import machine_info

from rolling_bonxai.adapters.bag import BagSource
from rolling_bonxai.adapters.bag_replay import BagCloudSource
from rolling_bonxai.adapters.tf import TfBuffer
from rolling_bonxai.config import RollingParams
from rolling_bonxai.grid import warmup
from rolling_bonxai.pipeline.source import Frame, TfItem
from rolling_bonxai.replay import ReplayConfig, run_replay
from rolling_bonxai.rolling_map import RollingOccupancyMap


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="the bag written by make_hku_bag.py")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--scans", type=int, default=None, help="first N clouds only")
    parser.add_argument("--resolution", type=float, default=0.05)
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    return parser.parse_args()


def prepared_inserts(bag: Path, scans: int | None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(map-frame points, origin) per cloud, exactly as the server core computes them."""
    tf = TfBuffer()
    inserts = []
    with BagSource([bag], cloud_topic=None) as source:
        for item in BagCloudSource(source, max_clouds=scans):
            if isinstance(item, TfItem):
                tf.ingest_tf_message(item.message, static=item.static)
            elif isinstance(item, Frame):
                pose = tf.lookup_transform("map", item.frame_id, item.stamp_ns).as_matrix()
                points = np.asarray(item.points, dtype=np.float64) @ pose[:3, :3].T + pose[:3, 3]
                inserts.append((points, pose[:3, 3].copy()))
    return inserts


def time_replay(bag: Path, params: RollingParams, scans: int | None) -> tuple[float, float, int]:
    """(wall s, process CPU s, clouds mapped) of a whole replay."""
    started, cpu = time.perf_counter(), time.process_time()
    result = run_replay(ReplayConfig([bag], params, max_scans=scans))
    return time.perf_counter() - started, time.process_time() - cpu, result.summary.scans


def time_api(
    inserts: list[tuple[np.ndarray, np.ndarray]], params: RollingParams
) -> tuple[float, float]:
    """(wall s, process CPU s) of the same inserts through the API."""
    started, cpu = time.perf_counter(), time.process_time()
    with RollingOccupancyMap(params, deterministic=True) as rm:
        for points, origin in inserts:
            rm.insert_point_cloud(points, origin)
    return time.perf_counter() - started, time.process_time() - cpu


def main() -> int:
    args = parse_args()
    warmup()
    inserts = prepared_inserts(args.bag, args.scans)
    n_points = sum(p.shape[0] for p, _ in inserts)
    replay_s: list[float] = []
    api_s: list[float] = []
    replay_cpu: list[float] = []
    api_cpu: list[float] = []
    for run in range(args.runs):
        for side in ("replay", "api") if run % 2 == 0 else ("api", "replay"):
            root = Path(tempfile.mkdtemp(prefix=f"bench_replay_{side}_"))
            params = RollingParams().with_overrides(
                **{
                    "occupancy.resolution": args.resolution,
                    "frame_id": "map",
                    "rolling.asyncio.enable_io": True,
                    "rolling.storage.full_save_folder_path": str(root / "chunks"),
                }
            )
            try:
                if side == "replay":
                    seconds, cpu, mapped = time_replay(args.bag, params, args.scans)
                    assert mapped == len(inserts), (mapped, len(inserts))
                    replay_s.append(seconds)
                    replay_cpu.append(cpu)
                else:
                    seconds, cpu = time_api(inserts, params)
                    api_s.append(seconds)
                    api_cpu.append(cpu)
            finally:
                shutil.rmtree(root, ignore_errors=True)
            walls, cpus = (replay_s, replay_cpu) if side == "replay" else (api_s, api_cpu)
            print(f"run {run} {side}: {walls[-1]:.2f} s wall, {cpus[-1]:.2f} s CPU")
    replay_med = statistics.median(replay_s)
    api_med = statistics.median(api_s)
    result = {
        "machine": machine_info(),
        "clouds": len(inserts),
        "points": n_points,
        "resolution_m": args.resolution,
        "replay_s": replay_s,
        "api_s": api_s,
        "replay_cpu_s": replay_cpu,
        "api_cpu_s": api_cpu,
        "replay_clouds_per_s": len(inserts) / replay_med,
        "replay_over_api": replay_med / api_med,
        "replay_over_api_cpu": statistics.median(replay_cpu) / statistics.median(api_cpu),
        "load_average": os.getloadavg(),
    }
    print(
        f"{len(inserts)} clouds, {n_points:,} points at {args.resolution:g} m: replay "
        f"{replay_med:.2f} s ({len(inserts) / replay_med:.1f} clouds/s), API {api_med:.2f} s, "
        f"replay / API = {replay_med / api_med:.3f} wall, "
        f"{result['replay_over_api_cpu']:.3f} CPU (medians of {args.runs}; "
        f"load average {os.getloadavg()[0]:.1f})"
    )
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
