"""Inside a network namespace, with the rclpy peer venv's Python: the rclpy backend.

The server runs on an rclpy node (parameters given as ROS parameter overrides); a second
rclpy node in the same process publishes clouds already in ``frame_id``, receives the
occupied voxels and calls the ``std_srvs/Trigger`` clean-memory service (same vendor, so
the reply arrives). Writes the result JSON.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from rolling_bonxai.adapters.pointcloud2 import decode_xyz, encode_xyz, from_ros_message
from rolling_bonxai.adapters.ros2.convert import pointcloud2_idl
from rolling_bonxai.adapters.ros2.rclpy_node import NODE_NAME, RclpyServer, params_from_node
from rolling_bonxai.config import load_params
from tests.ros2.scene import MAP_FRAME, scene_clouds, scene_params


def _wait(condition: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


def main() -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    config = json.loads(Path(sys.argv[1]).read_text())
    n, points = int(config["n"]), int(config["points"])
    overrides = [
        Parameter(key, value=value)
        for key, value in scene_params().flat_items().items()
        if key in ("frame_id", "topic_in", "occupancy.resolution", "sensor_model.max_range")
        or key.startswith("rolling.coordinate_system")
        or key == "rolling.loading_policy.neighborhood.radius"
        or key == "stats.publish_rate"
    ]
    rclpy.init()
    # the ament package's parameter file (the original's), read the ROS way
    file_node = rclpy.create_node(
        NODE_NAME,
        cli_args=["--ros-args", "--params-file", config["params_file"]],
        automatically_declare_parameters_from_overrides=True,
    )
    from_file = params_from_node(file_node)
    file_node.destroy_node()
    server_node = rclpy.create_node(
        NODE_NAME,
        parameter_overrides=overrides,
        automatically_declare_parameters_from_overrides=True,
    )
    server = RclpyServer(server_node)
    server.start()
    client_node = rclpy.create_node("rb_test_client")
    latched = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    voxels: list[Any] = []
    client_node.create_subscription(
        PointCloud2, "/rolling_bonxai/occupied_voxels", voxels.append, latched
    )
    params = scene_params()
    cloud_pub = client_node.create_publisher(PointCloud2, params.topic_in, qos_profile_sensor_data)
    trigger = client_node.create_client(Trigger, "/rolling_bonxai/clean_memory")
    executor = SingleThreadedExecutor()
    executor.add_node(server_node)
    executor.add_node(client_node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    core = server.live.core
    if not _wait(lambda: cloud_pub.get_subscription_count() > 0, 20.0):
        raise SystemExit("the server's cloud subscription never matched")
    for i, (pts, stamp) in enumerate(scene_clouds(n, points)):
        # the CDR of our own encoder, published raw: the cloud is already in frame_id
        cdr = pointcloud2_idl(encode_xyz(pts, frame_id=MAP_FRAME, stamp_ns=stamp)).serialize()
        for _attempt in range(5):
            cloud_pub.publish(cdr)
            if _wait(lambda i=i: core.counters.clouds_mapped >= i + 1, 4.0):  # type: ignore[misc]
                break
        else:
            raise SystemExit(f"cloud {i} was never mapped")
    if not trigger.wait_for_service(timeout_sec=10.0):
        raise SystemExit("the clean-memory service is not available")
    future = trigger.call_async(Trigger.Request())
    reply = future.result() if _wait(future.done, 10.0) else None
    voxels.clear()
    _wait(lambda: bool(voxels), 10.0)
    server.close()
    result = {
        "voxels": decode_xyz(from_ros_message(voxels[-1])).tolist() if voxels else None,
        "frame": voxels[-1].header.frame_id if voxels else None,
        "reply": None if reply is None else {"success": reply.success, "message": reply.message},
        "clouds_mapped": core.counters.clouds_mapped,
        "clean_requests": server.live.counters.clean_requests,
        "params_file_equal": from_file == load_params(config["params_file"]),
    }
    Path(config["out"]).write_text(json.dumps(result))
    executor.shutdown()
    spinner.join(timeout=10.0)
    client_node.destroy_node()
    server_node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
