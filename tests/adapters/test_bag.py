"""BagSource reads real bags written by rosbags; OutputBagWriter's MCAP reads back elsewhere."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rolling_bonxai.adapters import ros_interfaces as ri
from rolling_bonxai.adapters.bag import (
    BagMessage,
    BagReadError,
    BagSource,
    BagTopicError,
    OutputBagWriter,
)
from rolling_bonxai.errors import BagError, RollingBonxaiError
from tests.bagutil import CLOUD_DTYPE, FORMATS, BagScene, make_scene, truncate, write_bag

Summary = tuple[Any, ...]


def _stamp(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def summarize(msg: BagMessage) -> Summary:
    """Everything a mapper reads of a message, as plain values (no ROS 1 ``seq``)."""
    m = msg.message
    if msg.topic in ("/tf", "/tf_static"):
        transforms = tuple(
            (
                t.header.frame_id,
                t.child_frame_id,
                _stamp(t.header),
                (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z),
                (
                    t.transform.rotation.x,
                    t.transform.rotation.y,
                    t.transform.rotation.z,
                    t.transform.rotation.w,
                ),
            )
            for t in m.transforms
        )
        return (msg.topic, msg.stamp_ns, transforms)
    fields = tuple((f.name, f.offset, f.datatype, f.count) for f in m.fields)
    return (
        msg.topic,
        msg.stamp_ns,
        m.header.frame_id,
        _stamp(m.header),
        m.width,
        m.height,
        m.point_step,
        fields,
        bytes(m.data),
    )


def expected(scene: BagScene, start: int = 0) -> list[Summary]:
    """What BagSource must yield for ``scene``: /tf_static first, then /tf and clouds."""
    out: list[Summary] = []
    s = scene.static
    out.append(
        (
            "/tf_static",
            s.stamp_ns,
            ((s.parent, s.child, s.stamp_ns, s.translation, s.rotation_xyzw),),
        )
    )
    for log_ns, topic, i in scene.timeline():
        if topic == "/tf":
            p = scene.poses[i]
            out.append(
                ("/tf", log_ns, ((p.parent, p.child, p.stamp_ns, p.translation, p.rotation_xyzw),))
            )
        elif topic == scene.cloud_topic and i >= start:
            records = np.zeros(len(scene.clouds[i]), dtype=CLOUD_DTYPE)
            for j, name in enumerate(("x", "y", "z", "intensity")):
                records[name] = scene.clouds[i][:, j]
            fields = tuple((n, 4 * j, 7, 1) for j, n in enumerate(("x", "y", "z", "intensity")))
            out.append(
                (
                    topic,
                    log_ns,
                    scene.sensor_frame,
                    scene.cloud_stamps_ns[i],
                    len(records),
                    1,
                    16,
                    fields,
                    records.tobytes(),
                )
            )
    return out


def read_all(paths: list[Path], topic: str | None = "/points", start: int = 0) -> list[Summary]:
    with BagSource(paths, topic) as source:
        return [summarize(m) for m in source.messages(start=start)]


@pytest.fixture(scope="module")
def scene() -> BagScene:
    return make_scene(n_clouds=5, points=30, other_clouds={"/os/points": 2})


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_reads_back_the_scene_in_order(
    tmp_path: Path, scene: BagScene, fmt: str
) -> None:
    path = write_bag(tmp_path / "run", scene, fmt)
    got = read_all([path])
    assert got == expected(scene)
    with BagSource([path], "/points") as source:
        assert source.cloud_count() == 5
        assert source.cloud_topics() == ["/points", "/os/points"]
        assert source.topics()["/tf"].count == 10
        first, last = source.time_range_ns()
        assert first == scene.static.stamp_ns
        assert last >= scene.cloud_log_ns[-1]


def test_several_bags_of_mixed_formats_merge_in_log_time_order(
    tmp_path: Path, scene: BagScene
) -> None:
    tf_bag = write_bag(tmp_path / "tf", scene, "ros1", topics=["/tf", "/tf_static"])
    clouds = write_bag(tmp_path / "clouds", scene, "mcap", topics=["/points"])
    assert read_all([clouds, tf_bag]) == expected(scene)
    assert read_all([tf_bag, clouds]) == expected(scene)


def test_bags_split_in_time_merge_back(tmp_path: Path) -> None:
    early = make_scene(n_clouds=3, points=10, seed=1)
    late = make_scene(n_clouds=3, points=10, seed=2, start_ns=early.cloud_log_ns[-1] + 1)
    a = write_bag(tmp_path / "a", early, "ros2_sqlite3")
    b = write_bag(tmp_path / "b", late, "ros2_mcap")
    got = read_all([b, a])
    # both statics first, then the two runs one after the other
    assert [g[0] for g in got[:2]] == ["/tf_static", "/tf_static"]
    assert got[2:] == expected(early)[1:] + expected(late)[1:]
    stamps = [g[1] for g in got[2:]]
    assert stamps == sorted(stamps)


@pytest.mark.parametrize("fmt", ["ros1", "ros2_mcap"])
def test_start_skips_clouds_but_keeps_every_tf(tmp_path: Path, scene: BagScene, fmt: str) -> None:
    path = write_bag(tmp_path / "run", scene, fmt)
    assert read_all([path], start=3) == expected(scene, start=3)
    only_tf = read_all([path], start=99)
    assert {g[0] for g in only_tf} == {"/tf", "/tf_static"}
    assert len(only_tf) == 11
    with BagSource([path], "/points") as source, pytest.raises(ValueError, match="start"):
        source.messages(start=-1)


def test_tf_wait_holds_clouds_behind_the_tf_logged_just_after_them(tmp_path: Path) -> None:
    # clouds logged 30 ms before their header stamp: the pose at the stamp comes later
    scene = make_scene(n_clouds=4, points=5, latency_ns=-30_000_000)
    path = write_bag(tmp_path / "early", scene, "ros2_mcap")

    def order(wait_ns: int) -> list[tuple[str, int]]:
        with BagSource([path], "/points") as source:
            return [(m.topic, m.stamp_ns) for m in source.messages(tf_wait_ns=wait_ns)]

    plain = order(0)
    assert plain == [(g[0], g[1]) for g in expected(scene)]
    held = order(50_000_000)
    assert sorted(held) == sorted(plain)
    for i, stamp in enumerate(scene.cloud_stamps_ns):
        cloud_at = held.index(("/points", scene.cloud_log_ns[i]))
        pose_at = held.index(("/tf", stamp))
        assert pose_at < cloud_at  # the pose at the cloud's stamp is there before the cloud
        assert plain.index(("/tf", stamp)) > plain.index(("/points", scene.cloud_log_ns[i]))
    clouds = [t for t in held if t[0] == "/points"]
    assert clouds == sorted(clouds)
    # a short wait does not reach the pose 30 ms later
    assert order(10_000_000) == plain
    with BagSource([path], "/points") as source, pytest.raises(ValueError, match="tf_wait_ns"):
        source.messages(tf_wait_ns=-1)


def test_wrong_topic_lists_the_pointcloud2_topics(tmp_path: Path) -> None:
    scene = make_scene(n_clouds=4, points=5, other_clouds={"/os/points": 2})
    a = write_bag(tmp_path / "a", scene, "ros1")
    b = write_bag(tmp_path / "b", scene, "mcap")
    with pytest.raises(BagTopicError) as info:
        BagSource([a, b], "/velodyne_points")
    text = str(info.value)
    assert text == (
        "no topic '/velodyne_points' in a.bag, b.mcap; "
        "PointCloud2 topics there: /points (8 msgs), /os/points (4 msgs)"
    )
    assert isinstance(info.value, RollingBonxaiError)
    with pytest.raises(BagTopicError, match=r"'/tf' in a.bag is tf2_msgs/msg/TFMessage, not"):
        BagSource([a], "/tf")
    with pytest.raises(BagTopicError, match=r"several PointCloud2 topics in a.bag: /points"):
        BagSource([a], None)


def test_without_topic_the_only_cloud_topic_is_taken(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "run", make_scene(n_clouds=2, points=5), "ros2_sqlite3")
    with BagSource([path], None) as source:
        assert source.cloud_topic == "/points"


def test_no_cloud_topic_at_all_says_so(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "tf", make_scene(2, 5), "mcap", topics=["/tf"])
    with pytest.raises(BagTopicError, match=r"no PointCloud2 topic in tf.mcap; topics there: /tf"):
        BagSource([path], None)
    with pytest.raises(BagTopicError, match="there is no PointCloud2 topic there"):
        BagSource([path], "/points")


def _drain(paths: list[Path]) -> int:
    with BagSource(paths, "/points") as source:
        return sum(1 for _ in source.messages())


@pytest.mark.parametrize("fmt", FORMATS)
def test_truncated_bag_gives_bag_read_error_naming_the_file(tmp_path: Path, fmt: str) -> None:
    path = write_bag(tmp_path / "cut", make_scene(n_clouds=12, points=200), fmt)
    truncate(path, keep=0.5)
    with pytest.raises(BagReadError, match=path.name) as info:
        _drain([path])
    assert "truncated or damaged" in str(info.value) or info.value.recoverable


def test_missing_path_and_non_bag_file(tmp_path: Path) -> None:
    with pytest.raises(BagReadError, match=r"nothing\.bag: no such file or folder"):
        BagSource([tmp_path / "nothing.bag"], None)
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(BagReadError, match=r"notes\.txt: not a bag"):
        BagSource([text], None)
    with pytest.raises(ValueError, match="at least one"):
        BagSource([], None)
    folder = tmp_path / "folder"
    folder.mkdir()
    with pytest.raises(BagReadError, match=r"folder: not a ROS 2 bag folder \(no metadata"):
        BagSource([folder], None)
    for name in ("garbage.bag", "garbage.mcap", "garbage.db3"):
        (tmp_path / name).write_bytes(b"not a bag at all" * 64)
        with pytest.raises(BagReadError, match=rf"{name}: cannot open: .*truncated or damaged"):
            BagSource([tmp_path / name], None)
    good = write_bag(tmp_path / "good", make_scene(2, 5), "mcap")
    with pytest.raises(BagReadError, match=r"garbage\.bag"):  # one bad path among good ones
        BagSource([good, tmp_path / "garbage.bag"], None)


@pytest.mark.parametrize("fmt", ["ros1", "ros2_sqlite3", "mcap"])
def test_a_bad_message_raises_and_the_iterator_goes_on(tmp_path: Path, fmt: str) -> None:
    scene = make_scene(n_clouds=5, points=30)
    path = write_bag(tmp_path / "bad", scene, fmt, bad_clouds={2})
    good = [
        g for g in expected(scene) if not (g[0] == "/points" and g[3] == scene.cloud_stamps_ns[2])
    ]
    got: list[Summary] = []
    errors: list[BagReadError] = []
    with BagSource([path], "/points") as source:
        it = source.messages()
        while True:
            try:
                got.append(summarize(next(it)))
            except StopIteration:
                break
            except BagReadError as err:
                errors.append(err)
    assert got == good
    (bad,) = errors
    assert bad.recoverable
    assert (bad.topic, bad.index, bad.stamp_ns) == ("/points", 2, scene.cloud_log_ns[2])
    assert f"message 2 of /points (log time {scene.cloud_log_ns[2]} ns)" in str(bad)
    assert path.name in str(bad)


def test_a_bad_cloud_before_start_is_never_decoded(tmp_path: Path) -> None:
    scene = make_scene(n_clouds=4, points=10)
    path = write_bag(tmp_path / "bad", scene, "ros2_mcap", bad_clouds={1})
    assert read_all([path], start=2) == expected(scene, start=2)


# --- the output recorder -------------------------------------------------------------------


def _occupied_cloud(stamp_ns: int) -> Any:
    """A sensor_msgs/PointCloud2 of two xyz float32 points, built with the typestore."""
    types = ri.typestore().types
    xyz = np.array([[0.025, 0.075, 0.125], [1.025, -0.975, 0.025]], dtype="<f4")
    fields = [
        types["sensor_msgs/msg/PointField"](name=n, offset=4 * j, datatype=7, count=1)
        for j, n in enumerate("xyz")
    ]
    return types["sensor_msgs/msg/PointCloud2"](
        header=types["std_msgs/msg/Header"](stamp=ri.stamp_msg(stamp_ns), frame_id="map"),
        height=1,
        width=2,
        fields=fields,
        is_bigendian=False,
        point_step=12,
        row_step=24,
        data=xyz.view(np.uint8).reshape(-1),
        is_dense=True,
    )


T0 = 1_700_000_000_250_000_000


def _record(path: Path, compress: bool = False) -> None:
    with OutputBagWriter(path, compress=compress) as out:
        for k in range(3):
            t = T0 + k * 1_000_000_000
            out.write("/rolling_bonxai/occupied_voxels", t, _occupied_cloud(t))
            out.write(
                "/rolling_bonxai/chunk_stats", t, ri.chunk_stats_msg(t, "map", 9, 2 + k, 7 - k)
            )
            out.write(
                "/rolling_bonxai/quick_occupancy_stats",
                t,
                ri.quick_stats_msg(
                    t,
                    "map",
                    total_memory_mib=1.5,
                    grid_memory_mib=1.25,
                    buffer_memory_mib=0.25,
                    total_active_cells=1000 + k,
                    total_insertions=k + 1,
                    hit_points_added=10 * k,
                    miss_points_added=2**40 + k,
                    has_data=True,
                ),
            )
            out.write(
                "/rolling_bonxai/chunk_markers",
                t,
                ri.marker_array_msg(t, "map", [(0, (0.0, 0.0, 0.0), 2.0, (0, 1, 0, 0.15))]),
            )
            out.write(
                "/rolling_bonxai/transition_state", t, ri.rolling_state_msg(t, "map", "STABLE_NEXT")
            )
        assert not path.exists()  # the target appears only when complete
        assert out.counts["/rolling_bonxai/chunk_stats"] == 3


def _check_decoded(topic: str, log_ns: int, msg: Any) -> None:
    """The fields of one decoded output message, whichever library decoded it."""
    k = (log_ns - T0) // 1_000_000_000
    header = msg.markers[0].header if topic.endswith("chunk_markers") else msg.header
    assert header.frame_id == "map"
    assert header.stamp.sec * 1_000_000_000 + header.stamp.nanosec == log_ns
    if topic.endswith("chunk_stats"):
        assert (msg.active_chunk_count, msg.dirty_chunk_count, msg.clean_chunk_count) == (
            9,
            2 + k,
            7 - k,
        )
    elif topic.endswith("quick_occupancy_stats"):
        assert (msg.total_memory_mib, msg.grid_memory_mib, msg.buffer_memory_mib) == (
            1.5,
            1.25,
            0.25,
        )
        assert (msg.total_active_cells, msg.total_insertions) == (1000 + k, k + 1)
        assert (msg.hit_points_added, msg.miss_points_added, msg.has_data) == (
            10 * k,
            2**40 + k,
            True,
        )
    elif topic.endswith("transition_state"):
        assert msg.state == "STABLE_NEXT"
    elif topic.endswith("chunk_markers"):
        deleteall, cube = msg.markers
        assert (deleteall.action, deleteall.ns) == (3, "chunks")
        assert (cube.type, cube.action, cube.ns, cube.id) == (1, 0, "chunks", 0)
        assert cube.pose.orientation.w == 1.0
        assert (cube.scale.x, cube.color.g) == (2.0, 1.0)
    else:
        xyz = np.frombuffer(bytes(msg.data), dtype="<f4").reshape(-1, 3)
        np.testing.assert_array_equal(xyz[1], np.array([1.025, -0.975, 0.025], dtype="<f4"))


def _offered(info: Any) -> list[Any]:
    """The offered QoS profiles recorded for a topic (a rosbags TopicInfo)."""
    return list(info.connections[0].ext.offered_qos_profiles)


def test_output_mcap_reads_back_with_rosbags(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import QosDurability, QosReliability

    path = tmp_path / "out.mcap"
    _record(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mcap"]  # no partial folder left
    with AnyReader([path]) as reader:  # no typestore given: the file's own schemas
        topics = reader.topics
        assert set(topics) == set(ri.OUTPUT_TOPICS)
        for name, spec in ri.OUTPUT_TOPICS.items():
            assert topics[name].msgtype == spec.msgtype
            assert topics[name].msgcount == 3
            (qos,) = _offered(topics[name])
            assert qos.depth == spec.qos.depth
            assert qos.reliability == QosReliability.RELIABLE
        (latched,) = _offered(topics["/rolling_bonxai/occupied_voxels"])
        assert latched.durability == QosDurability.TRANSIENT_LOCAL
        (stats,) = _offered(topics["/rolling_bonxai/chunk_stats"])
        assert stats.durability == QosDurability.VOLATILE
        seen = 0
        for connection, log_ns, raw in reader.messages():
            _check_decoded(connection.topic, log_ns, reader.deserialize(raw, connection.msgtype))
            seen += 1
        assert seen == 15


@pytest.mark.parametrize("compress", [False, True])
def test_output_mcap_reads_back_with_the_mcap_library(tmp_path: Path, compress: bool) -> None:
    mcap_reader = pytest.importorskip("mcap.reader")
    mcap_ros2_decoder = pytest.importorskip("mcap_ros2.decoder")

    path = tmp_path / "out.mcap"
    _record(path, compress)
    with path.open("rb") as stream:
        reader = mcap_reader.make_reader(
            stream, decoder_factories=[mcap_ros2_decoder.DecoderFactory()]
        )
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        compressions = {c.compression for c in summary.chunk_indexes}
        assert compressions == ({"zstd"} if compress else {""})
        schemas = {s.name: s for s in summary.schemas.values()}
        for name in ri.MSG_DEFINITIONS:
            assert schemas[name].encoding == "ros2msg"
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == set(ri.OUTPUT_TOPICS)
        assert (
            "transient_local"
            in channels["/rolling_bonxai/occupied_voxels"].metadata["offered_qos_profiles"]
        )
        seen = 0
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            _check_decoded(channel.topic, message.log_time, decoded)
            seen += 1
        assert seen == 15


def test_output_folder_is_a_ros2_bag(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    path = tmp_path / "out_bag"
    _record(path)
    assert (path / "metadata.yaml").is_file()
    assert "offered_qos_profiles" in (path / "metadata.yaml").read_text()
    with AnyReader([path]) as reader:
        assert reader.message_count == 15


def test_output_writer_refuses_existing_path_and_wrong_types(tmp_path: Path) -> None:
    path = tmp_path / "out.mcap"
    path.write_bytes(b"")
    with pytest.raises(BagError, match="exists already"):
        OutputBagWriter(path)
    other = tmp_path / "other.mcap"
    with OutputBagWriter(other) as out:
        with pytest.raises(ValueError, match="carries rolling_bonxai_msgs/msg/ChunkStats"):
            out.write("/rolling_bonxai/chunk_stats", 1, ri.rolling_state_msg(1, "map", "X"))
        with pytest.raises(ValueError, match="rosbags message object"):
            out.write("/rolling_bonxai/chunk_stats", 1, {"active": 1})
        out.write("/tf", 5, ri.typestore().types["tf2_msgs/msg/TFMessage"](transforms=[]))
    with pytest.raises(ValueError, match="closed"):
        out.write("/tf", 6, ri.typestore().types["tf2_msgs/msg/TFMessage"](transforms=[]))
    with _open_any(other) as reader:
        assert reader.topics["/tf"].msgcount == 1


def _open_any(path: Path) -> Any:
    from rosbags.highlevel import AnyReader

    return AnyReader([path])


def test_output_is_complete_after_an_exception_in_the_with_block(tmp_path: Path) -> None:
    path = tmp_path / "interrupted.mcap"
    with pytest.raises(KeyboardInterrupt), OutputBagWriter(path) as out:
        out.write("/rolling_bonxai/chunk_stats", 7, ri.chunk_stats_msg(7, "map", 1, 1, 0))
        raise KeyboardInterrupt
    with _open_any(path) as reader:
        assert reader.topics["/rolling_bonxai/chunk_stats"].msgcount == 1


NO_ROSBAGS = r"""
import importlib.abc
import sys
from pathlib import Path


class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == "rosbags":
            raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
        return None


sys.meta_path.insert(0, Block())
from rolling_bonxai.adapters.bag import BagSource, OutputBagWriter
from rolling_bonxai.errors import MissingExtraError

for make in (lambda: BagSource([Path("x.bag")], None), lambda: OutputBagWriter(Path("o.mcap"))):
    try:
        make()
    except MissingExtraError as err:
        assert "install rolling-bonxai[bag]" in str(err), str(err)
    else:
        raise SystemExit("no MissingExtraError")
assert not [n for n in sys.modules if n.startswith("rosbags")]
print("ok")
"""


def test_without_rosbags_the_module_imports_and_says_what_to_install(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    src = Path(__file__).resolve().parents[2] / "src"
    env = {**os.environ, "PYTHONPATH": str(src)}
    proc = subprocess.run(
        [sys.executable, "-c", NO_ROSBAGS],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip() == "ok"
