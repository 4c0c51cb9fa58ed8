"""Tests of the PointCloud2 codec, with clouds laid out by numpy structured arrays."""

from __future__ import annotations

import array
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numpy.typing import NDArray

from rolling_bonxai.adapters import (
    PointCloud2,
    PointCloudLayoutError,
    PointField,
    decode_field,
    decode_rgb,
    decode_xyz,
    encode_xyz,
    encode_xyzrgb,
    from_ros_message,
    height_colors,
)
from rolling_bonxai.adapters.pointcloud2 import FLOAT32, FLOAT64, INT16, UINT8
from rolling_bonxai.errors import RollingBonxaiError
from tests.adapters.rosmsgs import STORES, header, through_bytes, typestore

# sensor_msgs/PointField datatypes by (numpy kind, itemsize), written out independently.
_DATATYPE = {
    ("i", 1): 1,
    ("u", 1): 2,
    ("i", 2): 3,
    ("u", 2): 4,
    ("i", 4): 5,
    ("u", 4): 6,
    ("f", 4): 7,
    ("f", 8): 8,
}


def _fields(dtype: np.dtype[Any]) -> tuple[PointField, ...]:
    out = []
    assert dtype.fields is not None
    for name, (sub, offset, *_) in dtype.fields.items():
        base, shape = (sub.base, sub.shape) if sub.shape else (sub, ())
        count = int(np.prod(shape)) if shape else 1
        out.append(PointField(name, offset, _DATATYPE[(base.kind, base.itemsize)], count))
    return tuple(out)


def _cloud(
    records: NDArray[Any], *, row_pad: int = 0, bigendian: bool = False, trim_last: bool = False
) -> PointCloud2:
    """A cloud whose rows are the rows of the (H, W) structured array ``records``."""
    h, w = records.shape
    point_step = records.dtype.itemsize
    rows = [records[r].tobytes() + b"\xee" * row_pad for r in range(h)]
    data = b"".join(rows)
    if trim_last:
        data = data[: len(data) - row_pad]
    return PointCloud2(
        frame_id="lidar",
        stamp_ns=1_700_000_000_123_456_789,
        height=h,
        width=w,
        fields=_fields(records.dtype),
        is_bigendian=bigendian,
        point_step=point_step,
        row_step=w * point_step + row_pad,
        data=data,
    )


def _xyz(records: NDArray[Any]) -> NDArray[np.float64]:
    flat = records.reshape(-1)
    return np.stack([flat["x"], flat["y"], flat["z"]], axis=1).astype(np.float64)


def _rng_values(n: int, seed: int = 0) -> NDArray[np.float64]:
    return np.random.default_rng(seed).uniform(-50, 50, size=(n, 3))


def test_big_endian_float64_with_padding() -> None:
    dt = np.dtype(
        {
            "names": ["x", "y", "z", "intensity"],
            "formats": [">f8", ">f8", ">f8", ">f4"],
            "offsets": [0, 8, 16, 28],
            "itemsize": 40,
        }
    )
    rec = np.zeros((1, 37), dtype=dt)
    vals = _rng_values(37)
    rec["x"][0], rec["y"][0], rec["z"][0] = vals.T
    rec["intensity"][0] = np.arange(37, dtype=np.float32)
    cloud = _cloud(rec, bigendian=True)
    np.testing.assert_array_equal(decode_xyz(cloud), vals)
    intensity = decode_field(cloud, "intensity")
    assert intensity.dtype == np.float32 and intensity.dtype.isnative
    np.testing.assert_array_equal(intensity, np.arange(37, dtype=np.float32))
    # the same bytes read little-endian give other numbers: the byte order is honoured
    swapped = PointCloud2(**{**_asdict(cloud), "is_bigendian": False})
    assert not np.array_equal(decode_xyz(swapped), vals)


def _asdict(cloud: PointCloud2) -> dict[str, Any]:
    return {name: getattr(cloud, name) for name in PointCloud2.__dataclass_fields__}


