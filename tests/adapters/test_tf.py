"""Tests of the tf2-like buffer: Transform algebra, chains, interpolation, errors, pruning."""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from rolling_bonxai.adapters import (
    ConnectivityError,
    CycleError,
    ExtrapolationError,
    LookupError_,
    TfBuffer,
    TfError,
    Transform,
)
from rolling_bonxai.errors import RollingBonxaiError
from tests.adapters.rosmsgs import STORES, header, through_bytes, typestore

S = 1_000_000_000  # ns per second


def _yaw(theta: float, t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Transform:
    return Transform(np.array(t), np.array([0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)]))


def _rot_z(theta: float) -> NDArray[np.float64]:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --- Transform ------------------------------------------------------------------------------


def test_transform_normalises_and_validates() -> None:
    t = Transform.from_xyz_xyzw([1, 2, 3], [0, 0, 0, 2])
    np.testing.assert_array_equal(t.rotation_xyzw, [0, 0, 0, 1])
    assert t.translation.dtype == np.float64 and not t.translation.flags.writeable
    assert t == Transform.from_xyz_xyzw([1, 2, 3], [0, 0, 0, 1]) and t != Transform.identity()
    with pytest.raises(TfError, match="non-finite"):
        Transform.from_xyz_xyzw([np.nan, 0, 0], [0, 0, 0, 1])
    with pytest.raises(TfError, match="zero length"):
        Transform.from_xyz_xyzw([0, 0, 0], [0, 0, 0, 0])
    with pytest.raises(ValueError, match="3 values"):
        Transform.from_xyz_xyzw([0, 0], [0, 0, 0, 1])
    assert issubclass(TfError, RollingBonxaiError)


