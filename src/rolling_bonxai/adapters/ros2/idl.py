# mypy: disable-error-code="call-arg"
# (cyclonedds is untyped here: mypy cannot see IdlStruct's ``final=``/``typename=`` class keywords)
"""Cyclone DDS IDL classes for the ROS 2 (Jazzy) messages the node sends and receives.

Each class carries the DDS type name ROS 2 uses (``pkg::msg::dds_::Type_``) and the exact
field layout of the ROS definition, so the CDR bytes are those of rclpy and rosbags (plain
XCDR1, little endian, ``@final`` structs). Messages with no fields get the member
``structure_needs_at_least_one_member`` like every ROS 2 IDL.

``uint8[]`` fields (``PointCloud2.data``, ``CompressedImage.data``, ``MeshFile.data``) use
Python ``bytes`` when :data:`BYTES_FAST_PATH` is True: one memcpy instead of a Python list of
ints (about 40x faster for a 1.6 MB cloud). cyclonedds 11.0.1 cannot describe ``bytes`` in
its XTypes type information, so :func:`_patch_xtypes_bytes` teaches its private builder to
describe it as ``sequence<uint8>`` (the same wire type). That patch is tied to the pinned
version: on any other version, or if the patch cannot be applied, the classes fall back to
``sequence[uint8]`` (slow, public API) and a warning is logged.

Do not add ``from __future__ import annotations`` here: cyclonedds resolves the annotations
at class creation.
"""

import logging
import os
from dataclasses import dataclass, field
from importlib.metadata import version
from typing import Any, Final

from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as t

__all__ = [
    "BYTES_FAST_PATH",
    "PINNED_CYCLONEDDS",
    "SLOW_PATH_ENV",
    "ChunkStats",
    "ColorRGBA",
    "CompressedImage",
    "Duration",
    "Empty",
    "Gid",
    "Header",
    "Marker",
    "MarkerArray",
    "MeshFile",
    "NodeEntitiesInfo",
    "ParticipantEntitiesInfo",
    "Point",
    "PointCloud2",
    "PointField",
    "Pose",
    "Quaternion",
    "QuickOccupancyStats",
    "RollingState",
    "TFMessage",
    "Time",
    "Transform",
    "TransformStamped",
    "Trigger_Request",
    "Trigger_Response",
    "UVCoordinate",
    "Vector3",
    "ros_type_name",
]

log = logging.getLogger(__name__)

PINNED_CYCLONEDDS: Final = "11.0.1"
"""The cyclonedds version whose private XTypes builder the ``bytes`` patch was written for."""
SLOW_PATH_ENV: Final = "ROLLING_BONXAI_DDS_SLOW_BYTES"
"""Set to ``1`` to force the public ``sequence[uint8]`` path (tests use it)."""


def _patch_xtypes_bytes() -> bool:
    """Make cyclonedds' XTypes builder describe ``bytes`` members as ``sequence<uint8>``.

    Returns:
        True when the patch is in place (the fast path may be used).
    """
    if os.environ.get(SLOW_PATH_ENV) == "1":
        log.info("%s=1: uint8[] fields use the slow sequence[uint8] path", SLOW_PATH_ENV)
        return False
    installed = version("cyclonedds")
    if installed != PINNED_CYCLONEDDS:
        log.warning(
            "cyclonedds %s is not the pinned %s: uint8[] fields use the slow sequence[uint8] "
            "path (install rolling-bonxai[ros] for the pinned version)",
            installed,
            PINNED_CYCLONEDDS,
        )
        return False
    try:
        from cyclonedds.idl import _xt_builder

        builder: Any = _xt_builder.XTBuilder
        if getattr(builder, "_rolling_bonxai_bytes_patch", False):
            return True
        as_sequence = t.sequence[t.uint8].__metadata__[0]  # the builder sees the metadata
        for name in ("_xt_type_identifier",):
            original = getattr(builder, name).__func__

            def wrapped(cls: Any, n: str, entity: Any, minimal: bool, _o: Any = original) -> Any:
                return _o(cls, n, as_sequence if entity is bytes else entity, minimal)

            setattr(builder, name, classmethod(wrapped))
        for name in ("_impl_xt_is_fully_descriptive", "_impl_xt_is_plain"):
            original = getattr(builder, name).__func__

            def wrapped1(cls: Any, entity: Any, _o: Any = original) -> Any:
                return _o(cls, as_sequence if entity is bytes else entity)

            setattr(builder, name, classmethod(wrapped1))
        builder._rolling_bonxai_bytes_patch = True
    except (ImportError, AttributeError) as err:  # pragma: no cover - depends on the version
        log.warning("cannot patch cyclonedds XTypes for bytes (%s): uint8[] is slow", err)
        return False
    return True


BYTES_FAST_PATH: Final[bool] = _patch_xtypes_bytes()
"""True when ``uint8[]`` fields are ``bytes`` (the patched fast path)."""

