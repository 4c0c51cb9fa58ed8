"""Real ROS 1 and ROS 2 messages built with rosbags' type stores and passed through bytes."""

from __future__ import annotations

from typing import Any

import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

S = 1_000_000_000

STORES = pytest.mark.parametrize("store", ["ros2", "ros1"])
"""Run a test once with ROS 2 (CDR) and once with ROS 1 messages."""


def typestore(store: str) -> Any:
    """The Humble (``"ros2"``) or Noetic (``"ros1"``) type store, with ``tf2_msgs/TFMessage``.

    Noetic's store lacks ``tf2_msgs``; a ROS 1 bag carries its definition, as here.
    """
    if store == "ros2":
        return get_typestore(Stores.ROS2_HUMBLE)
    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(
        get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
    )
    return ts


def header(ts: Any, stamp_ns: int, frame_id: str) -> Any:
    """A ``std_msgs/Header`` (with ``seq`` 0 under ROS 1)."""
    t = ts.types
    stamp = t["builtin_interfaces/msg/Time"](sec=stamp_ns // S, nanosec=stamp_ns % S)
    cls = t["std_msgs/msg/Header"]
    if "seq" in cls.__dataclass_fields__:
        return cls(seq=0, stamp=stamp, frame_id=frame_id)
    return cls(stamp=stamp, frame_id=frame_id)


def through_bytes(ts: Any, msg: Any) -> Any:
    """Serialize ``msg`` as a bag stores it (CDR or ROS 1) and deserialize it again."""
    kind = msg.__msgtype__
    if "seq" in ts.types["std_msgs/msg/Header"].__dataclass_fields__:
        return ts.deserialize_ros1(ts.serialize_ros1(msg, kind), kind)
    return ts.deserialize_cdr(ts.serialize_cdr(msg, kind), kind)
