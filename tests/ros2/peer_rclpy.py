"""The ROS 2 peer: a real rclpy (Fast DDS) node, run with the peer venv's Python.

Protocol (one JSON config file in, one JSON result file out, pacing over stdin/stdout):

1. wait until the node's cloud subscription is matched;
2. publish each cloud of ``clouds.npz`` (``bad`` first when asked: a cloud whose
   ``point_step`` is too small for its fields), then print ``sent <i>`` and wait for a line
   on stdin: ``next`` (go on) or ``again`` (the cloud was lost; publish it again);
3. publish ``std_msgs/Empty`` on the clean-memory topic when asked, print ``sent clean``
   and wait for ``next``;
4. collect the newest occupied voxels and chunk markers published after that, query the
   graph, and write the result.

Not collected by pytest (no ``test_`` prefix); it imports only what the peer venv has.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rclpy.qos import (
    DurabilityPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Empty
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray


def _cloud_msg(points: Any, frame_id: str, stamp_ns: int, *, bad: bool = False) -> Any:
    pts = np.ascontiguousarray(points, dtype=np.float32)
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    msg.header.stamp.sec = stamp_ns // 1_000_000_000
    msg.header.stamp.nanosec = stamp_ns % 1_000_000_000
    msg.height = 1
    msg.width = pts.shape[0]
    msg.fields = [
        PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
        for i, n in enumerate("xyz")
    ]
    msg.is_bigendian = False
    msg.point_step = 4 if bad else 12  # bad: z at offset 8 does not fit in 4 bytes
    msg.row_step = msg.point_step * pts.shape[0]
    msg.data = pts.tobytes()[: msg.row_step]
    msg.is_dense = True
    return msg


def _decode_xyz(msg: Any) -> list[list[float]]:
    offsets = {f.name: f.offset for f in msg.fields}
    raw = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(-1, msg.point_step)
    cols = [raw[:, offsets[a] : offsets[a] + 4].copy().view("<f4")[:, 0] for a in "xyz"]
    points: list[list[float]] = np.stack(cols, axis=1).tolist()
    return points


def _wait_line(expected: str) -> str:
    print(f"sent {expected}", flush=True)
    line = sys.stdin.readline().strip()
    if not line:
        raise SystemExit("the scenario closed the pipe")
    return line


def main() -> None:
    config = json.loads(Path(sys.argv[1]).read_text())
    rclpy.init()
    node = rclpy.create_node("rb_test_peer")
    latched = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    voxels: list[Any] = []
    markers: list[Any] = []
    node.create_subscription(PointCloud2, "/rolling_bonxai/occupied_voxels", voxels.append, latched)
    node.create_subscription(MarkerArray, "/rolling_bonxai/chunk_markers", markers.append, 1)
    cloud_pub = node.create_publisher(PointCloud2, config["topic"], qos_profile_sensor_data)
    clean_pub = node.create_publisher(Empty, "/rolling_bonxai/clean_memory_request", 10)

    def spin_for(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)

    deadline = time.monotonic() + 30.0
    while cloud_pub.get_subscription_count() == 0 or clean_pub.get_subscription_count() == 0:
        spin_for(0.1)
        if time.monotonic() > deadline:
            raise SystemExit("the node's subscriptions never matched")
    clouds = np.load(config["clouds"])
    stamps = [int(s) for s in clouds["stamps"]]
    frame_id = config["frame_id"]
    items: list[tuple[str, Any]] = []
    if config.get("bad"):
        items.append(("bad", _cloud_msg(clouds["cloud_0"], frame_id, stamps[0], bad=True)))
    for i, stamp in enumerate(stamps):
        items.append((str(i), _cloud_msg(clouds[f"cloud_{i}"], frame_id, stamp)))
    for label, msg in items:
        while True:
            cloud_pub.publish(msg)
            spin_for(0.05)
            if _wait_line(label) == "next":
                break
    if config.get("clean"):
        while True:
            clean_pub.publish(Empty())
            spin_for(0.05)
            if _wait_line("clean") == "next":
                break
    service_reply = None
    if config.get("service"):
        # rclpy (Fast DDS) client -> our plain-DDS service: the request is served, the reply
        # is expected to be dropped by Fast DDS (no related_sample_identity); recorded as is
        # A request sent before the service's reader has matched is lost, as with any DDS
        # writer: like a real client, call again until the node says it was served.
        client = node.create_client(Trigger, "/rolling_bonxai/clean_memory")
        if client.wait_for_service(timeout_sec=10.0):
            while True:
                future = client.call_async(Trigger.Request())
                end = time.monotonic() + 3.0
                while not future.done() and time.monotonic() < end:
                    rclpy.spin_once(node, timeout_sec=0.05)
                if future.done():
                    service_reply = bool(future.result().success)
                if _wait_line("service") == "next":
                    break
        else:
            _wait_line("service")
    voxels.clear()
    markers.clear()
    deadline = time.monotonic() + 15.0
    while (not voxels or not markers) and time.monotonic() < deadline:
        spin_for(0.1)
    names = node.get_node_names_and_namespaces()
    endpoints = [
        {
            "node": info.node_name,
            "version": info.topic_type_hash.version,
            "hash": bytes(info.topic_type_hash.value).hex(),
        }
        for info in node.get_publishers_info_by_topic("/rolling_bonxai/occupied_voxels")
    ]
    topics = node.get_topic_names_and_types()
    result = {
        "voxels": _decode_xyz(voxels[-1]) if voxels else None,
        "voxels_frame": voxels[-1].header.frame_id if voxels else None,
        "markers": [
            {"id": m.id, "type": m.type, "action": m.action, "ns": m.ns, "scale": m.scale.x}
            for m in (markers[-1].markers if markers else [])
        ],
        "nodes": [[name, ns] for name, ns in names],
        "topics": {name: list(types) for name, types in topics},
        "service_reply": service_reply,
        "voxel_publishers": endpoints,
    }
    Path(config["out"]).write_text(json.dumps(result))
    print("done", flush=True)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