# The member type of uint8[] fields: bytes (fast, patched) or sequence[uint8] (public API).
U8Seq: Any = bytes if BYTES_FAST_PATH else t.sequence[t.uint8]


def ros_type_name(cls: type) -> str:
    """The ROS 2 name of an IDL class, e.g. ``sensor_msgs/msg/PointCloud2``."""
    dds_name: str = cls.__idl_typename__  # type: ignore[attr-defined]
    pkg, kind, _dds, name = dds_name.split("::")
    return f"{pkg}/{kind}/{name.rstrip('_')}"


# ------------------------------------------------------------------ builtin_interfaces
@dataclass
class Time(IdlStruct, final=True, typename="builtin_interfaces::msg::dds_::Time_"):
    """``builtin_interfaces/Time``: seconds and nanoseconds since the epoch."""

    sec: t.int32 = 0
    nanosec: t.uint32 = 0


@dataclass
class Duration(IdlStruct, final=True, typename="builtin_interfaces::msg::dds_::Duration_"):
    """``builtin_interfaces/Duration``."""

    sec: t.int32 = 0
    nanosec: t.uint32 = 0


# ---------------------------------------------------------------------------- std_msgs
@dataclass
class Header(IdlStruct, final=True, typename="std_msgs::msg::dds_::Header_"):
    """``std_msgs/Header``."""

    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class ColorRGBA(IdlStruct, final=True, typename="std_msgs::msg::dds_::ColorRGBA_"):
    """``std_msgs/ColorRGBA`` (0..1 each)."""

    r: t.float32 = 0.0
    g: t.float32 = 0.0
    b: t.float32 = 0.0
    a: t.float32 = 0.0


@dataclass
class Empty(IdlStruct, final=True, typename="std_msgs::msg::dds_::Empty_"):
    """``std_msgs/Empty``."""

    structure_needs_at_least_one_member: t.uint8 = 0


# ------------------------------------------------------------------------- sensor_msgs
@dataclass
class PointField(IdlStruct, final=True, typename="sensor_msgs::msg::dds_::PointField_"):
    """``sensor_msgs/PointField``."""

    name: str = ""
    offset: t.uint32 = 0
    datatype: t.uint8 = 0
    count: t.uint32 = 0


@dataclass
class PointCloud2(IdlStruct, final=True, typename="sensor_msgs::msg::dds_::PointCloud2_"):
    """``sensor_msgs/PointCloud2`` (``data`` is bytes on the fast path)."""

    header: Header = field(default_factory=Header)
    height: t.uint32 = 0
    width: t.uint32 = 0
    fields: t.sequence[PointField] = field(default_factory=list)
    is_bigendian: bool = False
    point_step: t.uint32 = 0
    row_step: t.uint32 = 0
    data: U8Seq = field(default_factory=bytes if BYTES_FAST_PATH else list)
    is_dense: bool = False


@dataclass
class CompressedImage(IdlStruct, final=True, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    """``sensor_msgs/CompressedImage`` (a member of Jazzy's Marker)."""

    header: Header = field(default_factory=Header)
    format: str = ""
    data: U8Seq = field(default_factory=bytes if BYTES_FAST_PATH else list)


# ----------------------------------------------------------------------- geometry_msgs
@dataclass
class Vector3(IdlStruct, final=True, typename="geometry_msgs::msg::dds_::Vector3_"):
    """``geometry_msgs/Vector3``."""

    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
class Point(IdlStruct, final=True, typename="geometry_msgs::msg::dds_::Point_"):
    """``geometry_msgs/Point``."""

    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
class Quaternion(IdlStruct, final=True, typename="geometry_msgs::msg::dds_::Quaternion_"):
    """``geometry_msgs/Quaternion`` (identity by default)."""

    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0
    w: t.float64 = 1.0


@dataclass
class Pose(IdlStruct, final=True, typename="geometry_msgs::msg::dds_::Pose_"):
    """``geometry_msgs/Pose``."""

    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class Transform(IdlStruct, final=True, typename="geometry_msgs::msg::dds_::Transform_"):
    """``geometry_msgs/Transform``."""

    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)


@dataclass
class TransformStamped(
    IdlStruct, final=True, typename="geometry_msgs::msg::dds_::TransformStamped_"
):
    """``geometry_msgs/TransformStamped``: ``header.frame_id`` ← ``child_frame_id``."""

    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    transform: Transform = field(default_factory=Transform)


# ---------------------------------------------------------------------------- tf2_msgs
@dataclass
class TFMessage(IdlStruct, final=True, typename="tf2_msgs::msg::dds_::TFMessage_"):
    """``tf2_msgs/TFMessage``."""

    transforms: t.sequence[TransformStamped] = field(default_factory=list)


# ------------------------------------------------------------------ visualization_msgs
@dataclass
class UVCoordinate(IdlStruct, final=True, typename="visualization_msgs::msg::dds_::UVCoordinate_"):
    """``visualization_msgs/UVCoordinate``."""

    u: t.float32 = 0.0
    v: t.float32 = 0.0


