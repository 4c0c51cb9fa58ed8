"""PointCloud2 decode benchmark: decode_xyz (and encode) on 100k-point clouds of common layouts.

Run from the repository root:

    .venv/bin/python benchmarks/bench_pointcloud2.py             # 100k points, 101 runs each
    .venv/bin/python benchmarks/bench_pointcloud2.py --points 1000000 --runs 31

Each row is the median wall time of one call over ``--runs`` calls, after 5 warm-up calls.
The clouds are built with numpy structured arrays; ``bytes`` data, as a bag reader hands it.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import machine_info, median_time

from rolling_bonxai.adapters.pointcloud2 import (
    PointCloud2,
    PointField,
    decode_xyz,
    encode_xyz,
    encode_xyzrgb,
    height_colors,
)
from rolling_bonxai.adapters.tf import TfBuffer, Transform

_CODES = {"f4": 7, "f8": 8, "i2": 3, "u2": 4, "u1": 2}


def _cloud(
    n: int, dtype: np.dtype[Any], *, height: int = 1, row_pad: int = 0, nan_share: float = 0.0
) -> PointCloud2:
    width = n // height
    rec = np.zeros((height, width), dtype=dtype)
    rng = np.random.default_rng(0)
    for name in ("x", "y", "z"):
        values = rng.uniform(-30, 30, size=(height, width))
        if nan_share:
            values[rng.random((height, width)) < nan_share] = np.nan
        rec[name] = values
    rows = [rec[r].tobytes() + bytes(row_pad) for r in range(height)]
    assert dtype.fields is not None
    fields = tuple(
        PointField(name, off, _CODES[sub.str[1:]]) for name, (sub, off, *_) in dtype.fields.items()
    )
    return PointCloud2(
        frame_id="lidar",
        stamp_ns=0,
        height=height,
        width=width,
        fields=fields,
        is_bigendian=dtype["x"].byteorder == ">",
        point_step=dtype.itemsize,
        row_step=width * dtype.itemsize + row_pad,
        data=b"".join(rows),
    )


def _layout(names: list[str], formats: list[str], offsets: list[int], size: int) -> np.dtype[Any]:
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": size})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--runs", type=int, default=101)
    args = parser.parse_args()
    n = args.points
    xyz = ["x", "y", "z"]
    cases: dict[str, PointCloud2] = {
        "xyz f32 packed (step 12)": _cloud(n, _layout(xyz, ["<f4"] * 3, [0, 4, 8], 12)),
        "xyzi f32 (step 16)": _cloud(
            n, _layout([*xyz, "intensity"], ["<f4"] * 4, [0, 4, 8, 12], 16)
        ),
        "xyzi f32 padded (step 32, PCL PointXYZI)": _cloud(
            n, _layout([*xyz, "intensity"], ["<f4"] * 4, [0, 4, 8, 16], 32)
        ),
        "big-endian f64 + padding (step 40)": _cloud(
            n, _layout([*xyz, "intensity"], [">f8"] * 3 + [">f4"], [0, 8, 16, 28], 40)
        ),
        "organized 64 rows, 10% NaN, row padding": _cloud(
            n,
            _layout([*xyz, "intensity", "ring"], ["<f4"] * 4 + ["<u2"], [0, 4, 8, 16, 20], 32),
            height=64,
            row_pad=24,
            nan_share=0.1,
        ),
        "int16 xyz + ring (step 8)": _cloud(
            n, _layout([*xyz, "ring"], ["<i2"] * 3 + ["<u2"], [0, 2, 4, 6], 8)
        ),
    }
    print("machine:", ", ".join(f"{k} {v}" for k, v in machine_info().items()))
    print(f"\n{n} points, median of {args.runs} runs\n")
    print("| layout | decode_xyz → float64 (µs) | decode_xyz → float32 (µs) |")
    print("| --- | ---: | ---: |")

    def timed(fn: Callable[[], Any]) -> float:
        for _ in range(5):
            fn()
        return float(median_time(fn, args.runs)) * 1e6

    for label, cloud in cases.items():
        f64 = timed(lambda c=cloud: decode_xyz(c))  # type: ignore[misc]
        f32 = timed(lambda c=cloud: decode_xyz(c, dtype=np.float32))  # type: ignore[misc]
        print(f"| {label} | {f64:.0f} | {f32:.0f} |")
    pts = decode_xyz(cases["xyz f32 packed (step 12)"])
    rgb = height_colors(pts[:, 2])
    print("\n| encode | µs |\n| --- | ---: |")
    print(f"| encode_xyz | {timed(lambda: encode_xyz(pts, frame_id='m', stamp_ns=0)):.0f} |")
    rgb_us = timed(lambda: encode_xyzrgb(pts, rgb, frame_id="m", stamp_ns=0))
    print(f"| encode_xyzrgb | {rgb_us:.0f} |")
    print(f"| height_colors | {timed(lambda: height_colors(pts[:, 2])):.0f} |")
    _bench_tf(timed)


def _bench_tf(timed: Callable[[Callable[[], Any]], float]) -> None:
    """TF buffer: one 100 Hz dynamic edge between two static ones, as a robot has."""
    s = 1_000_000_000
    buf = TfBuffer(cache_time_s=10.0)
    buf.set_transform("map", "odom", 0, Transform.identity(), static=True)
    for i in range(1000):
        yaw = i / 200
        q = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
        buf.set_transform("odom", "base", i * s // 100, Transform.from_xyz_xyzw([i, 0, 0], q))
    buf.set_transform("base", "lidar", 0, Transform.from_xyz_xyzw([0.1, 0, 1]), static=True)
    stamp = [10 * s]
    same = Transform.identity()

    def append() -> None:
        stamp[0] += s // 100
        buf.set_transform("odom", "base", stamp[0], same)

    print("\n| TF | µs |\n| --- | ---: |")
    lookup = timed(lambda: buf.lookup_transform("map", "lidar", 5 * s + s // 300))
    print(f"| lookup_transform map <- lidar (3 edges, interpolated) | {lookup:.1f} |")
    print(f"| set_transform (append + prune) | {timed(append):.1f} |")


if __name__ == "__main__":
    main()
