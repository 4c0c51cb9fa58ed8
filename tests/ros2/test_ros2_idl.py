"""The IDL classes against the ROS definitions: fields, CDR decoded by rosbags, the bag writer."""

from __future__ import annotations

import dataclasses
import functools
import sys
import typing
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("cyclonedds", reason="the ros extra is not installed (rolling-bonxai[ros])")
pytest.importorskip("rosbags", reason="the ros extra is not installed (rolling-bonxai[ros])")

from rolling_bonxai.adapters.ros2 import convert, idl
from rolling_bonxai.adapters.ros2.live import CloudMailbox, RateLimitedLog
from rolling_bonxai.adapters.ros2.node import domain_id_from_env
from rolling_bonxai.adapters.ros2.wire import (
    service_topics,
    topic_name,
    type_hash,
    user_data,
)
from rolling_bonxai.errors import ConfigError
from rolling_bonxai.pipeline.outputs import (
    ChunkBox,
    ChunkMarkersOut,
    ChunkStatsOut,
    OccupiedVoxelsOut,
    QuickStatsOut,
    RollingStateOut,
)

_BASE = {
    "bool": "bool",
    "string": "str",
    "float32": "float32",
    "float64": "float64",
    "uint8": "uint8",
    "uint32": "uint32",
    "uint64": "uint64",
    "int32": "int32",
}


@functools.cache
def _store() -> Any:
    from rolling_bonxai.adapters.ros_interfaces import typestore

    return typestore()


def _msg_fields(text: str) -> list[tuple[str, str]]:
    """(type, name) of each field of a .msg text (comments and blank lines skipped)."""
    fields = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            kind, name = line.split()[:2]
            fields.append((kind, name))
    return fields


def _idl_kind(annotation: Any) -> str:
    if annotation is bool:
        return "bool"
    if annotation is str:
        return "str"
    if isinstance(annotation, type):
        return annotation.__name__
    return str(typing.get_args(annotation)[1])


def test_rolling_bonxai_msgs_idl_fields_equal_the_msg_definitions() -> None:
    from rolling_bonxai.adapters.ros_interfaces import MSG_DEFINITIONS

    classes = {
        "rolling_bonxai_msgs/msg/ChunkStats": idl.ChunkStats,
        "rolling_bonxai_msgs/msg/QuickOccupancyStats": idl.QuickOccupancyStats,
        "rolling_bonxai_msgs/msg/RollingState": idl.RollingState,
    }
    assert set(classes) == set(MSG_DEFINITIONS)
    for name, cls in classes.items():
        assert idl.ros_type_name(cls) == name
        hints = typing.get_type_hints(cls, include_extras=True)
        idl_fields = [(_idl_kind(hints[f]), f) for f in cls.__dataclass_fields__]
        want = [
            ("Header" if kind == "std_msgs/Header" else _BASE[kind], field)
            for kind, field in _msg_fields(MSG_DEFINITIONS[name])
        ]
        assert idl_fields == want, name


def _assert_same(ours: Any, theirs: Any, path: str = "msg") -> None:
    """An IDL object equals a rosbags message field by field (arrays by value)."""
    if hasattr(theirs, "__msgtype__"):
        names = [name for name, _ in _store().fielddefs[theirs.__msgtype__][1]]
        assert names == [f.name for f in dataclasses.fields(ours)], path
        for name in names:
            _assert_same(getattr(ours, name), getattr(theirs, name), f"{path}.{name}")
    elif isinstance(theirs, np.ndarray):
        mine = np.frombuffer(ours, np.uint8) if isinstance(ours, bytes) else np.asarray(ours)
        assert np.array_equal(mine, theirs), path
    elif isinstance(theirs, list):
        assert len(ours) == len(theirs), path
        for i, (a, b) in enumerate(zip(ours, theirs, strict=True)):
            _assert_same(a, b, f"{path}[{i}]")
    elif isinstance(theirs, float):  # float32 members come back widened from float32
        assert ours == theirs or float(np.float32(ours)) == theirs, path
    else:
        assert ours == theirs, path