@dataclass
class MeshFile(IdlStruct, final=True, typename="visualization_msgs::msg::dds_::MeshFile_"):
    """``visualization_msgs/MeshFile``."""

    filename: str = ""
    data: U8Seq = field(default_factory=bytes if BYTES_FAST_PATH else list)


@dataclass
class Marker(IdlStruct, final=True, typename="visualization_msgs::msg::dds_::Marker_"):
    """``visualization_msgs/Marker`` in its Jazzy layout (texture, UVs, mesh file)."""

    header: Header = field(default_factory=Header)
    ns: str = ""
    id: t.int32 = 0
    type: t.int32 = 0
    action: t.int32 = 0
    pose: Pose = field(default_factory=Pose)
    scale: Vector3 = field(default_factory=Vector3)
    color: ColorRGBA = field(default_factory=ColorRGBA)
    lifetime: Duration = field(default_factory=Duration)
    frame_locked: bool = False
    points: t.sequence[Point] = field(default_factory=list)
    colors: t.sequence[ColorRGBA] = field(default_factory=list)
    texture_resource: str = ""
    texture: CompressedImage = field(default_factory=CompressedImage)
    uv_coordinates: t.sequence[UVCoordinate] = field(default_factory=list)
    text: str = ""
    mesh_resource: str = ""
    mesh_file: MeshFile = field(default_factory=MeshFile)
    mesh_use_embedded_materials: bool = False


@dataclass
class MarkerArray(IdlStruct, final=True, typename="visualization_msgs::msg::dds_::MarkerArray_"):
    """``visualization_msgs/MarkerArray``."""

    markers: t.sequence[Marker] = field(default_factory=list)


# ---------------------------------------------------------------------------- std_srvs
@dataclass
class Trigger_Request(  # noqa: N801 - the ROS 2 DDS name
    IdlStruct, final=True, typename="std_srvs::srv::dds_::Trigger_Request_"
):
    """``std_srvs/Trigger`` request (empty)."""

    structure_needs_at_least_one_member: t.uint8 = 0


@dataclass
class Trigger_Response(  # noqa: N801 - the ROS 2 DDS name
    IdlStruct, final=True, typename="std_srvs::srv::dds_::Trigger_Response_"
):
    """``std_srvs/Trigger`` response."""

    success: bool = False
    message: str = ""


# ----------------------------------------------------------------------- rmw_dds_common
@dataclass
class Gid(IdlStruct, final=True, typename="rmw_dds_common::msg::dds_::Gid_"):
    """``rmw_dds_common/Gid`` (Jazzy: 16 bytes, the DDS GUID)."""

    data: t.array[t.uint8, 16] = field(default_factory=lambda: [0] * 16)


@dataclass
class NodeEntitiesInfo(
    IdlStruct, final=True, typename="rmw_dds_common::msg::dds_::NodeEntitiesInfo_"
):
    """``rmw_dds_common/NodeEntitiesInfo``: one node and the GUIDs of its endpoints."""

    node_namespace: t.bounded_str[256] = "/"
    node_name: t.bounded_str[256] = ""
    reader_gid_seq: t.sequence[Gid] = field(default_factory=list)
    writer_gid_seq: t.sequence[Gid] = field(default_factory=list)


@dataclass
class ParticipantEntitiesInfo(
    IdlStruct, final=True, typename="rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"
):
    """``rmw_dds_common/ParticipantEntitiesInfo`` (the ``ros_discovery_info`` topic)."""

    gid: Gid = field(default_factory=Gid)
    node_entities_info_seq: t.sequence[NodeEntitiesInfo] = field(default_factory=list)


# ------------------------------------------------------------------ rolling_bonxai_msgs
@dataclass
class ChunkStats(IdlStruct, final=True, typename="rolling_bonxai_msgs::msg::dds_::ChunkStats_"):
    """``rolling_bonxai_msgs/ChunkStats``."""

    header: Header = field(default_factory=Header)
    active_chunk_count: t.uint32 = 0
    dirty_chunk_count: t.uint32 = 0
    clean_chunk_count: t.uint32 = 0


@dataclass
class QuickOccupancyStats(
    IdlStruct, final=True, typename="rolling_bonxai_msgs::msg::dds_::QuickOccupancyStats_"
):
    """``rolling_bonxai_msgs/QuickOccupancyStats`` (memory in MiB)."""

    header: Header = field(default_factory=Header)
    total_memory_mib: t.float64 = 0.0
    grid_memory_mib: t.float64 = 0.0
    buffer_memory_mib: t.float64 = 0.0
    total_active_cells: t.uint64 = 0
    total_insertions: t.uint64 = 0
    hit_points_added: t.uint64 = 0
    miss_points_added: t.uint64 = 0
    has_data: bool = False


@dataclass
class RollingState(IdlStruct, final=True, typename="rolling_bonxai_msgs::msg::dds_::RollingState_"):
    """``rolling_bonxai_msgs/RollingState``: the transition manager state's name."""

    header: Header = field(default_factory=Header)
    state: str = ""