def test_matrix_by_hand() -> None:
    t = _yaw(math.pi / 2, (1.0, 2.0, 3.0))
    expected = np.eye(4)
    expected[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    expected[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(t.as_matrix(), expected, atol=1e-15)
    np.testing.assert_allclose(t.apply(np.array([[1.0, 0.0, 0.0]])), [[1.0, 3.0, 3.0]])
    np.testing.assert_allclose(Transform.identity().as_matrix(), np.eye(4))


_unit = st.floats(-1.0, 1.0, allow_nan=False)
_coord = st.floats(-100.0, 100.0, allow_nan=False)


@st.composite
def _transforms(draw: st.DrawFn) -> Transform:
    q = np.array([draw(_unit) for _ in range(4)])
    if np.linalg.norm(q) < 0.1:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    return Transform(np.array([draw(_coord) for _ in range(3)]), q)


@settings(max_examples=100, deadline=None)
@given(_transforms(), _transforms())
def test_compose_inverse_matrix_round_trips(a: Transform, b: Transform) -> None:
    np.testing.assert_allclose(a.compose(b).as_matrix(), a.as_matrix() @ b.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(a.compose(a.inverse()).as_matrix(), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(a.inverse().as_matrix(), np.linalg.inv(a.as_matrix()), atol=1e-9)
    back = Transform.from_matrix(a.as_matrix())
    np.testing.assert_allclose(back.as_matrix(), a.as_matrix(), atol=1e-9)
    pts = np.array([[1.0, -2.0, 3.0], [0.0, 0.5, -7.0]])
    np.testing.assert_allclose(
        (a @ b).apply(pts), a.apply(b.apply(pts)), atol=1e-9
    )  # __matmul__ is compose


# --- interpolation and chains ---------------------------------------------------------------


def test_interpolation_against_hand_values() -> None:
    buf = TfBuffer()
    buf.set_transform("odom", "base", 10 * S, _yaw(0.0, (0.0, 0.0, 0.0)))
    buf.set_transform("odom", "base", 11 * S, _yaw(math.pi / 2, (2.0, 4.0, -2.0)))
    t = buf.lookup_transform("odom", "base", 10 * S + S // 4)
    np.testing.assert_allclose(t.translation, [0.5, 1.0, -0.5])
    # slerp a quarter of the way from yaw 0 to yaw 90 deg is yaw 22.5 deg
    half = math.radians(22.5) / 2
    np.testing.assert_allclose(t.rotation_xyzw, [0, 0, math.sin(half), math.cos(half)], atol=1e-12)
    # exact samples come back unchanged
    np.testing.assert_allclose(buf.lookup_transform("odom", "base", 11 * S).translation, [2, 4, -2])
    # the reverse lookup is the inverse
    inv = buf.lookup_transform("base", "odom", 10 * S + S // 4)
    np.testing.assert_allclose(inv.as_matrix(), np.linalg.inv(t.as_matrix()), atol=1e-12)


def test_slerp_takes_the_short_way() -> None:
    buf = TfBuffer()
    q = _yaw(math.radians(10)).rotation_xyzw
    buf.set_transform("a", "b", 0 * S + 1, Transform.from_xyz_xyzw([0, 0, 0], q))
    buf.set_transform(
        "a",
        "b",
        2 * S + 1,
        Transform.from_xyz_xyzw([0, 0, 0], -_yaw(math.radians(30)).rotation_xyzw),
    )
    mid = buf.lookup_transform("a", "b", S + 1).as_matrix()
    np.testing.assert_allclose(mid[:3, :3], _rot_z(math.radians(20)), atol=1e-12)


def _robot() -> TfBuffer:
    """map -> odom (static), odom -> base (dynamic), base -> lidar and base -> camera (static)."""
    buf = TfBuffer()
    buf.set_transform(
        "map", "odom", 0, Transform.from_xyz_xyzw([10.0, 0.0, 0.0], [0, 0, 0, 1]), static=True
    )
    buf.set_transform("odom", "base", 1 * S, _yaw(0.0, (0.0, 0.0, 0.0)))
    buf.set_transform("odom", "base", 3 * S, _yaw(math.pi / 2, (4.0, 0.0, 0.0)))
    buf.set_transform("base", "lidar", 0, _yaw(math.pi / 2, (0.5, 0.0, 1.0)), static=True)
    buf.set_transform(
        "/base", "/camera", 0, Transform.from_xyz_xyzw([0.2, 0.1, 0.3], [0, 0, 0, 1]), static=True
    )
    return buf


def test_static_sensor_offset_on_dynamic_chain() -> None:
    buf = _robot()
    # at 2 s: base at (2, 0, 0) in odom with yaw 45 deg; lidar 0.5 m ahead, 1 m up, yaw +90 deg
    map_from_lidar = buf.lookup_transform("map", "lidar", 2 * S)
    p_lidar = np.array([[1.0, 0.0, 0.0]])
    yaw45 = _rot_z(math.pi / 4)
    p_base = _rot_z(math.pi / 2) @ p_lidar[0] + [0.5, 0.0, 1.0]
    p_map = yaw45 @ p_base + [2.0, 0.0, 0.0] + [10.0, 0.0, 0.0]
    np.testing.assert_allclose(map_from_lidar.apply(p_lidar)[0], p_map, atol=1e-12)
    # statics are timeless: the sensor offset holds at any stamp the dynamic edge covers
    base_from_lidar = buf.lookup_transform("base", "lidar", 123 * S)
    np.testing.assert_allclose(base_from_lidar.translation, [0.5, 0.0, 1.0])


def test_sibling_frames_through_common_parent() -> None:
    buf = _robot()
    camera_from_lidar = buf.lookup_transform("camera", "lidar", 2 * S)
    expected = (
        np.linalg.inv(buf.lookup_transform("base", "camera", 0).as_matrix())
        @ buf.lookup_transform("base", "lidar", 0).as_matrix()
    )
    np.testing.assert_allclose(camera_from_lidar.as_matrix(), expected, atol=1e-12)
    np.testing.assert_allclose(camera_from_lidar.translation, [0.3, -0.1, 0.7], atol=1e-12)


def test_same_frame_is_identity_even_when_unknown() -> None:
    buf = TfBuffer()
    assert buf.lookup_transform("map", "/map", 5) == Transform.identity()


def test_frames_and_leading_slash() -> None:
    buf = _robot()
    assert buf.frames() == ["base", "camera", "lidar", "map", "odom"]
    assert buf.can_transform("/map", "camera", 2 * S)


# --- errors ---------------------------------------------------------------------------------


def test_missing_link_names_the_frame() -> None:
    buf = _robot()
    with pytest.raises(LookupError_) as info:
        buf.lookup_transform("map", "imu", 2 * S)
    msg = str(info.value)
    assert "source frame 'imu' does not exist" in msg and "'lidar'" in msg
    assert isinstance(info.value, LookupError)
    with pytest.raises(LookupError_, match="target frame 'world'"):
        buf.lookup_transform("world", "lidar", 2 * S)
    assert not buf.can_transform("world", "lidar", 2 * S)


def test_disconnected_trees() -> None:
    buf = _robot()
    buf.set_transform("earth", "utm", 0, Transform.identity(), static=True)
    with pytest.raises(ConnectivityError) as info:
        buf.lookup_transform("utm", "lidar", 2 * S)
    msg = str(info.value)
    assert "disconnected" in msg and "'map'" in msg and "'earth'" in msg


@pytest.mark.parametrize(("stamp_ns", "direction"), [(S // 2, "past"), (3 * S + 1, "future")])
def test_extrapolation_past_and_future(stamp_ns: int, direction: str) -> None:
    buf = _robot()
    with pytest.raises(ExtrapolationError) as info:
        buf.lookup_transform("map", "lidar", stamp_ns)
    err = info.value
    msg = str(err)
    assert f"extrapolation into the {direction}" in msg
    assert "'odom' -> 'base'" in msg and str(stamp_ns) in msg
    assert "from 1000000000 ns" in msg and "to 3000000000 ns" in msg and "2 samples" in msg
    assert (err.parent, err.child, err.stamp_ns) == ("odom", "base", stamp_ns)
    assert (err.oldest_ns, err.newest_ns) == (S, 3 * S)
    assert not buf.can_transform("map", "lidar", stamp_ns)


def test_single_sample_only_at_its_stamp() -> None:
    buf = TfBuffer()
    buf.set_transform("a", "b", 5 * S, Transform.from_xyz_xyzw([1, 0, 0], [0, 0, 0, 1]))
    assert buf.can_transform("a", "b", 5 * S)
    assert buf.can_transform("a", "b", 0)
    assert not buf.can_transform("a", "b", 5 * S + 1)


def test_latest_common_time() -> None:
    buf = TfBuffer()
    buf.set_transform("map", "odom", 1 * S, Transform.from_xyz_xyzw([0, 0, 0], [0, 0, 0, 1]))
    buf.set_transform("map", "odom", 5 * S, Transform.from_xyz_xyzw([5, 0, 0], [0, 0, 0, 1]))
    buf.set_transform("odom", "base", 2 * S, Transform.from_xyz_xyzw([0, 0, 0], [0, 0, 0, 1]))
    buf.set_transform("odom", "base", 4 * S, Transform.from_xyz_xyzw([0, 2, 0], [0, 0, 0, 1]))
    buf.set_transform(
        "base", "lidar", 0, Transform.from_xyz_xyzw([0, 0, 1], [0, 0, 0, 1]), static=True
    )
    assert buf.latest_common_time("map", "lidar") == 4 * S
    latest = buf.lookup_transform("map", "lidar", 0)
    np.testing.assert_allclose(latest.translation, [3.75, 2.0, 1.0])  # map->odom at 4 s: 3/4 of 5
    # an all-static path is timeless
    assert buf.latest_common_time("base", "lidar") == 0
    np.testing.assert_allclose(buf.lookup_transform("base", "lidar", 0).translation, [0, 0, 1])


def test_cycles_and_second_parents_are_refused() -> None:
    buf = TfBuffer()
    buf.set_transform("a", "b", S, Transform.identity())
    buf.set_transform("b", "c", S, Transform.identity())
    with pytest.raises(CycleError, match="'c' -> 'a' would close a cycle"):
        buf.set_transform("c", "a", S, Transform.identity())
    with pytest.raises(CycleError, match=r"'c' already has parent 'b'.*second parent 'a'"):
        buf.set_transform("a", "c", S, Transform.identity())
    with pytest.raises(CycleError, match="to itself"):
        buf.set_transform("a", "/a", S, Transform.identity())
    with pytest.raises(CycleError, match="'a' -> 'b' is dynamic; refusing a static"):
        buf.set_transform("a", "b", S, Transform.identity(), static=True)
    with pytest.raises(ValueError, match="must not be empty"):
        buf.set_transform("", "x", S, Transform.identity())
    assert buf.frames() == ["a", "b", "c"]  # nothing refused was stored
    assert buf.can_transform("a", "c", S)


def test_static_overwrite_same_parent() -> None:
    buf = TfBuffer()
    buf.set_transform(
        "base", "lidar", 0, Transform.from_xyz_xyzw([1, 0, 0], [0, 0, 0, 1]), static=True
    )
    buf.set_transform(
        "base", "lidar", 99, Transform.from_xyz_xyzw([2, 0, 0], [0, 0, 0, 1]), static=True
    )
    np.testing.assert_allclose(buf.lookup_transform("base", "lidar", 7).translation, [2, 0, 0])


# --- storage: order, pruning, bounded memory --------------------------------------------------


def _pose_at(stamp_ns: int) -> Transform:
    s = stamp_ns / S
    return _yaw(0.1 * s, (s, 2 * s, 0.0))


def test_out_of_order_inserts_match_sorted_inserts() -> None:
    stamps = np.arange(1, 41) * (S // 10)
    shuffled = np.random.default_rng(0).permutation(stamps)
    in_order, out_of_order = TfBuffer(), TfBuffer()
    for s in stamps:
        in_order.set_transform("odom", "base", int(s), _pose_at(int(s)))
    for s in shuffled:
        out_of_order.set_transform("odom", "base", int(s), _pose_at(int(s)))
    for q in np.linspace(stamps[0], stamps[-1], 57).astype(np.int64):
        a = in_order.lookup_transform("odom", "base", int(q)).as_matrix()
        b = out_of_order.lookup_transform("odom", "base", int(q)).as_matrix()
        np.testing.assert_array_equal(a, b)
    # a repeated stamp replaces its sample
    out_of_order.set_transform(
        "odom", "base", int(stamps[3]), Transform.from_xyz_xyzw([9, 9, 9], [0, 0, 0, 1])
    )
    np.testing.assert_array_equal(
        out_of_order.lookup_transform("odom", "base", int(stamps[3])).translation, [9, 9, 9]
    )
    assert out_of_order.sample_count() == len(stamps)


def test_samples_older_than_the_cache_are_dropped_and_counted() -> None:
    buf = TfBuffer(cache_time_s=2.0)
    buf.set_transform("odom", "base", 10 * S, _pose_at(10 * S))
    buf.set_transform("odom", "base", 7 * S, _pose_at(7 * S))  # 3 s older than newest
    assert buf.dropped_old == 1 and buf.sample_count() == 1
    buf.set_transform("odom", "base", 9 * S, _pose_at(9 * S))  # inside the window: kept
    assert buf.sample_count() == 2
    buf.set_transform("odom", "base", 12 * S, _pose_at(12 * S))  # prunes 9 s (< 12 - 2)
    assert buf.sample_count() == 2
    with pytest.raises(ExtrapolationError, match="into the past"):
        buf.lookup_transform("odom", "base", 9 * S + S // 2)


def _drive(buf: TfBuffer, hours: float, rate_hz: int) -> int:
    step = S // rate_hz
    n = int(hours * 3600 * rate_hz)
    t0 = 1_700_000_000 * S
    q = np.array([0.0, 0.0, 0.0, 1.0])
    for i in range(n):
        buf.set_transform("odom", "base", t0 + i * step, Transform(np.array([i * 0.01, 0, 0]), q))
    return t0 + (n - 1) * step


def _check_bounded(buf: TfBuffer, newest_ns: int, rate_hz: int) -> None:
    window = int(buf.cache_time_s * rate_hz) + 1
    assert buf.sample_count() == window
    assert buf.capacity() <= 2 * window + 16
    np.testing.assert_allclose(
        buf.lookup_transform("odom", "base", newest_ns).translation[0],
        (newest_ns - 1_700_000_000 * S) // (S // rate_hz) * 0.01,
    )
    with pytest.raises(ExtrapolationError, match="into the past"):
        buf.lookup_transform("odom", "base", newest_ns - int((buf.cache_time_s + 1) * S))


def test_memory_bounded_over_two_hours_at_10_hz() -> None:
    buf = TfBuffer(cache_time_s=10.0)
    newest = _drive(buf, hours=2.0, rate_hz=10)
    _check_bounded(buf, newest, rate_hz=10)


@pytest.mark.slow
def test_memory_bounded_over_two_hours_at_100_hz() -> None:
    buf = TfBuffer(cache_time_s=10.0)
    newest = _drive(buf, hours=2.0, rate_hz=100)
    _check_bounded(buf, newest, rate_hz=100)


def test_bad_cache_time() -> None:
    with pytest.raises(ValueError, match="cache_time_s"):
        TfBuffer(cache_time_s=0.0)


# --- messages -------------------------------------------------------------------------------


def _tf_message(typestore: Any, items: list[tuple[str, str, int, list[float], list[float]]]) -> Any:
    t = typestore.types
    transforms = []
    for parent, child, stamp_ns, xyz, xyzw in items:
        transforms.append(
            t["geometry_msgs/msg/TransformStamped"](
                header=header(typestore, stamp_ns, parent),
                child_frame_id=child,
                transform=t["geometry_msgs/msg/Transform"](
                    translation=t["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                    rotation=t["geometry_msgs/msg/Quaternion"](
                        x=xyzw[0], y=xyzw[1], z=xyzw[2], w=xyzw[3]
                    ),
                ),
            )
        )
    msg = t["tf2_msgs/msg/TFMessage"](transforms=transforms)
    return through_bytes(typestore, msg)  # as a bag reader would hand it over


@STORES
def test_ingest_rosbags_tf_messages(store: str) -> None:
    ts = typestore(store)
    static = _tf_message(ts, [("base_link", "/velodyne", 0, [0.0, 0.0, 1.5], [0, 0, 0, 1])])
    dynamic_1 = _tf_message(
        ts,
        [
            ("/odom", "base_link", 5 * S + 250_000_000, [1.0, 0.0, 0.0], [0, 0, 0, 1]),
            ("odom", "bad", 5 * S, [math.nan, 0.0, 0.0], [0, 0, 0, 1]),
        ],
    )
    dynamic_2 = _tf_message(
        ts, [("odom", "base_link", 6 * S + 250_000_000, [3.0, 0, 0], [0, 0, 0, 1])]
    )
    buf = TfBuffer()
    assert buf.ingest_tf_message(static, static=True) == 1
    assert buf.ingest_tf_message(dynamic_1, static=False) == 1
    assert buf.ingest_tf_message(dynamic_2, static=False) == 1
    assert buf.rejected == 1
    assert buf.frames() == ["base_link", "odom", "velodyne"]
    t = buf.lookup_transform("odom", "velodyne", 5 * S + 750_000_000)
    np.testing.assert_allclose(t.translation, [2.0, 0.0, 1.5])


def test_concurrent_writer_and_reader_threads() -> None:
    buf = TfBuffer(cache_time_s=100.0)
    ms = S // 1000
    buf.set_transform("odom", "base", ms, Transform.from_xyz_xyzw([1.0, 0, 0]))
    buf.set_transform("base", "lidar", 0, Transform.from_xyz_xyzw([0, 0, 1.0]), static=True)
    errors: list[BaseException] = []

    def write() -> None:
        try:
            for i in range(2, 3000):
                buf.set_transform("odom", "base", i * ms, Transform.from_xyz_xyzw([float(i), 0, 0]))
        except BaseException as err:  # pragma: no cover - reported below
            errors.append(err)

    writer = threading.Thread(target=write)
    writer.start()
    checked = 0
    while writer.is_alive() or checked == 0:
        stamp = buf.latest_common_time("odom", "lidar")
        t = buf.lookup_transform("odom", "lidar", stamp)
        assert t.translation.tolist() == [stamp / ms, 0.0, 1.0]
        checked += 1
    writer.join()
    assert not errors
    assert buf.sample_count() == 2999


def test_rejected_transforms_are_logged_once_per_edge(caplog: pytest.LogCaptureFixture) -> None:
    ts = typestore("ros2")
    buf = TfBuffer()
    buf.set_transform("base", "lidar", 0, Transform.identity(), static=True)
    # the same edge on /tf as well: refused (it is static), counted each time, logged once
    msg = _tf_message(ts, [("base", "lidar", 5 * S, [0.0, 0.0, 0.0], [0, 0, 0, 1])])
    with caplog.at_level("WARNING", logger="rolling_bonxai.adapters.tf"):
        for _ in range(5):
            assert buf.ingest_tf_message(msg, static=False) == 0
    assert buf.rejected == 5
    warnings = [r for r in caplog.records if "skipping transform" in r.getMessage()]
    assert len(warnings) == 1 and "is static" in warnings[0].getMessage()


def test_describe_and_clear() -> None:
    buf = _robot()
    assert buf.describe().splitlines() == [
        "base -> camera: static",
        "base -> lidar: static",
        "map -> odom: static",
        "odom -> base: 2 samples from 1.000 s to 3.000 s",
    ]
    buf.clear()
    assert buf.frames() == [] and buf.describe() == "" and buf.sample_count() == 0
    with pytest.raises(LookupError_):
        buf.lookup_transform("map", "lidar", 0)
    buf.set_transform("base", "lidar", 0, Transform.identity(), static=True)
    assert buf.frames() == ["base", "lidar"]
