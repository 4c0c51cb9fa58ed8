"""ROS 2 conventions on DDS: topic and type names, QoS profiles, type hashes, GUIDs.

These are the rules rmw_fastrtps and rmw_cyclonedds follow (see ``docs/ros2.md``):
topic ``/a/b`` is DDS topic ``rt/a/b``; a service ``/s`` is ``rq/sRequest`` and
``rr/sReply``; each endpoint's USER_DATA carries ``typehash=RIHS01_<sha256>;`` (Iron and
later); node names travel on ``ros_discovery_info``.
"""

from __future__ import annotations

import functools
import logging
import uuid
from typing import Any, Final

from rolling_bonxai.errors import RosError
from rolling_bonxai.pipeline.outputs import Durability, OutputQos, Reliability

__all__ = [
    "DISCOVERY_QOS",
    "SENSOR_DATA_QOS",
    "TF_QOS",
    "TF_STATIC_QOS",
    "dds_qos",
    "gid_bytes",
    "service_topics",
    "topic_name",
    "type_hash",
    "user_data",
]

log = logging.getLogger(__name__)

SENSOR_DATA_QOS: Final = OutputQos(Reliability.BEST_EFFORT, Durability.VOLATILE, 5)
"""rclpy's ``qos_profile_sensor_data``: what the node subscribes to ``topic_in`` with."""
TF_QOS: Final = OutputQos(Reliability.RELIABLE, Durability.VOLATILE, 100)
"""tf2_ros' ``/tf`` listener profile."""
TF_STATIC_QOS: Final = OutputQos(Reliability.RELIABLE, Durability.TRANSIENT_LOCAL, 100)
"""tf2_ros' ``/tf_static`` listener profile (latched)."""
DISCOVERY_QOS: Final = OutputQos(Reliability.RELIABLE, Durability.TRANSIENT_LOCAL, 1)
"""``ros_discovery_info``: reliable, transient local, keep last 1."""
COMMAND_QOS: Final = OutputQos(Reliability.RELIABLE, Durability.VOLATILE, 10)
"""rclpy's default ``QoSProfile(depth=10)`` (commands, services)."""


def topic_name(ros_topic: str) -> str:
    """DDS topic of a ROS 2 topic: ``/a/b`` → ``rt/a/b``.

    Raises:
        ValueError: if the name is empty.
    """
    name = ros_topic.strip("/")
    if not name:
        raise ValueError(f"ROS topic name {ros_topic!r} is empty")
    return f"rt/{name}"


def service_topics(ros_service: str) -> tuple[str, str]:
    """DDS request and reply topics of a ROS 2 service: ``/s`` → ``rq/sRequest``, ``rr/sReply``."""
    name = ros_service.strip("/")
    if not name:
        raise ValueError(f"ROS service name {ros_service!r} is empty")
    return f"rq/{name}Request", f"rr/{name}Reply"


@functools.cache
def _typestore() -> Any:
    try:
        from rolling_bonxai.adapters.ros_interfaces import typestore
    except ImportError as err:  # rosbags missing
        raise RosError(
            f"the ROS 2 type hashes need rosbags ({err}): install rolling-bonxai[ros]"
        ) from err
    return typestore()


def type_hash(ros_type: str) -> str | None:
    """The ``RIHS01_…`` hash of a ROS 2 type (rosbags' Jazzy typestore), None if unknown.

    Services (``std_srvs/srv/Trigger``) are not in the typestore and get None; Jazzy matches
    endpoints without a hash.
    """
    store = _typestore()
    if ros_type not in store.fielddefs:
        return None
    value: str = store.hash_rihs01(ros_type)
    return value


def user_data(ros_type: str) -> bytes:
    """USER_DATA of an endpoint of ``ros_type`` (``typehash=RIHS01_…;``), or b"" if unknown."""
    digest = type_hash(ros_type)
    return f"typehash={digest};".encode() if digest else b""


def gid_bytes(guid: uuid.UUID) -> list[int]:
    """The 16 bytes of a DDS GUID as the ``rmw_dds_common/Gid`` data list."""
    return list(guid.bytes)


def dds_qos(qos: OutputQos, *, userdata: bytes = b"") -> Any:
    """A cyclonedds ``Qos`` for a ROS 2 profile (keep last ``depth``)."""
    from cyclonedds.core import Policy
    from cyclonedds.qos import Qos
    from cyclonedds.util import duration

    reliability = (
        Policy.Reliability.Reliable(duration(seconds=1))
        if qos.reliability is Reliability.RELIABLE
        else Policy.Reliability.BestEffort
    )
    durability = (
        Policy.Durability.TransientLocal
        if qos.durability is Durability.TRANSIENT_LOCAL
        else Policy.Durability.Volatile
    )
    policies: list[Any] = [reliability, durability, Policy.History.KeepLast(qos.depth)]
    if userdata:
        policies.append(Policy.Userdata(userdata))
    return Qos(*policies)
