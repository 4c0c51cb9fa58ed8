"""LiveView: a real Foxglove server read by a headless WebSocket client, and MCAP read back.

The input is a real :class:`ServerCore` mapping a tiny simulated street (lidar frames that
carry their pose, so no TF is involved). Messages are decoded with the schema the server
advertised (protobuf FileDescriptorSet or JSON Schema), never with our own encoder.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import struct
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from numpy.typing import NDArray

from rolling_bonxai import sim
from rolling_bonxai.adapters.pointcloud2 import height_colors
from rolling_bonxai.errors import ViewerError
from rolling_bonxai.export import LiveView, ViewRates, parse_endpoint
from rolling_bonxai.export.foxglove import (
    JSON_TOPICS,
    TOPIC_TF,
    TOPIC_TRAJECTORY,
    VIEW_TOPICS,
)
from rolling_bonxai.export.foxglove_messages import (
    POINT_DTYPE,
    quaternion_from_rotation,
)
from rolling_bonxai.pipeline import Frame, ServerCore
from rolling_bonxai.pipeline.outputs import (
    CHUNK_COLORS,
    TOPIC_CHUNK_MARKERS,
    TOPIC_CHUNK_STATS,
    TOPIC_OCCUPIED_VOXELS,
    TOPIC_QUICK_STATS,
    TOPIC_TRANSITION_STATE,
)
from tests.conftest import rolling_params

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30 accepts (see docs/viewing.md)
STEP_NS = 250_000_000
RECV_TIMEOUT_S = 20.0  # hang protection only


class _NoTf:
    """Stands in for the TF buffer: every test frame carries its own pose."""

    def __getattr__(self, name: str) -> Any:
        raise AssertionError(f"the TF buffer was used ({name}) but frames carry their pose")


@dataclass(frozen=True)
class Scene:
    frames: list[Frame]


@pytest.fixture(scope="module")
def scene() -> Scene:
    world = sim.street_world(seed=1, length_m=40.0)
    path = sim.street_path(world)
    frames = []
    for i, pose in enumerate(path.world_from_sensor[:12]):
        world_points = sim.spinning_lidar(world, pose, rows=6, cols=180, max_range_m=12.0)
        sensor_points = (world_points - pose[:3, 3]) @ pose[:3, :3]
        frames.append(Frame(sensor_points, "lidar", i * STEP_NS, map_from_cloud=pose, index=i))
    return Scene(frames)


def _core(root: Path | None) -> ServerCore:
    params = rolling_params(
        root, resolution=0.2, chunk_size=3.2, overrides={"sensor_model.max_range": 12.0}
    )
    return ServerCore(params, deterministic=True, tf=_NoTf())  # type: ignore[arg-type]


@pytest.fixture
def core(tmp_path: Path) -> Iterator[ServerCore]:
    with _core(tmp_path / "chunks") as c:
        yield c


def _run(core: ServerCore, view: LiveView, frames: list[Frame]) -> None:
    for frame in frames:
        assert core.on_frame(frame).status == "mapped"
        view.update(core, frame.stamp_ns)


# ------------------------------------------------------------------ schema decoding


def _protobuf_class(schema_name: str, schema: bytes) -> Any:
    files = descriptor_pb2.FileDescriptorSet.FromString(schema)
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _check_json(doc: dict[str, Any], schema: dict[str, Any]) -> None:
    kinds: dict[str, type | tuple[type, ...]] = {
        "integer": int,
        "number": (int, float),
        "boolean": bool,
        "string": str,
    }
    assert set(schema["required"]) <= set(doc)
    for name, spec in schema["properties"].items():
        assert isinstance(doc[name], kinds[spec["type"]]), (name, doc[name])


def _decode(channel: dict[str, Any], payload: bytes) -> Any:
    if channel["encoding"] == "protobuf":
        assert channel["schemaEncoding"] == "protobuf"
        cls = _protobuf_class(channel["schemaName"], base64.b64decode(channel["schema"]))
        return cls.FromString(payload)
    assert channel["encoding"] == "json"
    assert channel["schemaEncoding"] == "jsonschema"
    doc: dict[str, Any] = json.loads(payload)
    _check_json(doc, json.loads(channel["schema"]))
    return doc


def _cloud_points(message: Any) -> NDArray[Any]:
    # foxglove NumericType: FLOAT32 = 7, UINT8 = 1
    layout = [(f.name, f.offset, f.type) for f in message.fields]
    assert layout == [
        ("x", 0, 7),
        ("y", 4, 7),
        ("z", 8, 7),
        ("red", 12, 1),
        ("green", 13, 1),
        ("blue", 14, 1),
        ("alpha", 15, 1),
    ]
    assert message.point_stride == POINT_DTYPE.itemsize == 16
    return np.frombuffer(message.data, dtype=POINT_DTYPE)


def _expected_centres(core: ServerCore) -> NDArray[np.float32]:
    voxels = core.map.occupied_voxels()
    return ((voxels.astype(np.float64) + 0.5) * core.map.resolution).astype(np.float32)


def _same_points(records: NDArray[Any], centres: NDArray[np.float32]) -> None:
    got = np.stack([records["x"], records["y"], records["z"]], axis=1)
    assert got.shape == centres.shape and got.shape[0] > 50
    np.testing.assert_array_equal(np.unique(got, axis=0), np.unique(centres, axis=0))


# ---------------------------------------------------------------- WebSocket client


class Client:
    """A minimal foxglove WebSocket client: advertise, subscribe, receive message data."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.channels: dict[int, dict[str, Any]] = {}
        self.by_sub: dict[int, dict[str, Any]] = {}

    async def handshake(self) -> dict[str, Any]:
        info: dict[str, Any] = json.loads(await asyncio.wait_for(self.ws.recv(), RECV_TIMEOUT_S))
        assert info["op"] == "serverInfo"
        while len(self.channels) < len(VIEW_TOPICS):
            doc = json.loads(await asyncio.wait_for(self.ws.recv(), RECV_TIMEOUT_S))
            if doc["op"] == "advertise":
                for channel in doc["channels"]:
                    self.channels[channel["id"]] = channel
        return info

    async def subscribe_all(self) -> None:
        subs = []
        for sub_id, (chan_id, channel) in enumerate(sorted(self.channels.items()), start=1):
            self.by_sub[sub_id] = channel
            subs.append({"id": sub_id, "channelId": chan_id})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def receive(self, wanted: set[str]) -> dict[str, list[tuple[int, Any]]]:
        """Messages per topic until every topic in ``wanted`` has at least one."""
        got: dict[str, list[tuple[int, Any]]] = {}
        while not wanted <= set(got):
            data = await asyncio.wait_for(self.ws.recv(), RECV_TIMEOUT_S)
            if isinstance(data, str):
                continue
            assert data[0] == 0x01, "message data opcode"
            sub_id, log_time = struct.unpack_from("<IQ", data, 1)
            channel = self.by_sub[sub_id]
            got.setdefault(channel["topic"], []).append(
                (log_time, _decode(channel, bytes(data[13:])))
            )
        return got