def test_organized_cloud_with_nans_and_row_padding() -> None:
    dt = np.dtype(
        {
            "names": ["x", "y", "z", "rgb"],
            "formats": ["<f4", "<f4", "<f4", "<f4"],
            "offsets": [0, 4, 8, 16],
            "itemsize": 32,
        }
    )
    h, w = 4, 5
    rec = np.zeros((h, w), dtype=dt)
    vals = _rng_values(h * w, seed=1).astype(np.float32).reshape(h, w, 3)
    vals[1, 2] = np.nan
    vals[3, :] = np.nan
    rec["x"], rec["y"], rec["z"] = vals[..., 0], vals[..., 1], vals[..., 2]
    cloud = _cloud(rec, row_pad=7)
    xyz = decode_xyz(cloud)
    assert xyz.shape == (h * w, 3) and xyz.dtype == np.float64
    np.testing.assert_array_equal(xyz, vals.reshape(-1, 3).astype(np.float64))
    assert np.isnan(xyz[1 * w + 2]).all() and np.isnan(xyz[3 * w :]).all()
    assert np.isfinite(xyz[: 3 * w]).sum() == (3 * w - 1) * 3
    f32 = decode_xyz(cloud, dtype=np.float32)
    assert f32.dtype == np.float32 and f32.flags.c_contiguous
    # the last row may omit its padding
    trimmed = _cloud(rec, row_pad=7, trim_last=True)
    np.testing.assert_array_equal(decode_xyz(trimmed), xyz)


def test_int16_coordinates_are_converted_as_numbers() -> None:
    dt = np.dtype(
        {
            "names": ["ring", "x", "y", "z"],
            "formats": ["<u2", "<i2", "<i2", "<i2"],
            "offsets": [0, 2, 4, 6],
            "itemsize": 10,
        }
    )
    rec = np.zeros((1, 6), dtype=dt)
    rec["x"][0] = [-32768, -1, 0, 1, 32767, 5]
    rec["y"][0] = [1, 2, 3, 4, 5, 6]
    rec["z"][0] = [-7, -8, -9, 10, 11, 12]
    rec["ring"][0] = np.arange(6)
    cloud = _cloud(rec)
    assert [f.datatype for f in cloud.fields[1:]] == [INT16] * 3
    np.testing.assert_array_equal(decode_xyz(cloud), _xyz(rec))
    np.testing.assert_array_equal(decode_field(cloud, "ring"), np.arange(6, dtype=np.uint16))


def test_mixed_types_and_scattered_offsets() -> None:
    dt = np.dtype(
        {
            "names": ["z", "x", "y"],
            "formats": ["<i4", "<f4", "<f8"],
            "offsets": [20, 1, 8],
            "itemsize": 28,
        }
    )
    rec = np.zeros((3, 4), dtype=dt.newbyteorder("<"))  # one byte order for the whole cloud
    rec["x"] = np.arange(12).reshape(3, 4) * 0.5
    rec["y"] = -np.arange(12).reshape(3, 4)
    rec["z"] = np.arange(12).reshape(3, 4) * 100
    cloud = _cloud(rec, row_pad=3)
    np.testing.assert_array_equal(decode_xyz(cloud), _xyz(rec))


def test_fields_with_count_above_one() -> None:
    dt = np.dtype(
        {
            "names": ["x", "y", "z", "normal", "tags"],
            "formats": ["<f4", "<f4", "<f4", ("<f4", (3,)), ("u1", (5,))],
            "offsets": [0, 4, 8, 12, 24],
            "itemsize": 32,
        }
    )
    rec = np.zeros((2, 3), dtype=dt)
    rec["x"] = 1.5
    rec["normal"] = np.arange(18, dtype=np.float32).reshape(2, 3, 3)
    rec["tags"] = np.arange(30, dtype=np.uint8).reshape(2, 3, 5)
    cloud = _cloud(rec)
    assert cloud.field("normal").count == 3 and cloud.field("tags").datatype == UINT8
    normal = decode_field(cloud, "normal")
    assert normal.shape == (6, 3)
    np.testing.assert_array_equal(normal, np.arange(18, dtype=np.float32).reshape(6, 3))
    np.testing.assert_array_equal(
        decode_field(cloud, "tags"), np.arange(30, dtype=np.uint8).reshape(6, 5)
    )
    np.testing.assert_array_equal(decode_xyz(cloud)[:, 0], np.full(6, 1.5))


