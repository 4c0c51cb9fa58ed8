"""The node's ROS 2 interface as rosbags types: message definitions, topics, QoS, builders.

One place defines what the live node and the bag recorder publish, so both produce the
same bytes:

- :data:`MSG_DEFINITIONS` holds the ``rolling_bonxai_msgs`` message texts (SPEC C10.2) and
  :func:`typestore` returns a rosbags ROS 2 Jazzy typestore with them registered;
- :data:`OUTPUT_TOPICS` names each output topic with its message type and offered QoS
  (SPEC A13 / C10.1);
- the ``*_msg`` builders turn plain Python values into rosbags message objects that
  ``typestore().serialize_cdr`` accepts.

rosbags is the ``bag`` extra (the ``ros`` extra pulls it in too); it is imported when a
function here is first called, never at import time.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.errors import MissingExtraError
from rolling_bonxai.pipeline import outputs

__all__ = [
    "CHUNK_MARKER_NS",
    "MSG_DEFINITIONS",
    "OUTPUT_TOPICS",
    "Cube",
    "OutputTopic",
    "QosSpec",
    "chunk_stats_msg",
    "import_rosbags",
    "marker_array_msg",
    "new_message",
    "pointcloud2_msg",
    "quick_stats_msg",
    "rolling_state_msg",
    "stamp_msg",
    "typestore",
]

log = logging.getLogger(__name__)

_HEADER = "std_msgs/Header header\n"

MSG_DEFINITIONS: dict[str, str] = {
    "rolling_bonxai_msgs/msg/ChunkStats": (
        _HEADER
        + "# chunks in memory, and how many of them differ from their file\n"
        + "uint32 active_chunk_count\nuint32 dirty_chunk_count\nuint32 clean_chunk_count\n"
    ),
    "rolling_bonxai_msgs/msg/QuickOccupancyStats": (
        _HEADER
        + "# memory in MiB (1 MiB = 1048576 bytes)\n"
        + "float64 total_memory_mib\nfloat64 grid_memory_mib\nfloat64 buffer_memory_mib\n"
        + "uint64 total_active_cells\n"
        + "uint64 total_insertions\nuint64 hit_points_added\nuint64 miss_points_added\n"
        + "bool has_data\n"
    ),
    "rolling_bonxai_msgs/msg/RollingState": (
        _HEADER + "# transition manager state name, e.g. STABLE_SOURCE\nstring state\n"
    ),
}
"""``rolling_bonxai_msgs`` message definitions (ROS 2 ``.msg`` syntax), keyed by type name."""

CHUNK_MARKER_NS = "chunks"
"""Marker namespace of the chunk cubes."""

_INFINITE_SEC = 9223372036  # RMW_DURATION_INFINITE as ros2 bag records it
_INFINITE_NSEC = 854775807
_NUMPY_BASE = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "octet": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


@dataclass(frozen=True, slots=True)
class QosSpec:
    """The offered QoS of one publisher (the fields ``ros2 bag`` records).

    Attributes:
        depth: History depth (KEEP_LAST).
        reliable: RELIABLE when True, BEST_EFFORT otherwise.
        transient_local: TRANSIENT_LOCAL (latched) when True, VOLATILE otherwise.
    """

    depth: int
    reliable: bool = True
    transient_local: bool = False

    def to_rosbags(self) -> Any:
        """This profile as a ``rosbags.interfaces.Qos`` (infinite deadline/lifespan/lease)."""
        interfaces = import_rosbags("rosbags.interfaces")
        infinite = interfaces.QosTime(sec=_INFINITE_SEC, nsec=_INFINITE_NSEC)
        return interfaces.Qos(
            history=interfaces.QosHistory.KEEP_LAST,
            depth=self.depth,
            reliability=(
                interfaces.QosReliability.RELIABLE
                if self.reliable
                else interfaces.QosReliability.BEST_EFFORT
            ),
            durability=(
                interfaces.QosDurability.TRANSIENT_LOCAL
                if self.transient_local
                else interfaces.QosDurability.VOLATILE
            ),
            deadline=infinite,
            lifespan=infinite,
            liveliness=interfaces.QosLiveliness.AUTOMATIC,
            liveliness_lease_duration=infinite,
            avoid_ros_namespace_conventions=False,
        )


@dataclass(frozen=True, slots=True)
class OutputTopic:
    """One topic the node publishes.

    Attributes:
        name: Absolute topic name.
        msgtype: rosbags / ROS 2 type name, e.g. ``sensor_msgs/msg/PointCloud2``.
        qos: The publisher's QoS.
    """

    name: str
    msgtype: str
    qos: QosSpec


_OUTPUT_MSGTYPES = {
    outputs.TOPIC_OCCUPIED_VOXELS: "sensor_msgs/msg/PointCloud2",
    outputs.TOPIC_CHUNK_STATS: "rolling_bonxai_msgs/msg/ChunkStats",
    outputs.TOPIC_QUICK_STATS: "rolling_bonxai_msgs/msg/QuickOccupancyStats",
    outputs.TOPIC_CHUNK_MARKERS: "visualization_msgs/msg/MarkerArray",
    outputs.TOPIC_TRANSITION_STATE: "rolling_bonxai_msgs/msg/RollingState",
}


def _qos_spec(qos: outputs.OutputQos) -> QosSpec:
    return QosSpec(
        depth=qos.depth,
        reliable=qos.reliability is outputs.Reliability.RELIABLE,
        transient_local=qos.durability is outputs.Durability.TRANSIENT_LOCAL,
    )


OUTPUT_TOPICS: dict[str, OutputTopic] = {
    name: OutputTopic(name, _OUTPUT_MSGTYPES[name], _qos_spec(qos))
    for name, qos in outputs.TOPIC_QOS.items()
}
"""The node's output topics (SPEC C10.1), keyed by topic name."""