def _connect(url: str) -> Any:
    from websockets.asyncio.client import connect

    return connect(url, subprotocols=[SUBPROTOCOL], max_size=None)  # type: ignore[list-item]


def test_late_viewer_gets_every_channel_then_live_updates(scene: Scene, core: ServerCore) -> None:
    rates = ViewRates(map_hz=1.0, pose_hz=10.0, max_share=None)
    with LiveView(server="127.0.0.1:0", rates=rates) as view:
        assert view.url is not None and view.port
        _run(core, view, scene.frames[:5])  # 0 .. 1 s: map refreshed at 0 and 1 s, unwatched
        first_cloud = _expected_centres(core)

        async def session() -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
            async with _connect(view.url or "") as ws:
                client = Client(ws)
                info = await client.handshake()
                await client.subscribe_all()
                latched = await client.receive(set(VIEW_TOPICS))
                # mapping goes on: the next map refresh reaches the viewer live
                await asyncio.to_thread(_run, core, view, scene.frames[5:])
                live = await client.receive({TOPIC_OCCUPIED_VOXELS, TOPIC_TF})
                return info, latched, live

        info, latched, live = asyncio.run(session())
    assert info["metadata"]["fg-library"].startswith("foxglove-sdk")
    assert view.stats.resent_on_subscribe == len(VIEW_TOPICS)

    # the late viewer got the latest message of every channel, schema-decoded
    (_, cloud), *_ = latched[TOPIC_OCCUPIED_VOXELS]
    assert cloud.frame_id == "map"
    records = _cloud_points(cloud)
    _same_points(records, first_cloud)
    np.testing.assert_array_equal(
        np.stack([records["red"], records["green"], records["blue"]], axis=1),
        height_colors(records["z"]),
    )
    assert (records["alpha"] == 255).all()

    (_, boxes), *_ = latched[TOPIC_CHUNK_MARKERS]
    assert [d.type for d in boxes.deletions] == [1]  # ALL: old boxes are replaced
    statuses = {dict((kv.key, kv.value) for kv in e.metadata)["status"] for e in boxes.entities}
    assert statuses and statuses <= set(CHUNK_COLORS)
    for entity in boxes.entities:
        (cube,) = entity.cubes
        status = dict((kv.key, kv.value) for kv in entity.metadata)["status"]
        rgba = (cube.color.r, cube.color.g, cube.color.b, cube.color.a)
        np.testing.assert_allclose(rgba, CHUNK_COLORS[status])
        assert cube.size.x == pytest.approx(3.2)

    (_, path), *_ = latched[TOPIC_TRAJECTORY]
    (line,) = path.entities[0].lines
    assert len(line.points) == 5
    (_, tf), *_ = latched[TOPIC_TF]
    (transform,) = tf.transforms
    assert (transform.parent_frame_id, transform.child_frame_id) == ("map", "sensor")
    pose = scene.frames[4].map_from_cloud
    assert pose is not None
    np.testing.assert_allclose(
        [transform.translation.x, transform.translation.y, transform.translation.z],
        pose[:3, 3],
    )

    (_, chunk_stats), *_ = latched[TOPIC_CHUNK_STATS]
    assert chunk_stats["active_chunk_count"] > 0
    (_, quick), *_ = latched[TOPIC_QUICK_STATS]
    assert quick["total_active_cells"] > 0 and quick["has_data"] is True
    (_, state), *_ = latched[TOPIC_TRANSITION_STATE]
    assert state["state"] in {
        "STABLE_SOURCE",
        "HYSTERESIS_SOURCE",
        "HYSTERESIS_NEXT",
        "STABLE_NEXT",
    }

    # live: the refresh at 2 s reached the viewer
    log_time, newest = live[TOPIC_OCCUPIED_VOXELS][-1]
    assert log_time == 8 * STEP_NS
    assert _cloud_points(newest).shape[0] >= records.shape[0]


