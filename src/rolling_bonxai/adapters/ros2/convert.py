"""Server outputs → ROS 2 IDL messages, and the stamp/pose helpers both directions need.

The messages carry exactly what the bag recorder writes for the same outputs
(``rolling_bonxai.adapters.ros_interfaces``): occupied voxels as an ``x, y, z, rgb``
PointCloud2, chunk boxes as a DELETEALL marker followed by one CUBE per chunk (namespace
``chunks``, ids 0..n-1), and the three ``rolling_bonxai_msgs`` statistics.
"""

from __future__ import annotations

from typing import Any, Final

from rolling_bonxai.adapters.ros2 import idl
from rolling_bonxai.adapters.ros_interfaces import CHUNK_MARKER_NS
from rolling_bonxai.pipeline.outputs import (
    ChunkMarkersOut,
    ChunkStatsOut,
    OccupiedVoxelsOut,
    Output,
    QuickStatsOut,
    RollingStateOut,
)

__all__ = [
    "CHUNK_MARKER_NS",
    "OUTPUT_TYPES",
    "header",
    "message_of",
    "pointcloud2_idl",
    "stamp_ns_of",
    "time_msg",
]

_CUBE: Final = 1
_ADD: Final = 0
_DELETEALL: Final = 3

OUTPUT_TYPES: Final[dict[type, type]] = {
    OccupiedVoxelsOut: idl.PointCloud2,
    ChunkMarkersOut: idl.MarkerArray,
    ChunkStatsOut: idl.ChunkStats,
    QuickStatsOut: idl.QuickOccupancyStats,
    RollingStateOut: idl.RollingState,
}
"""The IDL message class each output type is published as."""


def time_msg(stamp_ns: int) -> idl.Time:
    """``builtin_interfaces/Time`` of a stamp in ns (negative stamps are clamped to 0)."""
    stamp = max(int(stamp_ns), 0)
    return idl.Time(sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000)


def stamp_ns_of(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time``-shaped object."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header(stamp_ns: int, frame_id: str) -> idl.Header:
    """``std_msgs/Header``."""
    return idl.Header(stamp=time_msg(stamp_ns), frame_id=frame_id)


def _u8(data: Any) -> Any:
    """A uint8[] member value: bytes on the fast path, else a list of ints."""
    raw = bytes(memoryview(data).cast("B")) if not isinstance(data, bytes) else data
    return raw if idl.BYTES_FAST_PATH else list(raw)


def pointcloud2_idl(cloud: Any) -> idl.PointCloud2:
    """IDL PointCloud2 of a plain ``adapters.pointcloud2.PointCloud2``."""
    return idl.PointCloud2(
        header=header(cloud.stamp_ns, cloud.frame_id),
        height=int(cloud.height),
        width=int(cloud.width),
        fields=[
            idl.PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
            for f in cloud.fields
        ],
        is_bigendian=bool(cloud.is_bigendian),
        point_step=int(cloud.point_step),
        row_step=int(cloud.row_step),
        data=_u8(cloud.data),
        is_dense=bool(cloud.is_dense),
    )


def _occupied(out: OccupiedVoxelsOut) -> idl.PointCloud2:
    from rolling_bonxai.adapters.pointcloud2 import encode_xyzrgb

    cloud = encode_xyzrgb(out.points_m, out.rgb, frame_id=out.frame_id, stamp_ns=out.stamp_ns)
    return pointcloud2_idl(cloud)


def _markers(out: ChunkMarkersOut) -> idl.MarkerArray:
    head = header(out.stamp_ns, out.frame_id)
    markers = [idl.Marker(header=head, ns=CHUNK_MARKER_NS, action=_DELETEALL)]
    for marker_id, box in enumerate(out.boxes):
        x, y, z = box.center_m
        r, g, b, a = box.rgba
        size = float(box.size_m)
        markers.append(
            idl.Marker(
                header=head,
                ns=CHUNK_MARKER_NS,
                id=marker_id,
                type=_CUBE,
                action=_ADD,
                pose=idl.Pose(position=idl.Point(x=float(x), y=float(y), z=float(z))),
                scale=idl.Vector3(x=size, y=size, z=size),
                color=idl.ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a)),
            )
        )
    return idl.MarkerArray(markers=markers)


def message_of(output: Output) -> Any:
    """The IDL message an output is published as (:data:`OUTPUT_TYPES`)."""
    if isinstance(output, OccupiedVoxelsOut):
        return _occupied(output)
    if isinstance(output, ChunkMarkersOut):
        return _markers(output)
    head = header(output.stamp_ns, output.frame_id)
    if isinstance(output, ChunkStatsOut):
        return idl.ChunkStats(
            header=head,
            active_chunk_count=output.active_chunk_count,
            dirty_chunk_count=output.dirty_chunk_count,
            clean_chunk_count=output.clean_chunk_count,
        )
    if isinstance(output, QuickStatsOut):
        return idl.QuickOccupancyStats(
            header=head,
            total_memory_mib=output.total_memory_mib,
            grid_memory_mib=output.grid_memory_mib,
            buffer_memory_mib=output.buffer_memory_mib,
            total_active_cells=output.total_active_cells,
            total_insertions=output.total_insertions,
            hit_points_added=output.hit_points_added,
            miss_points_added=output.miss_points_added,
            has_data=output.has_data,
        )
    return idl.RollingState(header=head, state=output.state)
