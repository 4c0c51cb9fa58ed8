"""The live DDS node under a lidar-rate load: backlog, drops, latency, CPU per cloud.

100k-point clouds (x, y, z, intensity float32 = 1.6 MB) at 10 Hz for 60 s into the
Cyclone DDS node with a 5 cm map and the original's default window (5 m chunks,
neighbourhood radius 2), the sensor driving at 1 m/s along a corridor; TF ``map ← lidar``
comes from a cyclonedds publisher in this process. The cloud publisher is a separate
process: another cyclonedds participant (``--publisher cyclonedds``) or a real rclpy/Fast DDS
node from the peer venv (``--publisher rclpy``; see ``tests/ros2/conftest.py``).

Everything runs inside ``unshare --net`` (the script re-executes itself there) with the
loopback configs from ``shared/ros2``.

    .venv/bin/python benchmarks/bench_node.py                       # cyclonedds publisher
    .venv/bin/python benchmarks/bench_node.py --publisher rclpy     # rclpy peer publisher
    .venv/bin/python benchmarks/bench_node.py --duration 10         # a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ROLLING_BONXAI_SHARED", REPO.parent / "shared"))
if not SHARED.is_dir():
    SHARED = Path("/work/shared")
PEER_VENV = Path(
    os.environ.get(
        "ROLLING_BONXAI_PEER_VENV", Path.home() / ".cache/rolling_bonxai/rclpy-jazzy-venv"
    )
)
TOPIC = "/bench/points"
SPEED_M_S = 1.0
_IN_NETNS = "ROLLING_BONXAI_BENCH_NETNS"


def make_clouds(path: Path, points: int, count: int = 8, seed: int = 0) -> None:
    """``count`` corridor clouds in the lidar frame as (points, 4) float32 x, y, z, intensity."""
    rng = np.random.default_rng(seed)
    clouds = []
    for _ in range(count):
        n_wall = points * 2 // 5
        n_ground = points - 2 * n_wall
        x = rng.uniform(-25.0, 25.0, points).astype(np.float32)
        y = np.concatenate(
            [
                np.full(n_wall, 6.0) + rng.normal(0, 0.03, n_wall),
                np.full(n_wall, -6.0) + rng.normal(0, 0.03, n_wall),
                rng.uniform(-6.0, 6.0, n_ground),
            ]
        ).astype(np.float32)
        z = np.concatenate([rng.uniform(-1.5, 3.0, 2 * n_wall), np.full(n_ground, -1.5)]).astype(
            np.float32
        )
        intensity = rng.uniform(0, 1, points).astype(np.float32)
        clouds.append(np.stack([x, y, z, intensity], axis=1))
    np.save(path, np.stack(clouds))


def publisher_main(args: argparse.Namespace) -> None:
    """A cyclonedds cloud publisher process (``--role publisher``)."""
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    from rolling_bonxai.adapters.ros2 import convert, idl
    from rolling_bonxai.adapters.ros2.wire import SENSOR_DATA_QOS, dds_qos, topic_name

    clouds = np.load(args.clouds)
    dp = DomainParticipant(0)
    writer = DataWriter(
        dp, Topic(dp, topic_name(TOPIC), idl.PointCloud2), qos=dds_qos(SENSOR_DATA_QOS)
    )
    while not writer.get_matched_subscriptions():
        time.sleep(0.05)
    fields = [
        idl.PointField(name=n, offset=4 * i, datatype=7, count=1)
        for i, n in enumerate(("x", "y", "z", "intensity"))
    ]
    payloads = [np.ascontiguousarray(c).tobytes() for c in clouds]
    period = 1.0 / args.rate
    start = time.monotonic()
    for i in range(round(args.duration * args.rate)):
        time.sleep(max(0.0, start + i * period - time.monotonic()))
        n = clouds.shape[1]
        writer.write(
            idl.PointCloud2(
                header=convert.header(time.time_ns(), "lidar"),
                height=1,
                width=n,
                fields=fields,
                point_step=16,
                row_step=16 * n,
                data=payloads[i % len(payloads)],
                is_dense=True,
            )
        )
    time.sleep(0.5)


_RCLPY_PUBLISHER = r"""
import sys, time
import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2, PointField
clouds = np.load(sys.argv[1]); rate = float(sys.argv[2]); duration = float(sys.argv[3])
rclpy.init()
node = rclpy.create_node("bench_cloud_publisher")
pub = node.create_publisher(PointCloud2, sys.argv[4], qos_profile_sensor_data)
while pub.get_subscription_count() == 0:
    rclpy.spin_once(node, timeout_sec=0.05)
