"""The live server without a network: real ServerCore, real threads, duck-typed messages."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

pytest.importorskip("cyclonedds", reason="the ros extra is not installed (rolling-bonxai[ros])")

from rolling_bonxai.adapters.pointcloud2 import encode_xyz
from rolling_bonxai.adapters.ros2 import convert
from rolling_bonxai.adapters.ros2.live import LiveServer
from rolling_bonxai.pipeline import OccupiedVoxelsOut, Output, ServerCore
from tests.ros2.scene import (
    LIDAR_FRAME,
    RESOLUTION,
    expected_voxels,
    scene_clouds,
    scene_params,
    tf_messages,
    voxel_set,
)


def _wait(condition: Callable[[], bool], timeout_s: float = 60.0) -> None:
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.01)


class _Sink:
    def __init__(self) -> None:
        self.outputs: list[Output] = []

    def __call__(self, outputs: list[Output]) -> None:
        self.outputs.extend(outputs)


def _cloud(i: int, *, frame: str = LIDAR_FRAME) -> Any:
    pts, stamp = scene_clouds(i + 1)[i]
    return convert.pointcloud2_idl(encode_xyz(pts, frame_id=frame, stamp_ns=stamp))


def _live() -> tuple[LiveServer, _Sink]:
    sink = _Sink()
    live = LiveServer(ServerCore(scene_params()), sink, topic_in="/rb_test/cloud")
    static, dynamic = tf_messages()
    live.offer_tf(static, static=True)
    for message in dynamic:
        live.offer_tf(message, static=False)
    live.start()
    return live, sink


def test_malformed_and_untransformable_clouds_are_counted_and_mapping_goes_on() -> None:
    live, sink = _live()
    counters = live.core.counters
    try:
        bad = _cloud(0)
        bad.point_step = 4  # the y and z fields no longer fit in a point
        live.offer_cloud(bad)
        _wait(lambda: counters.bad_clouds == 1)
        live.offer_cloud(_cloud(0, frame="nowhere"))
        _wait(lambda: counters.tf_failures == 1)
        nan_pose = tf_messages()[1][0]
        nan_pose.transforms[0].transform.translation.x = float("nan")
        live.offer_tf(nan_pose, static=False)
        for i in range(4):
            live.offer_cloud(_cloud(i))
            _wait(lambda i=i: counters.clouds_mapped == i + 1)  # type: ignore[misc]
        # the voxels published after the last insert carry its latency
        _wait(lambda: len(live.counters.latencies_ns) >= 1)
    finally:
        live.close()
    assert counters.bad_clouds == 1
    assert counters.tf_failures == 1
    # the final snapshot published at close holds the map of the four good clouds
    final = [o for o in sink.outputs if isinstance(o, OccupiedVoxelsOut)][-1]
    assert voxel_set(final.points_m, RESOLUTION) == expected_voxels(scene_params())
    assert len(live.counters.map_latencies_ns) == 4


def test_a_busy_mapper_keeps_the_newest_cloud_and_counts_the_dropped_one() -> None:
    live, _sink = _live()
    counters = live.core.counters
    try:
        with live.lock:  # the mapping thread blocks on the next cloud it takes
            live.offer_cloud(_cloud(0))
            _wait(lambda: not live.cloud_waiting)
            live.offer_cloud(_cloud(1))
            live.offer_cloud(_cloud(2))
            assert counters.clouds_dropped_queue == 1
        _wait(lambda: counters.clouds_mapped == 2)
        time.sleep(0.2)
    finally:
        live.close()
    assert counters.clouds_mapped == 2  # clouds 0 and 2; cloud 1 was replaced
    assert counters.clouds_dropped_queue == 1
    assert live.counters.clouds_received == 3


def test_clean_memory_replies_and_marks_no_chunk_dirty() -> None:
    live, _sink = _live()
    replies: list[tuple[bool, str]] = []
    try:
        live.offer_cloud(_cloud(0))
        _wait(lambda: live.core.counters.clouds_mapped == 1)
        with live.lock:
            dirty_before = sorted(live.core.map.dirty_chunks())
        live.request_clean(lambda ok, text: replies.append((ok, text)))
        _wait(lambda: bool(replies))
        with live.lock:
            dirty_after = sorted(live.core.map.dirty_chunks())
    finally:
        live.close()
    assert replies[0][0] is True
    assert "memory cleanup completed" in replies[0][1]
    assert dirty_after == dirty_before
    assert np.isfinite(live.latencies_ms()).all()
