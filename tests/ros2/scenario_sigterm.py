"""In a network namespace: the node (``python -m rolling_bonxai.adapters.ros2``, or the CLI's
``rolling-bonxai node`` when the config has ``cli`` arguments) fed over DDS, then SIGTERM.

A cyclonedds participant publishes the scene's TF and clouds (paced on the node's
``total_insertions``), then the node process gets SIGTERM. The result file holds its exit
code and the occupied voxels of the final snapshot it published while shutting down.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from rolling_bonxai.adapters.pointcloud2 import decode_xyz, encode_xyz, from_ros_message
from rolling_bonxai.adapters.ros2 import convert, idl
from rolling_bonxai.adapters.ros2.wire import (
    SENSOR_DATA_QOS,
    TF_QOS,
    TF_STATIC_QOS,
    dds_qos,
    topic_name,
)
from rolling_bonxai.config import dump_params
from rolling_bonxai.pipeline.outputs import TOPIC_OCCUPIED_VOXELS, TOPIC_QOS, TOPIC_QUICK_STATS
from tests.ros2.scene import LIDAR_FRAME, scene_clouds, scene_params, tf_messages


def _wait(condition: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


def _valid(samples: list[Any]) -> list[Any]:
    return [s for s in samples if isinstance(s, IdlStruct)]


def main() -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    config = json.loads(Path(sys.argv[1]).read_text())
    work = Path(config["workdir"])
    n, points = int(config["n"]), int(config["points"])
    params = scene_params(Path(config["store"]))
    params_file = work / "params.yaml"
    params_file.write_text(dump_params(params))
    domain = int(config["domain"])
    if config.get("cli"):  # the command users run, with the live view recorded to MCAP
        argv = ["-m", "rolling_bonxai", "node", "--params", str(params_file), *config["cli"]]
    else:
        argv = ["-m", "rolling_bonxai.adapters.ros2", "--params", str(params_file)]
    node = subprocess.Popen(
        [sys.executable, *argv], env={**os.environ, "ROS_DOMAIN_ID": str(domain)}
    )
    dp = DomainParticipant(domain)
    try:
        result = _drive(node, dp, params, n, points)
    finally:
        if node.poll() is None:
            node.kill()
    Path(config["out"]).write_text(json.dumps(result))


def _drive(node: subprocess.Popen[bytes], dp: Any, params: Any, n: int, points: int) -> Any:
    tf_static = DataWriter(
        dp, Topic(dp, topic_name("/tf_static"), idl.TFMessage), qos=dds_qos(TF_STATIC_QOS)
    )
    tf = DataWriter(dp, Topic(dp, topic_name("/tf"), idl.TFMessage), qos=dds_qos(TF_QOS))
    clouds_w = DataWriter(
        dp, Topic(dp, topic_name(params.topic_in), idl.PointCloud2), qos=dds_qos(SENSOR_DATA_QOS)
    )
    voxels_r = DataReader(
        dp,
        Topic(dp, topic_name(TOPIC_OCCUPIED_VOXELS), idl.PointCloud2),
        qos=dds_qos(TOPIC_QOS[TOPIC_OCCUPIED_VOXELS]),
    )
    stats_r = DataReader(
        dp,
        Topic(dp, topic_name(TOPIC_QUICK_STATS), idl.QuickOccupancyStats),
        qos=dds_qos(TOPIC_QOS[TOPIC_QUICK_STATS]),
    )
    inserted = [0]

    def insertions_at_least(count: int) -> bool:
        for s in _valid(stats_r.take(N=100)):
            inserted[0] = max(inserted[0], int(s.total_insertions))
        return inserted[0] >= count

    def matched() -> bool:
        return all(bool(w.get_matched_subscriptions()) for w in (tf_static, tf, clouds_w))

    if not _wait(matched, 60.0):
        raise SystemExit("the node process never subscribed to the clouds and TF")
    static, dynamic = tf_messages(n)
    tf_static.write(static)
    for message in dynamic:
        tf.write(message)
    time.sleep(0.5)
    for i, (pts, stamp) in enumerate(scene_clouds(n, points)):
        message = convert.pointcloud2_idl(encode_xyz(pts, frame_id=LIDAR_FRAME, stamp_ns=stamp))
        for _attempt in range(5):
            clouds_w.write(message)
            if _wait(lambda i=i: insertions_at_least((i + 1) * points), 4.0):  # type: ignore[misc]
                break
        else:
            raise SystemExit(f"cloud {i} was never mapped")
    voxels_r.take(N=100)  # forget the snapshots published so far
    node.send_signal(signal.SIGTERM)
    rc = node.wait(timeout=60)
    time.sleep(0.3)
    final = _valid(voxels_r.take(N=100))
    return {
        "rc": rc,
        "final_voxels": decode_xyz(from_ros_message(final[-1])).tolist() if final else None,
    }


if __name__ == "__main__":
    main()