def _samples() -> list[Any]:
    from rolling_bonxai.adapters.pointcloud2 import encode_xyzrgb

    points = np.array([[0.5, -1.25, 2.0], [3.0, 4.5, -0.75]], dtype=np.float32)
    rgb = np.array([[255, 0, 10], [1, 2, 3]], dtype=np.uint8)
    cloud = convert.pointcloud2_idl(
        encode_xyzrgb(points, rgb, frame_id="map", stamp_ns=12_000_000_345)
    )
    boxes = (
        ChunkBox((0, 0, 0), (0.8, 0.8, 0.8), 1.6, "dirty"),
        ChunkBox((-1, 2, 0), (-0.8, 4.0, 0.8), 1.6, "pending"),
    )
    markers = convert.message_of(ChunkMarkersOut(7, "map", boxes))
    tf = idl.TFMessage(
        transforms=[
            idl.TransformStamped(
                header=convert.header(5_000_000_001, "odom"),
                child_frame_id="base_link",
                transform=idl.Transform(
                    translation=idl.Vector3(x=1.0, y=-2.0, z=0.5),
                    rotation=idl.Quaternion(x=0.0, y=0.0, z=0.6, w=0.8),
                ),
            )
        ]
    )
    discovery = idl.ParticipantEntitiesInfo(
        gid=idl.Gid(data=list(range(16))),
        node_entities_info_seq=[
            idl.NodeEntitiesInfo(
                node_namespace="/",
                node_name="rolling_bonxai_server_node",
                reader_gid_seq=[idl.Gid(data=[7] * 16)],
                writer_gid_seq=[idl.Gid(data=[9] * 16), idl.Gid(data=list(range(16, 32)))],
            )
        ],
    )
    return [
        cloud,
        markers,
        tf,
        discovery,
        idl.Empty(),
        convert.message_of(ChunkStatsOut(1, "map", 3, 2, 1)),
        convert.message_of(QuickStatsOut(2, "map", 1.5, 1.25, 0.25, 10, 20, 30, 40, True)),
        convert.message_of(RollingStateOut(3, "map", "STABLE_SOURCE")),
    ]


def test_cdr_decodes_equal_with_rosbags_both_ways() -> None:
    store = _store()
    for message in _samples():
        name = idl.ros_type_name(type(message))
        theirs = store.deserialize_cdr(message.serialize(), name)
        _assert_same(message, theirs, name)
        back = type(message).deserialize(store.serialize_cdr(theirs, name))
        _assert_same(back, theirs, name)


def test_outputs_are_the_messages_the_bag_writer_builds() -> None:
    from rolling_bonxai.adapters import ros_interfaces as ri

    store = _store()
    boxes = (ChunkBox((0, 0, 0), (0.8, 0.8, 0.8), 1.6, "clean"),)
    ours = convert.message_of(ChunkMarkersOut(9_000_000_000, "map", boxes))
    cubes = [(0, boxes[0].center_m, 1.6, boxes[0].rgba)]
    _assert_same(ours, ri.marker_array_msg(9_000_000_000, "map", cubes))
    ours = convert.message_of(ChunkStatsOut(5, "map", 4, 3, 1))
    _assert_same(ours, ri.chunk_stats_msg(5, "map", 4, 3, 1))
    assert store.hash_rihs01("rolling_bonxai_msgs/msg/ChunkStats") == type_hash(
        "rolling_bonxai_msgs/msg/ChunkStats"
    )


def test_occupied_voxels_message_decodes_to_the_voxel_centres() -> None:
    from rolling_bonxai.adapters.pointcloud2 import decode_xyz, from_ros_message

    points = np.array([[0.05, 0.15, 0.25], [1.05, -0.95, 0.05]], dtype=np.float32)
    rgb = np.zeros((2, 3), dtype=np.uint8)
    message = convert.message_of(OccupiedVoxelsOut(1, "map", points, rgb))
    decoded = idl.PointCloud2.deserialize(message.serialize())
    assert decoded.header.frame_id == "map"
    np.testing.assert_array_equal(decode_xyz(from_ros_message(decoded)), points)


