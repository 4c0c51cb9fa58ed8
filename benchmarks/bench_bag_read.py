"""What reading a bag costs next to mapping it: BagSource time / API insert time.

Usage:
    .venv/bin/python benchmarks/make_hku_bag.py           # once: /tmp/hku_avia_main_building_bag
    .venv/bin/python benchmarks/bench_bag_read.py [BAG] [--scans N] [--resolution 0.05]

Two timings over the same HKU Livox Avia scans:

1. **read**: ``BagSource.messages()`` over the bag (open, merge, deserialize every ``/tf``,
   ``/tf_static`` and cloud message) plus a numpy view of each cloud's x, y, z; best of 3.
   PointCloud2 decoding and TF lookups proper belong to ``adapters.pointcloud2`` /
   ``adapters.tf`` and are measured by their own benchmarks.
2. **insert**: the same scans, already in the world frame (``ScanDataset``), inserted through
   ``RollingOccupancyMap.insert_point_cloud`` at ``--resolution`` with disk I/O off, after a
   warm-up; one run.

The ratio read / insert is the share of the replay budget (the issue's target: replay ÷ API
≤ 1.15) that the bag side takes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import AVIA_DIR, machine_info

from rolling_bonxai.adapters.bag import BagSource
from rolling_bonxai.adapters.pcd import ScanDataset

XYZ = np.dtype({"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8]})


def time_read(bag: Path, scans: int) -> tuple[float, int]:
    """Seconds to read ``scans`` clouds and every TF before them; best of 3."""
    best = float("inf")
    points = 0
    for _ in range(3):
        began = time.perf_counter()
        clouds = points = 0
        with BagSource([bag], None) as source:
            for msg in source.messages():
                if msg.topic != source.cloud_topic:
                    continue
                m = msg.message
                view = np.ndarray(
                    (m.width * m.height,), dtype=XYZ, buffer=m.data, strides=(m.point_step,)
                )
                points += view.shape[0]
                clouds += 1
                if clouds == scans:
                    break
        best = min(best, time.perf_counter() - began)
    return best, points


def time_insert(scans: int, resolution: float) -> float:
    """Seconds to insert ``scans`` world-frame scans through the API (after a warm-up)."""
    from rolling_bonxai.config import RollingParams
    from rolling_bonxai.grid import warmup
    from rolling_bonxai.rolling_map import RollingOccupancyMap

    dataset = ScanDataset(AVIA_DIR)
    loaded = [dataset[i] for i in range(scans)]
    params = RollingParams().with_overrides(
        **{"occupancy.resolution": resolution, "rolling.asyncio.enable_io": False}
    )
    warmup()
    with RollingOccupancyMap(params) as rm:
        began = time.perf_counter()
        for scan in loaded:
            rm.insert_point_cloud(scan.points, scan.origin)
        return time.perf_counter() - began


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "bag", nargs="?", type=Path, default=Path("/tmp/hku_avia_main_building_bag")
    )
    parser.add_argument("--scans", type=int, default=457)
    parser.add_argument("--resolution", type=float, default=0.05)
    args = parser.parse_args()
    if not args.bag.exists():
        raise SystemExit(f"{args.bag}: no bag; run benchmarks/make_hku_bag.py first")
    read_s, points = time_read(args.bag, args.scans)
    insert_s = time_insert(args.scans, args.resolution)
    print(
        json.dumps(
            {
                "machine": machine_info(),
                "scans": args.scans,
                "points": points,
                "resolution_m": args.resolution,
                "read_s": round(read_s, 4),
                "read_clouds_per_s": round(args.scans / read_s, 1),
                "insert_s": round(insert_s, 3),
                "insert_clouds_per_s": round(args.scans / insert_s, 1),
                "read_over_insert": round(read_s / insert_s, 4),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