def test_mcap_holds_every_channel_with_expected_counts(scene: Scene, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    out = tmp_path / "view.mcap"
    rates = ViewRates(map_hz=1.0, pose_hz=10.0, max_share=None)
    with _core(None) as core, LiveView(server=None, mcap_path=out, rates=rates) as view:
        _run(core, view, scene.frames)  # 12 frames, 0.25 s apart: map due at 0, 1 s, 2 s
        end_ns = scene.frames[-1].stamp_ns + STEP_NS
        view.publish_all(core, end_ns)
        final_cloud = _expected_centres(core)
    sent = view.stats.messages or {}
    assert sent[TOPIC_OCCUPIED_VOXELS] == 4  # 3 refreshes + the final snapshot
    assert sent[TOPIC_TRAJECTORY] == 4
    assert sent[TOPIC_TF] == 13  # every frame moved the sensor (10 Hz > 4 Hz) + snapshot

    counts: dict[str, int] = {}
    last: dict[str, tuple[int, Any]] = {}
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == set(VIEW_TOPICS)
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            desc = {
                "encoding": channel.message_encoding,
                "schemaEncoding": schema.encoding,
                "schemaName": schema.name,
                "schema": (
                    base64.b64encode(schema.data).decode()
                    if schema.encoding == "protobuf"
                    else schema.data.decode()
                ),
            }
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            last[channel.topic] = (message.log_time, _decode(desc, message.data))
    assert counts == sent
    names = {t: summary.schemas[c.schema_id].name for t, c in topics.items()}
    assert names[TOPIC_OCCUPIED_VOXELS] == "foxglove.PointCloud"
    assert names[TOPIC_CHUNK_MARKERS] == names[TOPIC_TRAJECTORY] == "foxglove.SceneUpdate"
    assert names[TOPIC_TF] == "foxglove.FrameTransforms"
    assert {names[t] for t in JSON_TOPICS} == set(JSON_TOPICS.values())
    log_time, cloud = last[TOPIC_OCCUPIED_VOXELS]
    assert log_time == end_ns
    _same_points(_cloud_points(cloud), final_cloud)
    assert last[TOPIC_QUICK_STATS][1]["total_insertions"] > 0


def test_nothing_is_resent_while_the_map_stands_still(scene: Scene, tmp_path: Path) -> None:
    rates = ViewRates(map_hz=1.0, pose_hz=10.0, max_share=None)
    with (
        _core(None) as core,
        LiveView(server=None, mcap_path=tmp_path / "v.mcap", rates=rates) as view,
    ):
        _run(core, view, scene.frames[:2])  # map sent at 0 s; frame 1 changed it after
        idle_ns = scene.frames[1].stamp_ns + 1_000_000_000
        view.update(core, idle_ns)  # the change of frame 1 goes out
        before = dict(view.stats.messages or {})
        assert before[TOPIC_OCCUPIED_VOXELS] == 2
        for k in range(1, 6):  # five more seconds with no new cloud
            view.update(core, idle_ns + k * 1_000_000_000)
        assert view.stats.messages == before
        assert view.stats.updates == 8


def test_the_time_budget_holds_back_clouds(scene: Scene, tmp_path: Path) -> None:
    rates = ViewRates(map_hz=10.0, pose_hz=10.0, max_share=1e-9)
    with (
        _core(None) as core,
        LiveView(server=None, mcap_path=tmp_path / "v.mcap", rates=rates) as view,
    ):
        _run(core, view, scene.frames[:5])
        messages = view.stats.messages or {}
        assert messages[TOPIC_OCCUPIED_VOXELS] == 1
        assert view.stats.clouds_skipped_budget == 4
        assert messages[TOPIC_TRAJECTORY] == 5  # the light channels are not held back


def test_a_taken_port_is_a_clear_error() -> None:
    with LiveView(server="127.0.0.1:0") as first:
        taken = f"127.0.0.1:{first.port}"
        with pytest.raises(ViewerError, match=r"cannot start the Foxglove server on 127\.0\.0\.1"):
            LiveView(server=taken)


def test_an_unwritable_mcap_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ViewerError, match="cannot create the MCAP file"):
        LiveView(server=None, mcap_path=tmp_path / "missing" / "x.mcap")
    with pytest.raises(ValueError, match="needs a server address"):
        LiveView(server=None, mcap_path=None)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (None, ("127.0.0.1", 8765)),
        ("", ("127.0.0.1", 8765)),
        ("0.0.0.0:9000", ("0.0.0.0", 9000)),
        ("localhost", ("localhost", 8765)),
        (":0", ("127.0.0.1", 0)),
        ("[::1]:8766", ("::1", 8766)),
        ("[::1]", ("::1", 8765)),
    ],
)
def test_parse_endpoint(text: str | None, expected: tuple[str, int]) -> None:
    assert parse_endpoint(text) == expected


