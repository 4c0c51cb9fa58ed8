"""The ROS 2 interface module: message definitions, topics and QoS, and the builders."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rolling_bonxai.adapters import ros_interfaces as ri
from tests.conftest import SHARED


def _fields(text: str) -> list[tuple[str, str]]:
    """``(type, name)`` of each field line of a .msg text, comments and blanks dropped."""
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            typ, name = line.split()[:2]
            out.append((typ, name))
    return out


@pytest.mark.parametrize("name", sorted(ri.MSG_DEFINITIONS))
def test_definitions_match_the_original_msg_files(name: str) -> None:
    seed = SHARED / "seed" / f"{name.rsplit('/', 1)[1]}.msg"
    if not seed.is_file():
        pytest.skip(f"{seed} is not here")
    assert _fields(ri.MSG_DEFINITIONS[name]) == _fields(seed.read_text())


def test_typestore_knows_the_custom_and_standard_types() -> None:
    store = ri.typestore()
    assert store is ri.typestore()
    for name in [*ri.MSG_DEFINITIONS, *(t.msgtype for t in ri.OUTPUT_TOPICS.values())]:
        assert name in store.types
        assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", store.hash_rihs01(name))
    # the embedded definition a bag carries names every field
    msgdef, _ = store.generate_msgdef("rolling_bonxai_msgs/msg/QuickOccupancyStats", ros_version=2)
    assert "uint64 miss_points_added" in msgdef
    assert "MSG: std_msgs/Header" in msgdef


def test_output_topics_and_qos_follow_the_original() -> None:
    topics = ri.OUTPUT_TOPICS
    assert sorted(topics) == [
        "/rolling_bonxai/chunk_markers",
        "/rolling_bonxai/chunk_stats",
        "/rolling_bonxai/occupied_voxels",
        "/rolling_bonxai/quick_occupancy_stats",
        "/rolling_bonxai/transition_state",
    ]
    voxels = topics["/rolling_bonxai/occupied_voxels"]
    assert voxels.msgtype == "sensor_msgs/msg/PointCloud2"
    assert voxels.qos == ri.QosSpec(depth=1, reliable=True, transient_local=True)
    assert topics["/rolling_bonxai/chunk_markers"].qos == ri.QosSpec(depth=1)
    assert topics["/rolling_bonxai/chunk_markers"].msgtype == "visualization_msgs/msg/MarkerArray"
    for name in ("chunk_stats", "quick_occupancy_stats", "transition_state"):
        assert topics[f"/rolling_bonxai/{name}"].qos == ri.QosSpec(depth=10)
    qos = voxels.qos.to_rosbags()
    assert (qos.depth, qos.durability.name, qos.reliability.name) == (
        1,
        "TRANSIENT_LOCAL",
        "RELIABLE",
    )


def _roundtrip(msg: Any) -> Any:
    store = ri.typestore()
    return store.deserialize_cdr(store.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)


def test_stats_builders_round_trip_through_cdr() -> None:
    stamp = 1_700_000_123_456_789_012
    chunk = _roundtrip(ri.chunk_stats_msg(stamp, "map", 12, 5, 7))
    assert (chunk.header.stamp.sec, chunk.header.stamp.nanosec) == (1_700_000_123, 456_789_012)
    assert (chunk.active_chunk_count, chunk.dirty_chunk_count, chunk.clean_chunk_count) == (
        12,
        5,
        7,
    )
    quick = _roundtrip(
        ri.quick_stats_msg(
            stamp,
            "odom",
            total_memory_mib=3.5,
            grid_memory_mib=3.0,
            buffer_memory_mib=0.5,
            total_active_cells=2**33,
            total_insertions=4,
            hit_points_added=5,
            miss_points_added=6,
            has_data=True,
        )
    )
    assert quick.header.frame_id == "odom"
    assert (quick.total_memory_mib, quick.total_active_cells, quick.has_data) == (3.5, 2**33, True)
    state = _roundtrip(ri.rolling_state_msg(stamp, "map", "HYSTERESIS_SOURCE"))
    assert state.state == "HYSTERESIS_SOURCE"


def test_marker_array_is_deleteall_then_one_cube_per_chunk() -> None:
    cubes: list[ri.Cube] = [
        (0, (1.0, 2.0, 3.0), 2.0, (0.0, 1.0, 0.0, 0.15)),
        (1, np.array([-1.0, 0.0, 1.0]), 2.0, (0.0, 0.0, 1.0, 0.15)),
        (2, (5.0, 5.0, 5.0), 2.0, (0.5, 0.5, 0.5, 0.15)),
    ]
    msg = _roundtrip(ri.marker_array_msg(10, "map", cubes))
    first, *rest = msg.markers
    assert (first.action, first.ns, first.header.frame_id) == (3, "chunks", "map")
    assert [m.id for m in rest] == [0, 1, 2]
    for marker, (_, center, size, rgba) in zip(rest, cubes, strict=True):
        assert (marker.type, marker.action, marker.ns) == (1, 0, "chunks")
        p = marker.pose.position
        assert (p.x, p.y, p.z) == tuple(float(c) for c in center)
        q = marker.pose.orientation
        assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 1.0)
        assert (marker.scale.x, marker.scale.y, marker.scale.z) == (size, size, size)
        c = marker.color
        np.testing.assert_allclose([c.r, c.g, c.b, c.a], rgba, rtol=1e-6)
        assert (marker.lifetime.sec, marker.lifetime.nanosec) == (0, 0)
    assert len(_roundtrip(ri.marker_array_msg(10, "map", [])).markers) == 1


def test_pointcloud2_builder_from_the_plain_cloud() -> None:
    pc2 = pytest.importorskip("rolling_bonxai.adapters.pointcloud2")
    points = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0], [6.0, 7.0, 8.0]], dtype=np.float32)
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], dtype=np.uint8)
    plain = pc2.encode_xyzrgb(points, rgb, frame_id="map", stamp_ns=42)
    msg = _roundtrip(ri.pointcloud2_msg(plain))
    assert (msg.header.frame_id, msg.header.stamp.nanosec) == ("map", 42)
    back = pc2.decode_xyz(pc2.from_ros_message(msg))
    np.testing.assert_array_equal(back, points.astype(back.dtype))


def test_pointcloud2_builder_copies_layout_and_bytes() -> None:
    # any object with the plain cloud's attributes works; here a frozen dataclass of our own
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Field:
        name: str
        offset: int
        datatype: int
        count: int = 1

    @dataclass(frozen=True)
    class Cloud:
        frame_id: str
        stamp_ns: int
        height: int
        width: int
        fields: tuple[Field, ...]
        is_bigendian: bool
        point_step: int
        row_step: int
        data: Any
        is_dense: bool = False

    xyz = np.arange(12, dtype=">f4").reshape(2, 6)  # 2 rows, x y z + 12 bytes of padding
    cloud = Cloud(
        "lidar",
        3_000_000_001,
        1,
        2,
        (Field("x", 0, 7), Field("y", 4, 7), Field("z", 8, 7)),
        True,
        24,
        48,
        xyz.tobytes(),
        True,
    )
    msg = _roundtrip(ri.pointcloud2_msg(cloud))
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (3, 1)
    assert (msg.width, msg.point_step, msg.row_step, msg.is_bigendian) == (2, 24, 48, True)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("x", 0, 7, 1),
        ("y", 4, 7, 1),
        ("z", 8, 7, 1),
    ]
    assert bytes(msg.data) == xyz.tobytes()
    as_array = ri.pointcloud2_msg(Cloud(**{**cloud.__dict__, "data": xyz.view(np.uint8)}))
    assert bytes(as_array.data) == xyz.tobytes()


def test_new_message_fills_defaults_and_rejects_unknown_fields() -> None:
    store = ri.typestore()
    marker = ri.new_message(store, "visualization_msgs/msg/Marker", id=4)
    assert (marker.id, marker.ns, marker.points, marker.texture.data.dtype) == (4, "", [], np.uint8)
    _roundtrip(marker)
    with pytest.raises(ValueError, match="has no field"):
        ri.new_message(store, "visualization_msgs/msg/Marker", colour=1)
    with pytest.raises(ValueError, match="stamp_ns must be >= 0"):
        ri.stamp_msg(-1)
