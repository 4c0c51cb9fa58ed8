"""The same server on rclpy, for ROS 2 workspaces (``ros2 run rolling_bonxai_ros …``).

Runs when rclpy is importable (a sourced ROS 2, or the PyPI rclpy build). Parameters come
the ROS way (``--ros-args --params-file rolling_bonxai_params.yaml``, the original's file),
the rmw is whatever ROS uses, so the ``std_srvs/Trigger`` service
``/rolling_bonxai/clean_memory`` works for every client and vendor. Mapping and
publishing run on :class:`~.live.LiveServer`'s threads exactly as in the DDS node.

* Outputs are built once as IDL messages (:mod:`.convert`) and published as serialized
  CDR (``Publisher.publish(bytes)``), so both backends send the same bytes. The three
  ``rolling_bonxai_msgs`` statistics need that package's Python types (build the
  original's ``rolling_bonxai_msgs`` in the workspace); without them they are skipped
  with a warning.
* TF: ``/tf`` and ``/tf_static`` are subscribed with ``tf2_msgs/TFMessage`` and fed to the
  server's own TF buffer, the same code path as the DDS node (so both map identically);
  without ``tf2_msgs`` (the PyPI rclpy build) only clouds already in ``frame_id`` map.
"""

from __future__ import annotations

import importlib
import logging
import threading
from collections.abc import Sequence
from typing import Any, Final

from rolling_bonxai.adapters.ros2.convert import message_of
from rolling_bonxai.adapters.ros2.live import LiveServer
from rolling_bonxai.config import RollingParams
from rolling_bonxai.errors import RosError
from rolling_bonxai.pipeline.outputs import (
    OUTPUT_TOPICS,
    TOPIC_CLEAN_MEMORY,
    TOPIC_CLEAN_MEMORY_REQUEST,
    TOPIC_QOS,
    ChunkMarkersOut,
    ChunkStatsOut,
    Durability,
    OccupiedVoxelsOut,
    Output,
    QuickStatsOut,
    Reliability,
    RollingStateOut,
)
from rolling_bonxai.pipeline.server import ServerCore

__all__ = ["NODE_NAME", "RclpyServer", "main", "params_from_node"]

log = logging.getLogger(__name__)

NODE_NAME: Final = "rolling_bonxai_server_node"
_ROS_OWN_PARAMS: Final = frozenset({"use_sim_time", "start_type_description_service"})
"""Parameters every rclpy node declares itself (not ours)."""
_MESSAGE_TYPES: Final[dict[type, tuple[str, str]]] = {
    OccupiedVoxelsOut: ("sensor_msgs.msg", "PointCloud2"),
    ChunkMarkersOut: ("visualization_msgs.msg", "MarkerArray"),
    ChunkStatsOut: ("rolling_bonxai_msgs.msg", "ChunkStats"),
    QuickStatsOut: ("rolling_bonxai_msgs.msg", "QuickOccupancyStats"),
    RollingStateOut: ("rolling_bonxai_msgs.msg", "RollingState"),
}


def _import_type(module: str, name: str) -> Any | None:
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return None


def params_from_node(node: Any) -> RollingParams:
    """The parameters an rclpy node was started with (declared from its overrides).

    The node's own ROS parameters (``use_sim_time``, ``qos_overrides.*``) are ignored; every other
    key is checked like a parameter file (unknown keys are an error).
    """
    given = {k: p.value for k, p in node.get_parameters_by_prefix("").items()}
    values = {
        key: value
        for key, value in given.items()
        if key not in _ROS_OWN_PARAMS and not key.startswith("qos_overrides.") and value is not None
    }
    return RollingParams().with_overrides(**values)


def _qos(ros_topic: str) -> Any:
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    spec = TOPIC_QOS[ros_topic]
    return QoSProfile(
        depth=spec.depth,
        reliability=(
            ReliabilityPolicy.RELIABLE
            if spec.reliability is Reliability.RELIABLE
            else ReliabilityPolicy.BEST_EFFORT
        ),
        durability=(
            DurabilityPolicy.TRANSIENT_LOCAL
            if spec.durability is Durability.TRANSIENT_LOCAL
            else DurabilityPolicy.VOLATILE
        ),
    )


