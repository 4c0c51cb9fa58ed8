"""What the live view costs the mapping loop, at the default rates.

Usage:
    .venv/bin/python benchmarks/bench_viz.py                   # 300 scans, 16x1024 lidar
    .venv/bin/python benchmarks/bench_viz.py --scans 200 --cols 512 --quick

The first ``--scans`` scans of a synthetic city drive (`sim.city_world`, `sim.city_path`, one
scan per metre, stamped at 10 Hz) are mapped twice by a `ServerCore` (disk on, the library's
default parameters apart from the options below):

1. **mapping only**;
2. **mapping + LiveView**: after every scan `LiveView.update(core, stamp)` with the default
   `ViewRates` (map 1 Hz and pose 10 Hz on the scans' clock, the whole view within 4 % of the
   mapping time), serving on 127.0.0.1 (any free port) to a headless WebSocket client in
   another process that subscribes to every channel and reads everything, and recording the
   same channels to MCAP.

Reported: the time spent inside `update` as a share of the time spent mapping (target < 5 %):
`LiveView.stats.seconds` against `ServerCounters.insert_s`, both wall time on the mapping
thread. Also the extra CPU time of the whole process with the view (its SDK threads included:
WebSocket sending, MCAP compression) over the run without it (`time.process_time`),
the cost of one point cloud against its size, and the median insert time of both runs (the
SDK's own threads share the two cores).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from _common import machine_info

from rolling_bonxai import RollingParams, sim, warmup
from rolling_bonxai.export import LiveView
from rolling_bonxai.pipeline import Frame, ServerCore

STEP_NS = 100_000_000  # scans stamped at 10 Hz


def make_params(root: Path, args: argparse.Namespace) -> RollingParams:
    return RollingParams().with_overrides(
        **{
            "occupancy.resolution": args.resolution,
            "rolling.coordinate_system.chunk_size": args.chunk_size,
            "rolling.asyncio.enable_io": True,
            "rolling.storage.full_save_folder_path": str(root),
            "sensor_model.max_range": args.max_range,
        }
    )


def frames(args: argparse.Namespace) -> list[Frame]:
    world = sim.city_world(seed=0)
    path = sim.city_path(world, args.distance, step_m=1.0)
    out = []
    for i, pose in enumerate(path.world_from_sensor[: args.scans]):
        points = sim.spinning_lidar(
            world, pose, rows=args.rows, cols=args.cols, max_range_m=args.max_range
        )
        sensor_points = ((points - pose[:3, 3]) @ pose[:3, :3]).astype(np.float32)
        out.append(Frame(sensor_points, "lidar", i * STEP_NS, map_from_cloud=pose, index=i))
    return out


def make_core(params: RollingParams) -> ServerCore:
    try:
        return ServerCore(params)
    except ImportError:  # before the TF adapter lands: frames carry their pose anyway
        return ServerCore(params, tf=object())  # type: ignore[arg-type]


async def _view(url: str, channels: int) -> None:
    """Headless Foxglove client: subscribe to every channel, read all until the server stops."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    messages = size = 0
    async with connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:  # type: ignore[list-item]
        advertised: dict[int, Any] = {}
        while len(advertised) < channels:
            doc = json.loads(await ws.recv())
            if doc["op"] == "advertise":
                advertised.update({c["id"]: c for c in doc["channels"]})
        subs = [{"id": i, "channelId": c} for i, c in enumerate(advertised, start=1)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        print("subscribed", flush=True)
        try:
            while True:
                data = await ws.recv()
                if isinstance(data, bytes):
                    messages += 1
                    size += len(data)
        except ConnectionClosed:
            pass
    print(json.dumps({"messages": messages, "bytes": size}), flush=True)


class Viewer:
    """The headless client in its own process, as a real viewer would be."""

    def __init__(self, url: str, channels: int) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, __file__, "--viewer", url, "--channels", str(channels)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self._proc.stdout is not None
        if self._proc.stdout.readline().strip() != "subscribed":
            raise RuntimeError("the viewer did not subscribe")

    def result(self) -> dict[str, int]:
        """Counts after the server stopped."""
        out, _ = self._proc.communicate(timeout=60)
        doc: dict[str, int] = json.loads(out.strip().splitlines()[-1])
        return doc


def run(args: argparse.Namespace, scans: list[Frame], with_view: bool) -> dict[str, Any]:
    from rolling_bonxai.export.foxglove import VIEW_TOPICS

    root = Path(tempfile.mkdtemp(prefix="bench-viz-"))
    mcap = root / "view.mcap"
    insert_ms: list[float] = []
    map_cpu_s = view_cpu_s = 0.0
    result: dict[str, Any] = {}
    with make_core(make_params(root / "chunks", args)) as core:
        view = LiveView(server="127.0.0.1:0", mcap_path=mcap) if with_view else None
        viewer = Viewer(view.url or "", len(VIEW_TOPICS)) if view is not None else None
        started = time.perf_counter()
        cpu_started = time.process_time()
        for frame in scans:
            t0, c0 = time.perf_counter(), time.thread_time()
            core.on_frame(frame)
            c1 = time.thread_time()
            insert_ms.append(1e3 * (time.perf_counter() - t0))
            map_cpu_s += c1 - c0
            if view is not None:
                view.update(core, frame.stamp_ns)
                view_cpu_s += time.thread_time() - c1
        wall = time.perf_counter() - started
        process_cpu_s = time.process_time() - cpu_started
        mapping_s = core.counters.insert_s
        result["occupied_voxels_end"] = int(core.map.occupied_voxels().shape[0])
        if view is not None and viewer is not None:
            stats = view.stats
            view.close()
            seen = viewer.result()
            messages = stats.messages or {}
            clouds = messages.get("/rolling_bonxai/occupied_voxels", 0)
            result.update(
                view_s=stats.seconds,
                view_share_of_mapping=stats.seconds / mapping_s,
                view_thread_cpu_s=view_cpu_s,
                cloud_s=stats.cloud_seconds,
                clouds=clouds,
                clouds_held_back_by_budget=stats.clouds_skipped_budget,
                ms_per_cloud=1e3 * stats.cloud_seconds / max(clouds, 1),
                messages=sum(messages.values()),
                viewer_messages=seen["messages"],
                viewer_mb=seen["bytes"] / 2**20,
                mcap_mb=mcap.stat().st_size / 2**20,
            )
    shutil.rmtree(root)
    result.update(
        scans=len(scans),
        wall_s=wall,
        mapping_s=mapping_s,
        mapping_thread_cpu_s=map_cpu_s,
        process_cpu_s=process_cpu_s,
        median_insert_ms=statistics.median(insert_ms),
    )
    return result


def cloud_cost(args: argparse.Namespace, scans: list[Frame]) -> list[dict[str, float]]:
    """ms to build and log one cloud (MCAP sink) against its size, on the growing map."""
    from rolling_bonxai.export import ViewRates

    root = Path(tempfile.mkdtemp(prefix="bench-viz-cloud-"))
    rows = []
    rates = ViewRates(max_share=None)
    with (
        make_core(make_params(root / "chunks", args)) as core,
        LiveView(server=None, mcap_path=root / "c.mcap", rates=rates) as view,
    ):
        for k, frame in enumerate(scans):
            core.on_frame(frame)
            if k % max(1, len(scans) // 6) == 0 or k == len(scans) - 1:
                before = view.stats.cloud_seconds
                view.publish_all(core, frame.stamp_ns)
                rows.append(
                    {
                        "points": float(core.map.occupied_voxels().shape[0]),
                        "ms": 1e3 * (view.stats.cloud_seconds - before),
                    }
                )
    shutil.rmtree(root)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--distance", type=float, default=300.0)
    parser.add_argument("--rows", type=int, default=16)
    parser.add_argument("--cols", type=int, default=1024)
    parser.add_argument("--resolution", type=float, default=0.1)
    parser.add_argument("--chunk-size", type=float, default=6.4)
    parser.add_argument("--max-range", type=float, default=30.0)
    parser.add_argument("--quick", action="store_true", help="skip the cloud-size sweep")
    parser.add_argument("--scans", type=int, default=300, help="scans of the drive to map")
    parser.add_argument("--output", type=Path, default=None, help="also write JSON here")
    parser.add_argument("--viewer", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--channels", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.viewer:
        asyncio.run(_view(args.viewer, args.channels))
        return

    warmup()
    scans = frames(args)
    run(args, scans[:10], with_view=True)  # compile and start-up costs out of the way
    plain = run(args, scans, with_view=False)
    viewed = run(args, scans, with_view=True)
    doc: dict[str, Any] = {
        "machine": machine_info(),
        "args": {k: str(v) for k, v in vars(args).items()},
        "mapping_only": plain,
        "mapping_with_view": viewed,
        "insert_slowdown": viewed["median_insert_ms"] / plain["median_insert_ms"],
        "extra_process_cpu_share": viewed["process_cpu_s"] / plain["process_cpu_s"] - 1.0,
    }
    if not args.quick:
        doc["cloud_cost"] = cloud_cost(args, scans)
    text = json.dumps(doc, indent=2)
    print(text)
    if args.output is not None:
        args.output.write_text(text + "\n")


if __name__ == "__main__":
    main()