def test_empty_cloud() -> None:
    cloud = encode_xyz(np.zeros((0, 3)), frame_id="m", stamp_ns=0)
    assert decode_xyz(cloud).shape == (0, 3)
    assert decode_field(cloud, "x").shape == (0,)


def test_encode_xyz_round_trip_and_layout() -> None:
    pts = _rng_values(100, seed=3)
    pts[5] = np.nan
    cloud = encode_xyz(pts, frame_id="map", stamp_ns=42)
    assert (cloud.frame_id, cloud.stamp_ns, cloud.height, cloud.width) == ("map", 42, 1, 100)
    assert (cloud.point_step, cloud.row_step, cloud.is_bigendian) == (12, 1200, False)
    assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
        ("x", 0, FLOAT32, 1),
        ("y", 4, FLOAT32, 1),
        ("z", 8, FLOAT32, 1),
    ]
    assert not cloud.is_dense
    raw = np.frombuffer(bytes(cloud.data), dtype="<f4").reshape(100, 3)
    np.testing.assert_array_equal(raw, pts.astype(np.float32))
    np.testing.assert_array_equal(decode_xyz(cloud), pts.astype(np.float32).astype(np.float64))


def test_encode_xyzrgb_packs_pcl_rgb() -> None:
    pts = _rng_values(10, seed=4)
    rgb = np.random.default_rng(5).integers(0, 256, size=(10, 3)).astype(np.uint8)
    cloud = encode_xyzrgb(pts, rgb, frame_id="map", stamp_ns=7)
    assert (cloud.point_step, cloud.row_step) == (16, 160)
    assert cloud.field("rgb") == PointField("rgb", 12, FLOAT32, 1)
    # read the bytes back independently: rgb is float32 whose bits are 0x00RRGGBB
    raw = np.frombuffer(bytes(cloud.data), dtype=[("xyz", "<f4", (3,)), ("rgb", "<f4")])
    bits = raw["rgb"].view("<u4")
    expected = (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2]
    np.testing.assert_array_equal(bits, expected)
    np.testing.assert_array_equal(raw["xyz"], pts.astype(np.float32))
    np.testing.assert_array_equal(decode_rgb(cloud), rgb)
    assert decode_field(cloud, "rgb").dtype == np.float32


def test_encode_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        encode_xyz(np.zeros((4, 2)), frame_id="m", stamp_ns=0)
    with pytest.raises(ValueError, match="rgb must have shape"):
        encode_xyzrgb(np.zeros((4, 3)), np.zeros((3, 3), np.uint8), frame_id="m", stamp_ns=0)
    with pytest.raises(ValueError, match="uint8"):
        encode_xyzrgb(np.zeros((4, 3)), np.zeros((4, 3)), frame_id="m", stamp_ns=0)  # type: ignore[arg-type]


@settings(max_examples=50, deadline=None)
@given(
    hnp.arrays(
        np.float32,
        st.tuples(st.integers(0, 40), st.just(3)),
        elements=st.floats(width=32, allow_nan=True, allow_infinity=True),
    )
)
def test_encode_decode_round_trip(points: NDArray[np.float32]) -> None:
    cloud = encode_xyz(points, frame_id="f", stamp_ns=1)
    back = decode_xyz(cloud, dtype=np.float32)
    np.testing.assert_array_equal(back, points)
    assert cloud.is_dense == bool(np.isfinite(points).all())


# --- layout errors name the numbers ---------------------------------------------------------


def _xyz16() -> tuple[PointField, ...]:
    return (PointField("x", 0, FLOAT32), PointField("y", 4, FLOAT32), PointField("z", 8, FLOAT32))


def _make(**kw: Any) -> PointCloud2:
    base: dict[str, Any] = {
        "frame_id": "s",
        "stamp_ns": 0,
        "height": 1,
        "width": 4,
        "fields": _xyz16(),
        "is_bigendian": False,
        "point_step": 16,
        "row_step": 64,
        "data": bytes(64),
    }
    base.update(kw)
    return PointCloud2(**base)