class RclpyServer:
    """The server on an rclpy node.

    Args:
        node: An ``rclpy.node.Node`` (its parameters are read when ``params`` is None).
        params: All parameters; None reads them from ``node``.
    """

    def __init__(self, node: Any, params: RollingParams | None = None) -> None:
        from rclpy.qos import QoSProfile, qos_profile_sensor_data
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import Empty
        from std_srvs.srv import Trigger

        self._node = node
        self._params = params if params is not None else params_from_node(node)
        self._live = LiveServer(
            ServerCore(self._params), self.publish, topic_in=self._params.topic_in
        )
        self._publishers: dict[type, Any] = {}
        for output_type, (module, name) in _MESSAGE_TYPES.items():
            msg_type = _import_type(module, name)
            ros_topic = OUTPUT_TOPICS[output_type]
            if msg_type is None:
                log.warning("%s.%s is not importable: %s is not published", module, name, ros_topic)
                continue
            self._publishers[output_type] = node.create_publisher(
                msg_type, ros_topic, _qos(ros_topic)
            )
        node.create_subscription(
            PointCloud2, self._params.topic_in, self._live.offer_cloud, qos_profile_sensor_data
        )
        tf_message = _import_type("tf2_msgs.msg", "TFMessage")
        if tf_message is None:
            log.warning(
                "tf2_msgs is not importable: no TF; only clouds already in frame %r are mapped",
                self._params.frame_id,
            )
        else:
            from rclpy.qos import DurabilityPolicy

            node.create_subscription(
                tf_message, "/tf", lambda m: self._live.offer_tf(m, static=False), 100
            )
            static_qos = QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            node.create_subscription(
                tf_message, "/tf_static", lambda m: self._live.offer_tf(m, static=True), static_qos
            )
        node.create_subscription(
            Empty, TOPIC_CLEAN_MEMORY_REQUEST, lambda _m: self._live.request_clean(), 10
        )
        node.create_service(Trigger, TOPIC_CLEAN_MEMORY, self._on_trigger)

    @property
    def live(self) -> LiveServer:
        """The mapping and output threads."""
        return self._live

    def _on_trigger(self, request: Any, response: Any) -> Any:
        del request
        done = threading.Event()
        result: list[tuple[bool, str]] = []

        def reply(success: bool, message: str) -> None:
            result.append((success, message))
            done.set()

        self._live.request_clean(reply)
        if not done.wait(30.0):
            response.success, response.message = False, "clean memory timed out (mapping busy)"
        else:
            response.success, response.message = result[0]
        return response

    def publish(self, outputs: list[Output]) -> None:
        """Publish outputs as serialized CDR (the bytes the DDS node sends)."""
        for output in outputs:
            publisher = self._publishers.get(type(output))
            if publisher is not None:
                publisher.publish(message_of(output).serialize())

    def start(self) -> None:
        """Start mapping and publishing."""
        self._live.start()

    def close(self) -> None:
        """Stop, publish a final snapshot and save every dirty chunk."""
        self._live.close()


def main(args: Sequence[str] | None = None) -> None:
    """Entry point of ``rolling_bonxai_server_node``: spin until Ctrl-C / SIGTERM.

    Raises:
        RosError: rclpy is not importable (source a ROS 2 installation).
    """
    try:
        import rclpy
        from rclpy.executors import ExternalShutdownException
    except ImportError as err:
        raise RosError(
            f"rclpy is not importable ({err}): source ROS 2, or run `rolling-bonxai node` "
            "(Cyclone DDS, no ROS needed)"
        ) from err
    rclpy.init(args=list(args) if args is not None else None)
    node = rclpy.create_node(NODE_NAME, automatically_declare_parameters_from_overrides=True)
    server = RclpyServer(node)
    server.start()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        server.close()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