msgs = []
for c in clouds:
    m = PointCloud2()
    m.header.frame_id = "lidar"; m.height = 1; m.width = c.shape[0]
    m.fields = [PointField(name=n, offset=4 * i, datatype=7, count=1)
                for i, n in enumerate(("x", "y", "z", "intensity"))]
    m.point_step = 16; m.row_step = 16 * c.shape[0]; m.is_dense = True
    m.data = np.ascontiguousarray(c).tobytes()
    msgs.append(m)
start = time.monotonic(); period = 1.0 / rate
for i in range(round(duration * rate)):
    time.sleep(max(0.0, start + i * period - time.monotonic()))
    m = msgs[i % len(msgs)]
    now = time.time_ns()
    m.header.stamp.sec = now // 1_000_000_000; m.header.stamp.nanosec = now % 1_000_000_000
    pub.publish(m)
time.sleep(0.5)
rclpy.shutdown()
"""


def _tf_thread(stop: threading.Event, t0_ns: int) -> threading.Thread:
    """Publish map ← lidar every 20 ms, 0.2 s ahead (the path is known), so lookups interpolate."""
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    from rolling_bonxai.adapters.ros2 import convert, idl
    from rolling_bonxai.adapters.ros2.wire import TF_QOS, dds_qos, topic_name

    dp = DomainParticipant(0)
    writer = DataWriter(dp, Topic(dp, topic_name("/tf"), idl.TFMessage), qos=dds_qos(TF_QOS))

    def run() -> None:
        next_ns = time.time_ns() - 1_000_000_000
        while not stop.is_set():
            horizon = time.time_ns() + 200_000_000
            while next_ns <= horizon:
                x = SPEED_M_S * (next_ns - t0_ns) / 1e9
                ts = idl.TransformStamped(
                    header=convert.header(next_ns, "map"),
                    child_frame_id="lidar",
                    transform=idl.Transform(translation=idl.Vector3(x=x, y=0.0, z=1.5)),
                )
                writer.write(idl.TFMessage(transforms=[ts]))
                next_ns += 20_000_000
            stop.wait(0.01)

    thread = threading.Thread(target=run, name="bench-tf", daemon=True)
    thread.start()
    return thread


def _percentiles(values: Any) -> dict[str, float]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "median": float(np.median(arr)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(arr.max()),
    }


def node_main(args: argparse.Namespace) -> dict[str, Any]:
    """Run the node, the TF thread and the publisher process; return the figures."""
    from rolling_bonxai.adapters.ros2.node import RollingBonxaiNode
    from rolling_bonxai.config import RollingParams

    params = RollingParams().with_overrides(
        topic_in=TOPIC, **{"occupancy.resolution": 0.05, "sensor_model.max_range": 30.0}
    )
    work = Path(args.workdir)
    clouds_file = work / "clouds.npy"
    make_clouds(clouds_file, args.points)
    node = RollingBonxaiNode(params, domain_id=0)
    node.start()
    stop = threading.Event()
    t0 = time.time_ns()
    tf_thread = _tf_thread(stop, t0)
    time.sleep(1.0)
    if args.publisher == "rclpy":
        script = work / "rclpy_publisher.py"
        script.write_text(_RCLPY_PUBLISHER)
        argv = [str(PEER_VENV / "bin" / "python"), str(script), str(clouds_file)]
        argv += [str(args.rate), str(args.duration), TOPIC]
    else:
        argv = [sys.executable, __file__, "--role", "publisher", "--clouds", str(clouds_file)]
        argv += ["--rate", str(args.rate), "--duration", str(args.duration)]
    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    wall0 = time.monotonic()
    core = node.core
    mapped0 = core.counters.clouds_mapped
    publisher = subprocess.Popen(argv)
    publisher.wait(timeout=args.duration + 120)
    time.sleep(1.0)
    wall = time.monotonic() - wall0
    usage1 = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    with node.locked():
        counters = core.counters
        mapped = counters.clouds_mapped - mapped0
        figures = {
            "publisher": args.publisher,
            "clouds_sent": round(args.duration * args.rate),
            "clouds_received": node.counters.clouds_received,
            "clouds_mapped": mapped,
            "dropped_queue": counters.clouds_dropped_queue,
            "tf_failures": counters.tf_failures,
            "bad_clouds": counters.bad_clouds,
            "insert_ms_per_cloud": 1000 * counters.insert_s / max(mapped, 1),
            "occupied_voxels": int(core.map.occupied_voxels().shape[0]),
            "active_chunks": len(core.map.active_chunks()),
        }
    cpu = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)
    figures["node_cpu_s"] = cpu
    figures["node_cpu_ms_per_cloud"] = 1000 * cpu / max(mapped, 1)
    figures["node_cpu_share_of_one_core"] = cpu / wall
    figures["publisher_cpu_s"] = children.ru_utime + children.ru_stime
    map_lat = np.asarray(node.counters.map_latencies_ns, dtype=np.float64) / 1e6
    figures["received_to_mapped_ms"] = _percentiles(map_lat)
    third = max(map_lat.size // 3, 1)
    figures["received_to_mapped_median_ms_first_third"] = float(np.median(map_lat[:third]))
    figures["received_to_mapped_median_ms_last_third"] = float(np.median(map_lat[-third:]))
    figures["received_to_voxels_published_ms"] = _percentiles(node.live.latencies_ms())
    figures["voxel_publications"] = node.counters.published.get(
        "/rolling_bonxai/occupied_voxels", 0
    )
    stop.set()
    tf_thread.join()
    node.close()
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--role", choices=["run", "node", "publisher"], default="run")
    parser.add_argument("--publisher", choices=["cyclonedds", "rclpy"], default="cyclonedds")
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--clouds", type=Path)
    parser.add_argument("--workdir", type=Path)
    parser.add_argument("--out", type=Path, help="also write the figures as JSON here")
    args = parser.parse_args()
    if args.role == "publisher":
        publisher_main(args)
        return
    if args.role == "node":
        figures = node_main(args)
        print(json.dumps(figures, indent=2))
        if args.out:
            args.out.write_text(json.dumps(figures, indent=2))
        return
    import tempfile

    work = Path(tempfile.mkdtemp(prefix="bench_node_"))
    inner = [sys.executable, __file__, "--role", "node", "--workdir", str(work)]
    inner += ["--publisher", args.publisher, "--rate", str(args.rate)]
    inner += ["--duration", str(args.duration), "--points", str(args.points)]
    if args.out:
        inner += ["--out", str(args.out)]
    import rolling_bonxai

    src = Path(str(rolling_bonxai.__file__)).resolve().parents[1]
    env = {
        **os.environ,
        _IN_NETNS: "1",
        "CYCLONEDDS_URI": f"file://{SHARED / 'ros2' / 'cyclonedds-loopback.xml'}",
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(SHARED / "ros2" / "fastdds-localhost.xml"),
        "PYTHONPATH": os.pathsep.join([str(src), str(REPO)]),
    }
    command = "ip link set lo up && exec " + " ".join(shlex.quote(a) for a in inner)
    sys.exit(subprocess.call(["unshare", "--net", "--", "sh", "-c", command], env=env))


if __name__ == "__main__":
    main()