@pytest.mark.parametrize("text", ["host:port", "h:70000", "[::1", "[::1]x"])
def test_parse_endpoint_rejects(text: str) -> None:
    with pytest.raises(ValueError, match="bad address"):
        parse_endpoint(text)


def _rotation(axis: NDArray[np.float64], angle: float) -> NDArray[np.float64]:
    x, y, z = axis / np.linalg.norm(axis)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    out: NDArray[np.float64] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    return out


@pytest.mark.parametrize(
    ("axis", "angle"),
    [((0, 0, 1), 0.0), ((0, 0, 1), 1.0), ((1, 0, 0), np.pi), ((1, 2, 3), 2.5), ((0, 1, 0), -3.0)],
)
def test_quaternion_from_rotation(axis: tuple[float, float, float], angle: float) -> None:
    a = np.asarray(axis, dtype=np.float64)
    x, y, z, w = quaternion_from_rotation(_rotation(a, angle))
    half = angle / 2.0
    expected = np.concatenate([np.sin(half) * a / np.linalg.norm(a), [np.cos(half)]])
    if expected[3] < 0 or (expected[3] == 0 and np.dot(expected[:3], [x, y, z]) < 0):
        expected = -expected
    np.testing.assert_allclose([x, y, z, w], expected, atol=1e-12)


BLOCKED_FOXGLOVE = r"""
import importlib.abc, sys

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == "foxglove":
            raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
        return None

sys.meta_path.insert(0, Block())
from rolling_bonxai.export import LiveView
from rolling_bonxai.plots import MissingExtraError
try:
    LiveView(server=None, mcap_path="x.mcap")
except MissingExtraError as err:
    print(err)
"""


def test_without_foxglove_sdk_the_error_names_the_extra(tmp_path: Path) -> None:
    src = Path(__file__).resolve().parents[2] / "src"
    proc = subprocess.run(
        [sys.executable, "-c", BLOCKED_FOXGLOVE],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"PYTHONPATH": str(src), "HOME": os.environ.get("HOME", "/")},
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "install rolling-bonxai[viz]" in proc.stdout
    assert not (tmp_path / "x.mcap").exists()


def _layout_panels() -> dict[str, Any]:
    layout = Path(__file__).resolve().parents[2] / "docs" / "foxglove_layout.json"
    doc: dict[str, Any] = json.loads(layout.read_text(encoding="utf-8"))
    panels: dict[str, Any] = doc["configById"]

    def leaves(node: Any) -> set[str]:
        if isinstance(node, str):
            return {node}
        return leaves(node["first"]) | leaves(node["second"])

    assert leaves(doc["layout"]) == set(panels)
    return panels