_FALLBACK_SCRIPT = """
import numpy as np
from rolling_bonxai.adapters.ros2 import idl
from rolling_bonxai.adapters.ros_interfaces import typestore
assert idl.BYTES_FAST_PATH is {fast}
data = bytes(range(256)) * 3
payload = data if {fast} else list(data)
message = idl.PointCloud2(width=3, point_step=256, row_step=768, data=payload)
theirs = typestore().deserialize_cdr(message.serialize(), "sensor_msgs/msg/PointCloud2")
assert bytes(theirs.data) == data
back = idl.PointCloud2.deserialize(message.serialize())
assert bytes(back.data) == data
from cyclonedds.domain import DomainParticipant
from cyclonedds.topic import Topic
dp = DomainParticipant(0)
for cls in (idl.PointCloud2, idl.MarkerArray, idl.TFMessage, idl.ParticipantEntitiesInfo):
    Topic(dp, "rt/check_" + cls.__name__, cls)
print("ok")
"""


@pytest.mark.parametrize("fast", [True, False], ids=["bytes-fast-path", "sequence-fallback"])
def test_uint8_fast_path_and_fallback_build_topics_and_round_trip(
    fast: bool, netns: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    script = tmp_path / "check.py"
    script.write_text(_FALLBACK_SCRIPT.format(fast=fast))
    monkeypatch.setenv(idl.SLOW_PATH_ENV, "" if fast else "1")
    proc = netns.run([sys.executable, str(script)], timeout_s=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip() == "ok"


def test_ros_names_and_type_hashes() -> None:
    assert topic_name("/rolling_bonxai/occupied_voxels") == "rt/rolling_bonxai/occupied_voxels"
    assert topic_name("points") == "rt/points"
    assert service_topics("/rolling_bonxai/clean_memory") == (
        "rq/rolling_bonxai/clean_memoryRequest",
        "rr/rolling_bonxai/clean_memoryReply",
    )
    with pytest.raises(ValueError, match="empty"):
        topic_name("/")
    assert idl.PointCloud2.__idl_typename__ == "sensor_msgs::msg::dds_::PointCloud2_"
    digest = type_hash("sensor_msgs/msg/PointCloud2")
    assert digest is not None and digest.startswith("RIHS01_9198cabf")
    assert user_data("sensor_msgs/msg/PointCloud2") == f"typehash={digest};".encode()
    assert type_hash("std_srvs/srv/Trigger") is None


def test_ros_domain_id_is_read_and_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    assert domain_id_from_env() == 0
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    assert domain_id_from_env() == 42
    for bad in ("x", "300"):
        monkeypatch.setenv("ROS_DOMAIN_ID", bad)
        with pytest.raises(ConfigError, match="ROS_DOMAIN_ID"):
            domain_id_from_env()


def test_mailbox_keeps_the_newest_cloud_and_reports_drops() -> None:
    box = CloudMailbox()
    assert box.take(0.0) is None
    assert box.put(("a", 1)) is False
    assert box.put(("b", 2)) is True
    assert box.put(("c", 3)) is True
    assert box.take(0.0) == ("c", 3)
    assert box.take(0.0) is None


def test_rate_limited_log_suppresses_repeats(caplog: pytest.LogCaptureFixture) -> None:
    import logging

    limited = RateLimitedLog(logging.getLogger("rb.test"), period_s=3600.0)
    with caplog.at_level(logging.WARNING, logger="rb.test"):
        assert limited.warning("bad", "first") is True
        assert limited.warning("bad", "second") is False
        assert limited.warning("other", "third") is True
    assert [r.getMessage() for r in caplog.records] == ["first", "third"]