def test_field_past_point_step() -> None:
    fields = (PointField("x", 14, FLOAT32), *_xyz16()[1:])
    with pytest.raises(PointCloudLayoutError) as info:
        _make(fields=fields)
    msg = str(info.value)
    assert "field 'x' at offset 14 (4 bytes" in msg and "point_step 16" in msg
    assert isinstance(info.value, RollingBonxaiError) and isinstance(info.value, ValueError)


def test_field_count_past_point_step() -> None:
    fields = (*_xyz16(), PointField("normal", 8, FLOAT64, 2))
    with pytest.raises(
        PointCloudLayoutError, match=r"'normal' at offset 8 \(16 bytes: 2 x FLOAT64"
    ):
        _make(fields=fields)


def test_row_step_too_small() -> None:
    with pytest.raises(PointCloudLayoutError, match=r"row_step 60 .* width 4 x point_step 16 = 64"):
        _make(row_step=60, data=bytes(60))


def test_data_length_mismatch() -> None:
    with pytest.raises(PointCloudLayoutError) as info:
        _make(height=2, width=4, row_step=70, data=bytes(100))
    msg = str(info.value)
    assert "len(data) 100" in msg and "height 2 x row_step 70 = 140" in msg
    assert "at least 134" in msg
    with pytest.raises(PointCloudLayoutError, match="len\\(data\\) 65"):
        _make(data=bytes(65))


def test_missing_field_lists_fields_present() -> None:
    cloud = _make(fields=(PointField("x", 0, FLOAT32), PointField("intensity", 4, FLOAT32)))
    with pytest.raises(
        PointCloudLayoutError, match="no field 'y'; fields present: 'x', 'intensity'"
    ):
        decode_xyz(cloud)
    with pytest.raises(PointCloudLayoutError, match="no field 'rgba'"):
        decode_rgb(cloud)


def test_unknown_datatype_only_fails_when_decoded() -> None:
    cloud = _make(fields=(*_xyz16(), PointField("weird", 12, 42)))
    assert decode_xyz(cloud).shape == (4, 3)
    with pytest.raises(PointCloudLayoutError, match="'weird' has unknown datatype 42"):
        decode_field(cloud, "weird")


def test_negative_sizes() -> None:
    with pytest.raises(PointCloudLayoutError, match="height -1"):
        _make(height=-1)
    with pytest.raises(PointCloudLayoutError, match="negative offset -4"):
        _make(fields=(PointField("x", -4, FLOAT32),))


# --- messages from ROS-like sources ---------------------------------------------------------


def _message(data: Any) -> SimpleNamespace:
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=12, nanosec=345), frame_id="velo"),
        height=1,
        width=2,
        fields=[
            SimpleNamespace(name=n, offset=o, datatype=7, count=1)
            for n, o in zip("xyz", (0, 4, 8), strict=True)
        ],
        is_bigendian=False,
        point_step=12,
        row_step=24,
        data=data,
        is_dense=True,
    )


@pytest.mark.parametrize("kind", ["bytes", "list", "array", "ndarray", "memoryview"])
def test_from_duck_typed_message(kind: str) -> None:
    raw = np.array([[1, 2, 3], [4, 5, 6]], dtype="<f4").tobytes()
    data: Any = {
        "bytes": raw,
        "list": list(raw),
        "array": array.array("B", raw),
        "ndarray": np.frombuffer(raw, dtype=np.uint8),
        "memoryview": memoryview(raw),
    }[kind]
    cloud = from_ros_message(_message(data))
    assert (cloud.frame_id, cloud.stamp_ns, cloud.is_dense) == ("velo", 12_000_000_345, True)
    np.testing.assert_array_equal(decode_xyz(cloud), [[1, 2, 3], [4, 5, 6]])