def import_rosbags(module: str) -> Any:
    """Import a rosbags module, or say which extra to install.

    Args:
        module: Dotted module name, e.g. ``"rosbags.highlevel"``.

    Returns:
        The module.

    Raises:
        MissingExtraError: rosbags is not installed; the message names the extra.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingExtraError(
            f"rosbags is not installed ({module} is needed for bags and ROS messages): "
            "install rolling-bonxai[bag]"
        ) from err


@functools.cache
def typestore() -> Any:
    """A rosbags ROS 2 Jazzy typestore with the ``rolling_bonxai_msgs`` types registered.

    The store is built once and shared: register nothing further into it.

    Returns:
        A ``rosbags.typesys.store.Typestore``.
    """
    typesys = import_rosbags("rosbags.typesys")
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name, text in MSG_DEFINITIONS.items():
        types.update(typesys.get_types_from_msg(text, name))
    store.register(types)
    return store


def _default_value(store: Any, node: tuple[Any, Any]) -> Any:
    """A zero value for one field description of ``store.fielddefs``."""
    kind, arg = node
    name = kind.name
    if name == "BASE":
        base = arg[0]
        if base == "string":
            return ""
        if base == "bool":
            return False
        return 0.0 if base.startswith("float") else 0
    if name == "NAME":
        return new_message(store, arg)
    sub, length = arg
    if sub[0].name == "BASE" and sub[1][0] in _NUMPY_BASE:
        size = length if name == "ARRAY" else 0
        return np.zeros(size, dtype=_NUMPY_BASE[sub[1][0]])
    if name == "ARRAY":
        return [_default_value(store, sub) for _ in range(length)]
    return []


def new_message(store: Any, msgtype: str, **fields: Any) -> Any:
    """A message of ``msgtype`` with every field zero/empty except ``fields``.

    Args:
        store: A rosbags typestore that knows ``msgtype``.
        msgtype: e.g. ``"visualization_msgs/msg/Marker"``.
        **fields: Field values to set (already of the right Python/rosbags type).

    Returns:
        The rosbags message object.

    Raises:
        ValueError: ``fields`` names a field that ``msgtype`` does not have.
    """
    _, fielddefs = store.fielddefs[msgtype]
    names = [n for n, _ in fielddefs]
    unknown = sorted(set(fields) - set(names))
    if unknown:
        raise ValueError(f"{msgtype} has no field(s) {unknown}; its fields are {names}")
    values = {n: fields[n] if n in fields else _default_value(store, node) for n, node in fielddefs}
    return store.types[msgtype](**values)


def stamp_msg(stamp_ns: int) -> Any:
    """``builtin_interfaces/msg/Time`` for a stamp in ns since the epoch (must be ≥ 0)."""
    if stamp_ns < 0:
        raise ValueError(f"stamp_ns must be >= 0, got {stamp_ns}")
    store = typestore()
    return store.types["builtin_interfaces/msg/Time"](
        sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)
    )


def _header(stamp_ns: int, frame_id: str) -> Any:
    return typestore().types["std_msgs/msg/Header"](stamp=stamp_msg(stamp_ns), frame_id=frame_id)


def chunk_stats_msg(stamp_ns: int, frame_id: str, active: int, dirty: int, clean: int) -> Any:
    """``rolling_bonxai_msgs/msg/ChunkStats``.

    Args:
        stamp_ns: Header stamp, ns since the epoch.
        frame_id: Header frame (the map frame).
        active: Chunks in memory.
        dirty: Active chunks that differ from their file.
        clean: Active chunks identical to their file.
    """
    return typestore().types["rolling_bonxai_msgs/msg/ChunkStats"](
        header=_header(stamp_ns, frame_id),
        active_chunk_count=int(active),
        dirty_chunk_count=int(dirty),
        clean_chunk_count=int(clean),
    )


def quick_stats_msg(
    stamp_ns: int,
    frame_id: str,
    *,
    total_memory_mib: float,
    grid_memory_mib: float,
    buffer_memory_mib: float,
    total_active_cells: int,
    total_insertions: int,
    hit_points_added: int,
    miss_points_added: int,
    has_data: bool,
) -> Any:
    """``rolling_bonxai_msgs/msg/QuickOccupancyStats`` (memory in MiB = bytes / 1048576).

    Args:
        stamp_ns: Header stamp, ns since the epoch.
        frame_id: Header frame (the map frame).
        total_memory_mib: Memory of the active chunks, MiB.
        grid_memory_mib: Of which the voxel grids, MiB.
        buffer_memory_mib: Of which scratch buffers, MiB.
        total_active_cells: Cells in the active chunks.
        total_insertions: Clouds inserted.
        hit_points_added: Hit updates applied.
        miss_points_added: Miss updates applied.
        has_data: Whether any cell exists.
    """
    return typestore().types["rolling_bonxai_msgs/msg/QuickOccupancyStats"](
        header=_header(stamp_ns, frame_id),
        total_memory_mib=float(total_memory_mib),
        grid_memory_mib=float(grid_memory_mib),
        buffer_memory_mib=float(buffer_memory_mib),
        total_active_cells=int(total_active_cells),
        total_insertions=int(total_insertions),
        hit_points_added=int(hit_points_added),
        miss_points_added=int(miss_points_added),
        has_data=bool(has_data),
    )


def rolling_state_msg(stamp_ns: int, frame_id: str, state: str) -> Any:
    """``rolling_bonxai_msgs/msg/RollingState`` carrying a transition state name."""
    return typestore().types["rolling_bonxai_msgs/msg/RollingState"](
        header=_header(stamp_ns, frame_id), state=str(state)
    )


Cube = tuple[int, Sequence[float] | NDArray[np.floating[Any]], float, Sequence[float]]
"""(marker id, centre xyz in metres in the header frame, edge length in metres, rgba 0..1)."""


def marker_array_msg(stamp_ns: int, frame_id: str, cubes: Sequence[Cube]) -> Any:
    """``visualization_msgs/msg/MarkerArray``: a DELETEALL, then one CUBE per entry.

    Every marker has namespace :data:`CHUNK_MARKER_NS`, orientation w = 1, no lifetime.

    Args:
        stamp_ns: Header stamp, ns since the epoch.
        frame_id: Header frame (the map frame).
        cubes: ``(id, (x, y, z), size_m, (r, g, b, a))`` per cube; the centre is in metres
            in ``frame_id``, colours in [0, 1].

    Returns:
        The MarkerArray, ``len(cubes) + 1`` markers.
    """
    store = typestore()
    types = store.types
    marker_type = types["visualization_msgs/msg/Marker"]
    header = _header(stamp_ns, frame_id)

    def pose(x: float, y: float, z: float) -> Any:
        return types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )

    markers = [
        new_message(
            store,
            "visualization_msgs/msg/Marker",
            header=header,
            ns=CHUNK_MARKER_NS,
            action=marker_type.DELETEALL,
            pose=pose(0.0, 0.0, 0.0),
        )
    ]
    for marker_id, center, size_m, rgba in cubes:
        x, y, z = (float(v) for v in center)
        r, g, b, a = (float(v) for v in rgba)
        size = float(size_m)
        markers.append(
            new_message(
                store,
                "visualization_msgs/msg/Marker",
                header=header,
                ns=CHUNK_MARKER_NS,
                id=int(marker_id),
                type=marker_type.CUBE,
                action=marker_type.ADD,
                pose=pose(x, y, z),
                scale=types["geometry_msgs/msg/Vector3"](x=size, y=size, z=size),
                color=types["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a),
            )
        )
    return types["visualization_msgs/msg/MarkerArray"](markers=markers)


def pointcloud2_msg(cloud: Any) -> Any:
    """``sensor_msgs/msg/PointCloud2`` from a plain cloud.

    Args:
        cloud: A plain ``rolling_bonxai.adapters.pointcloud2.PointCloud2`` (or anything
            with its attributes), e.g. from ``encode_xyzrgb``; its ``data`` is viewed as
            uint8 without a copy where it is contiguous.

    Returns:
        The rosbags message.
    """
    store = typestore()
    types = store.types
    field_type = types["sensor_msgs/msg/PointField"]
    fields = [
        field_type(name=f.name, offset=int(f.offset), datatype=int(f.datatype), count=int(f.count))
        for f in cloud.fields
    ]
    raw = cloud.data
    if isinstance(raw, np.ndarray):
        data = np.ascontiguousarray(raw).view(np.uint8).reshape(-1)
    else:
        data = np.frombuffer(raw, dtype=np.uint8)
    return types["sensor_msgs/msg/PointCloud2"](
        header=_header(cloud.stamp_ns, cloud.frame_id),
        height=int(cloud.height),
        width=int(cloud.width),
        fields=fields,
        is_bigendian=bool(cloud.is_bigendian),
        point_step=int(cloud.point_step),
        row_step=int(cloud.row_step),
        data=data,
        is_dense=bool(cloud.is_dense),
    )