def test_layout_file_names_only_channels_and_fields_that_exist() -> None:
    from rolling_bonxai.export import foxglove_messages as fm
    from rolling_bonxai.pipeline.outputs import ChunkStatsOut, QuickStatsOut, RollingStateOut
    from rolling_bonxai.pipeline.server import ServerCounters

    panels = _layout_panels()
    (three_d,) = (p for name, p in panels.items() if name.startswith("3D!"))
    assert set(three_d["topics"]) == {TOPIC_OCCUPIED_VOXELS, TOPIC_CHUNK_MARKERS, TOPIC_TRAJECTORY}
    assert three_d["topics"][TOPIC_OCCUPIED_VOXELS]["colorMode"] == "rgba-fields"
    assert three_d["followTf"] == "sensor"  # LiveView's default sensor frame
    fields = {
        TOPIC_CHUNK_STATS: ChunkStatsOut,
        TOPIC_QUICK_STATS: QuickStatsOut,
        TOPIC_TRANSITION_STATE: RollingStateOut,
        "/rolling_bonxai/server_counters": ServerCounters,
    }
    paths = [s["value"] for p in panels.values() for s in p.get("paths", [])]
    paths += [p["topicPath"] for p in panels.values() if "topicPath" in p]
    assert paths
    for path in paths:
        topic, _, field = path.partition(".")
        assert topic in fields, path
        if field:
            assert field in fm.json_schema(fields[topic], "x")["properties"], path


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["demo", "--foxglove"], ["demo", "--foxglove", "127.0.0.1:8765"]),
        (
            ["demo", "--foxglove", "--out", "x"],
            ["demo", "--foxglove", "127.0.0.1:8765", "--out", "x"],
        ),
        (
            ["replay", "--foxglove", "run.bag"],
            ["replay", "--foxglove", "127.0.0.1:8765", "run.bag"],
        ),
        (["demo", "--foxglove", ":9000"], ["demo", "--foxglove", ":9000"]),
        (["demo", "--foxglove", "0.0.0.0:8765"], ["demo", "--foxglove", "0.0.0.0:8765"]),
        (["demo", "--foxglove", "10.0.0.2"], ["demo", "--foxglove", "10.0.0.2"]),
        (["demo", "--foxglove", "[::1]:8765"], ["demo", "--foxglove", "[::1]:8765"]),
        (["demo", "--foxglove=h:1"], ["demo", "--foxglove=h:1"]),
        (["demo", "--", "--foxglove"], ["demo", "--", "--foxglove"]),
        (["demo"], ["demo"]),
    ],
)
def test_with_default_endpoint(argv: list[str], expected: list[str]) -> None:
    from rolling_bonxai.export import with_default_endpoint

    before = list(argv)
    assert with_default_endpoint(argv) == expected
    assert argv == before


def test_the_budget_bucket_counts_every_publication() -> None:
    from rolling_bonxai.export._view_state import Bucket

    bucket = Bucket(0.04)
    bucket.earn(100.0)  # mapping time so far, seconds
    assert bucket.affords_cloud()  # the first cloud goes at once
    bucket.cloud_cost_s = 0.2
    bucket.spend(0.2 + 0.01)  # the cloud and the light channels
    bucket.earn(101.0)  # one second of mapping later: 0.04 s earned, 0.17 s still owed
    assert not bucket.affords_cloud()
    bucket.earn(110.0)  # -0.17 + 0.04 * 9 = 0.19 s: not quite a cloud
    assert bucket.tokens_s == pytest.approx(0.19)
    assert not bucket.affords_cloud()
    bucket.earn(111.0)
    assert bucket.affords_cloud()
    bucket.earn(1000.0)  # a long run buys no burst
    assert bucket.tokens_s == pytest.approx(0.4)
    assert Bucket(None).affords_cloud()


def test_the_path_stays_bounded_and_keeps_its_ends() -> None:
    from rolling_bonxai.export._view_state import SensorPath

    path = SensorPath(max_points=50, spacing_m=0.5)
    path.add(0.0, 0.0, 0.0)
    path.add(0.1, 0.0, 0.0)  # closer than the spacing: left out
    assert path.size == 1
    for i in range(1, 1001):
        path.add(float(i), 0.0, 0.0)
    assert 50 <= path.size <= 100
    xs = path.positions()[:, 0]
    assert xs[0] == 0.0 and xs[-1] == 1000.0
    assert np.all(np.diff(xs) > 0)
