"""Bag replay end to end: rosbags-written bags in, a deterministic map and an output bag out."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from rolling_bonxai.adapters.bag import BagSource
from rolling_bonxai.adapters.bag_replay import BagCloudSource
from rolling_bonxai.adapters.pointcloud2 import decode_xyz, from_ros_message
from rolling_bonxai.adapters.tf import TfBuffer
from rolling_bonxai.cli import app
from rolling_bonxai.config import RollingParams
from rolling_bonxai.pipeline.source import Frame, TfItem
from rolling_bonxai.replay import ReplayConfig, run_replay
from rolling_bonxai.rolling_map import RollingOccupancyMap
from tests.bagutil import make_scene, truncate, write_bag
from tests.conftest import rolling_params

pytest.importorskip("rosbags")


def _cells(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(root.glob("*/*.chunk"))}


def _params(root: Path | None) -> RollingParams:
    return rolling_params(root, radius=1, chunk_size=1.6, overrides={"frame_id": "map"})


@pytest.mark.parametrize("fmt", ["ros1", "ros2_sqlite3", "ros2_mcap_zstd", "mcap"])
def test_a_bag_replay_equals_direct_api_calls_on_the_same_points(tmp_path: Path, fmt: str) -> None:
    scene = make_scene(n_clouds=8, points=300)
    bag = write_bag(tmp_path / "in", scene, fmt)
    params = _params(tmp_path / "replayed")
    result = run_replay(ReplayConfig([bag], params))
    assert result.summary.scans == 8
    assert result.summary.tf_failures == 0

    # The same clouds, decoded and placed by hand, inserted through the public API.
    tf = TfBuffer()
    api_root = tmp_path / "api"
    with (
        BagSource([bag], cloud_topic=None) as source,
        RollingOccupancyMap(_params(api_root), deterministic=True) as rm,
    ):
        for item in BagCloudSource(source):
            if isinstance(item, TfItem):
                tf.ingest_tf_message(item.message, static=item.static)
                continue
            assert isinstance(item, Frame)
            pose = tf.lookup_transform("map", item.frame_id, item.stamp_ns).as_matrix()
            points = item.points @ pose[:3, :3].T + pose[:3, 3]
            rm.insert_point_cloud(points, pose[:3, 3])
    replayed = _cells(tmp_path / "replayed")
    assert replayed and replayed == _cells(api_root)


def test_decoded_clouds_are_the_recorded_points(tmp_path: Path) -> None:
    scene = make_scene(n_clouds=3, points=50)
    bag = write_bag(tmp_path / "in", scene, "ros2_mcap")
    with BagSource([bag], cloud_topic="/points") as source:
        clouds = [m for m in source.messages() if m.topic == "/points"]
    for message, recorded in zip(clouds, scene.clouds, strict=True):
        np.testing.assert_array_equal(
            decode_xyz(from_ros_message(message.message)), recorded[:, :3].astype(np.float64)
        )


def test_two_bags_of_one_run_replay_like_one(tmp_path: Path) -> None:
    scene = make_scene(n_clouds=6, points=200)
    whole = write_bag(tmp_path / "whole", scene, "ros2_sqlite3")
    tf_only = write_bag(tmp_path / "tf", scene, "ros1", topics=["/tf", "/tf_static"])
    clouds_only = write_bag(tmp_path / "clouds", scene, "mcap", topics=["/points"])
    run_replay(ReplayConfig([whole], _params(tmp_path / "a")))
    run_replay(ReplayConfig([clouds_only, tf_only], _params(tmp_path / "b")))
    assert _cells(tmp_path / "a") == _cells(tmp_path / "b")


runner = CliRunner()


def replay_args(bag: Path, store: Path, *extra: str) -> list[str]:
    """``replay`` of ``bag`` into ``store`` with 1.6 m chunks, quiet, plus ``extra``."""
    return [
        "replay",
        str(bag),
        "--out",
        str(store),
        "--set",
        "rolling.coordinate_system.chunk_size=1.6",
        *extra,
        "--quiet",
    ]


def test_cli_replays_a_bag_records_outputs_and_reports_every_count(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    scene = make_scene(n_clouds=12, points=200)
    bag = write_bag(tmp_path / "in", scene, "ros2_mcap")
    out_bag = tmp_path / "outputs.mcap"
    result = runner.invoke(
        app,
        replay_args(
            bag, tmp_path / "store", "--set", "occupancy.resolution=0.1", "--out-bag", str(out_bag)
        ),
    )
    assert result.exit_code == 0, result.output
    for row in ("scans mapped / clouds read", "without a transform", "non-finite", "dropped"):
        assert row in result.output
    assert "12 / 12" in result.output
    assert _cells(tmp_path / "store")
    with AnyReader([out_bag]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        counts = {c.topic: c.msgcount for c in reader.connections}
        state: Any = next(
            reader.deserialize(raw, c.msgtype)
            for c, _, raw in reader.messages()
            if c.topic == "/rolling_bonxai/transition_state"
        )
    assert topics["/rolling_bonxai/occupied_voxels"] == "sensor_msgs/msg/PointCloud2"
    assert topics["/rolling_bonxai/chunk_stats"] == "rolling_bonxai_msgs/msg/ChunkStats"
    assert topics["/rolling_bonxai/chunk_markers"] == "visualization_msgs/msg/MarkerArray"
    # 1.1 s of bag time: stats at 3 Hz (t = 0, 0.4, 0.8), markers at 1 Hz (t = 0, 1.0)
    assert counts["/rolling_bonxai/chunk_stats"] == 3
    assert counts["/rolling_bonxai/chunk_markers"] == 2
    assert state.state in {"STABLE_SOURCE", "HYSTERESIS_SOURCE", "HYSTERESIS_NEXT"}


def test_cli_replay_reports_the_saves_that_waited_for_the_disk(tmp_path: Path) -> None:
    """With a hard save backlog limit of 0 every save waits for its write; the summary says
    how many did, so a user who sees mapping slow down on a slow disk learns why."""
    scene = make_scene(n_clouds=12, points=200)
    bag = write_bag(tmp_path / "in", scene, "ros2_mcap")
    limits = ["rolling.asyncio.max_save_backlog_mib=0", "rolling.asyncio.save_backlog_limit_mib=0"]
    result = runner.invoke(
        app, replay_args(bag, tmp_path / "store", "--set", limits[0], "--set", limits[1])
    )
    assert result.exit_code == 0, result.output
    found = re.search(r"saves that waited for the disk\D*([\d,]+) \(", result.output)
    assert found is not None, result.output
    assert int(found.group(1).replace(",", "")) > 0, found.group(0)
    assert _cells(tmp_path / "store")  # every chunk that waited is on disk


def test_cli_wrong_topic_lists_the_pointcloud2_topics(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "in", make_scene(n_clouds=2), "ros1")
    result = runner.invoke(app, ["replay", str(bag), "--topic", "/nope", "--quiet"])
    assert result.exit_code == 2
    assert "/points" in result.output and "/nope" in result.output


def test_cli_truncated_bag_is_a_clear_error_and_leaves_no_store(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "in", make_scene(n_clouds=20, points=500), "ros1")
    truncate(bag, keep=0.3)
    store = tmp_path / "store"
    result = runner.invoke(app, ["replay", str(bag), "--out", str(store), "--quiet"])
    assert result.exit_code != 0
    assert "error:" in result.output and bag.name in result.output
    assert not _cells(store)


def test_cli_start_past_the_last_cloud_is_refused_before_the_store_is_made(
    tmp_path: Path,
) -> None:
    bag = write_bag(tmp_path / "in", make_scene(n_clouds=3), "mcap")
    store = tmp_path / "store"
    result = runner.invoke(app, replay_args(bag, store, "--start", "7"))
    assert result.exit_code == 2
    assert "start 7 is outside the bags, which hold 3 clouds on /points" in result.output
    assert not store.exists()
    done = runner.invoke(app, replay_args(bag, store, "--start", "3"))  # a finished run
    assert done.exit_code == 0, done.output


def test_cli_bag_without_tf_is_refused_before_the_store_is_made(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "in", make_scene(n_clouds=3), "mcap", topics=["/points"])
    store = tmp_path / "store"
    result = runner.invoke(app, ["replay", str(bag), "--out", str(store), "--quiet"])
    assert result.exit_code == 2
    assert "no /tf or /tf_static" in result.output
    assert not store.exists()


def test_cli_bad_cloud_stops_unless_skip_bad(tmp_path: Path) -> None:
    bag = write_bag(
        tmp_path / "in", make_scene(n_clouds=5, points=100), "ros2_sqlite3", bad_clouds=[2]
    )
    stopped = runner.invoke(app, ["replay", str(bag), "--quiet"])
    assert stopped.exit_code == 2
    assert "--skip-bad" in stopped.output
    skipped = runner.invoke(app, ["replay", str(bag), "--skip-bad", "--quiet"])
    assert skipped.exit_code == 0, skipped.output
    assert "1" in skipped.output and "4 / 5" in skipped.output


def test_cli_replay_records_the_viewer_channels_to_mcap(tmp_path: Path) -> None:
    pytest.importorskip("foxglove")
    from mcap.reader import make_reader

    bag = write_bag(tmp_path / "in", make_scene(n_clouds=6, points=200), "ros2_mcap")
    view = tmp_path / "view.mcap"
    result = runner.invoke(app, ["replay", str(bag), "--mcap", str(view), "--quiet"])
    assert result.exit_code == 0, result.output
    with view.open("rb") as f:
        reader = make_reader(f)
        topics = {channel.topic for channel in reader.get_summary().channels.values()}  # type: ignore[union-attr]
        counts: dict[str, int] = {}
        for _, channel, _ in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert {"/rolling_bonxai/occupied_voxels", "/rolling_bonxai/chunk_markers", "/tf"} <= topics
    assert counts["/rolling_bonxai/occupied_voxels"] >= 1