@STORES
def test_from_rosbags_message_is_zero_copy(store: str) -> None:
    ts = typestore(store)
    t = ts.types
    dt = np.dtype(
        {
            "names": ["x", "y", "z", "i"],
            "formats": ["<f4"] * 4,
            "offsets": [0, 4, 8, 12],
            "itemsize": 16,
        }
    )
    rec = np.zeros(5, dtype=dt)
    rec["x"] = np.arange(5)
    fields = [
        t["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=7, count=1)
        for n, o in (("x", 0), ("y", 4), ("z", 8), ("i", 12))
    ]
    head = header(ts, 3_000_000_009, "/os_sensor")
    msg = t["sensor_msgs/msg/PointCloud2"](
        header=head,
        height=1,
        width=5,
        fields=fields,
        is_bigendian=False,
        point_step=16,
        row_step=80,
        data=rec.view(np.uint8),
        is_dense=True,
    )
    back: Any = through_bytes(ts, msg)
    cloud = from_ros_message(back)
    assert np.shares_memory(np.asarray(cloud.data), back.data)
    assert cloud.frame_id == "/os_sensor" and cloud.stamp_ns == 3_000_000_009
    np.testing.assert_array_equal(decode_xyz(cloud)[:, 0], np.arange(5))


# --- colours --------------------------------------------------------------------------------


def test_height_colors_ramp() -> None:
    z = np.array([0.0, 10.0, 5.0, np.nan, 2.5])
    rgb = height_colors(z)
    assert rgb.shape == (5, 3) and rgb.dtype == np.uint8
    assert rgb[0].tolist() == [48, 18, 59]  # lowest: dark blue
    assert rgb[1].tolist() == [122, 4, 3]  # highest: dark red
    assert rgb[3].tolist() == rgb[0].tolist()  # NaN: lowest colour
    assert len({tuple(c) for c in height_colors(np.linspace(0, 1, 50)).tolist()}) > 30
    flat = height_colors(np.full(4, 3.0))
    assert (flat == flat[0]).all() and flat[0].tolist() != [48, 18, 59]
    assert height_colors(np.zeros(0)).shape == (0, 3)


_NUMPY_CODES = ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"]


@st.composite
def _layouts(draw: st.DrawFn) -> tuple[NDArray[Any], int, bool]:
    """A random structured layout: field order, types, counts, padding, byte order, rows."""
    order = ">" if draw(st.booleans()) else "<"
    names = ["x", "y", "z"] + [f"extra{i}" for i in range(draw(st.integers(0, 2)))]
    names = draw(st.permutations(names))
    formats: list[Any] = []
    offsets: list[int] = []
    offset = 0
    for name in names:
        offset += draw(st.integers(0, 3))  # padding before the field (unaligned on purpose)
        code = order + draw(st.sampled_from(_NUMPY_CODES))
        count = 1 if name in "xyz" else draw(st.integers(1, 3))
        formats.append(code if count == 1 else (code, (count,)))
        offsets.append(offset)
        offset += np.dtype(code).itemsize * count
    itemsize = offset + draw(st.integers(0, 5))
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize})
    h, w = draw(st.integers(1, 3)), draw(st.integers(0, 5))
    raw = draw(st.binary(min_size=h * w * itemsize, max_size=h * w * itemsize))
    records = np.frombuffer(raw, dtype=dt).reshape(h, w).copy()
    return records, draw(st.integers(0, 6)), order == ">"


@settings(max_examples=150, deadline=None)
@given(_layouts())
def test_decode_any_layout(layout: tuple[NDArray[Any], int, bool]) -> None:
    records, row_pad, bigendian = layout
    cloud = _cloud(records, row_pad=row_pad, bigendian=bigendian)
    flat = records.reshape(-1)
    with np.errstate(invalid="ignore"):  # random bytes include signalling NaNs
        expected = np.stack([flat[c].astype(np.float64) for c in "xyz"], axis=1).reshape(-1, 3)
    np.testing.assert_array_equal(decode_xyz(cloud), expected)
    assert decode_xyz(cloud).flags.c_contiguous
    for name in records.dtype.names or ():
        got = decode_field(cloud, name)
        want = flat[name]
        assert got.dtype.isnative and got.dtype == want.dtype.newbyteorder("=")
        np.testing.assert_array_equal(got, want)
