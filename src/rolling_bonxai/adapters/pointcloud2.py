"""``sensor_msgs/PointCloud2`` as plain data: decode and encode with numpy, no ROS.

A cloud is ``height`` rows of ``width`` points. Point ``(r, c)`` starts at byte
``r * row_step + c * point_step`` of ``data``; each field sits at its ``offset`` inside the
point and holds ``count`` elements of its ``datatype``, all in the byte order given by
``is_bigendian``. Bytes not covered by a field are padding. ``row_step`` may exceed
``width * point_step`` (padded rows) and the last row may omit that padding.

The layout is checked once, when a :class:`PointCloud2` is built; the decoders then read the
bytes through strided numpy views (no copy) and copy once into the requested dtype.
Integer coordinates are converted as numbers, without any scaling. Non-finite points are kept
(the caller drops them); ``N`` is always ``height * width``.

Encoded clouds are little-endian, unorganized (``height == 1``) and packed: ``x, y, z`` as
FLOAT32 (``point_step`` 12), plus a PCL-packed ``rgb`` FLOAT32 field (``point_step`` 16)
whose bits are ``0x00RRGGBB``, the way RViz and Foxglove read colours.
"""

from __future__ import annotations

import array
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import DTypeLike, NDArray

from rolling_bonxai.errors import RollingBonxaiError

__all__ = [
    "FLOAT32",
    "FLOAT64",
    "INT8",
    "INT16",
    "INT32",
    "UINT8",
    "UINT16",
    "UINT32",
    "PointCloud2",
    "PointCloudLayoutError",
    "PointField",
    "decode_field",
    "decode_rgb",
    "decode_xyz",
    "encode_xyz",
    "encode_xyzrgb",
    "from_ros_message",
    "height_colors",
]

log = logging.getLogger(__name__)

INT8 = 1
UINT8 = 2
INT16 = 3
UINT16 = 4
INT32 = 5
UINT32 = 6
FLOAT32 = 7
FLOAT64 = 8

_DATATYPE_CODES: dict[int, str] = {
    INT8: "i1",
    UINT8: "u1",
    INT16: "i2",
    UINT16: "u2",
    INT32: "i4",
    UINT32: "u4",
    FLOAT32: "f4",
    FLOAT64: "f8",
}
_DATATYPE_NAMES: dict[int, str] = {
    INT8: "INT8",
    UINT8: "UINT8",
    INT16: "INT16",
    UINT16: "UINT16",
    INT32: "INT32",
    UINT32: "UINT32",
    FLOAT32: "FLOAT32",
    FLOAT64: "FLOAT64",
}


class PointCloudLayoutError(RollingBonxaiError, ValueError):
    """A PointCloud2 whose sizes do not add up, or that lacks a requested field.

    The message names the field and the numbers involved (offset, size, ``point_step``,
    ``row_step``, ``len(data)``, ``width``, ``height``).
    """


@dataclass(frozen=True, slots=True)
class PointField:
    """One ``sensor_msgs/PointField``.

    Attributes:
        name: Field name (``"x"``, ``"intensity"``, ...).
        offset: Byte offset of the field inside a point.
        datatype: One of ``INT8`` .. ``FLOAT64`` (1..8).
        count: Number of elements; ``0`` is read as ``1`` (some drivers write 0).
    """

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass(frozen=True, slots=True, eq=False)
class PointCloud2:
    """A ``sensor_msgs/PointCloud2`` as plain data (no ROS types).

    Compared by identity (``data`` may be a numpy array, which has no single truth value).

    The layout is validated on construction (every field with a known datatype fits in
    ``point_step``, rows fit in ``row_step``, ``data`` holds ``height`` rows); a
    :class:`PointCloudLayoutError` says which number is wrong.

    Attributes:
        frame_id: Frame of the points (header ``frame_id``).
        stamp_ns: Header stamp, ns (``sec * 10**9 + nanosec``).
        height: Number of rows (1 for an unorganized cloud).
        width: Points per row.
        fields: The point fields, in any order.
        is_bigendian: Byte order of every field.
        point_step: Bytes per point.
        row_step: Bytes per row (``>= width * point_step``).
        data: The raw bytes; any object with the buffer protocol (bytes, memoryview, a
            uint8 numpy array).
        is_dense: True when the cloud claims to hold no invalid points.
    """

    frame_id: str
    stamp_ns: int
    height: int
    width: int
    fields: tuple[PointField, ...]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: bytes | memoryview | NDArray[np.uint8]
    is_dense: bool = False

    def __post_init__(self) -> None:
        _check_layout(self)

    @property
    def num_points(self) -> int:
        """``height * width``."""
        return self.height * self.width

    def field(self, name: str) -> PointField:
        """The first field called ``name``.

        Raises:
            PointCloudLayoutError: No such field; the message lists the fields present.
        """
        for f in self.fields:
            if f.name == name:
                return f
        present = ", ".join(repr(f.name) for f in self.fields) or "none"
        raise PointCloudLayoutError(
            f"PointCloud2 in frame {self.frame_id!r} has no field {name!r}; "
            f"fields present: {present}"
        )


def _nbytes(data: object) -> int:
    if isinstance(data, np.ndarray):
        return int(data.nbytes)
    return memoryview(data).nbytes  # type: ignore[arg-type]


def _check_layout(cloud: PointCloud2) -> None:
    h, w, ps, rs = cloud.height, cloud.width, cloud.point_step, cloud.row_step
    if h < 0 or w < 0:
        raise PointCloudLayoutError(f"PointCloud2 height {h} and width {w} must be >= 0")
    if ps < 0 or rs < 0:
        raise PointCloudLayoutError(f"PointCloud2 point_step {ps} and row_step {rs} must be >= 0")
    for f in cloud.fields:
        code = _DATATYPE_CODES.get(f.datatype)
        if code is None:
            continue  # unknown datatypes are tolerated until someone decodes that field
        if f.offset < 0:
            raise PointCloudLayoutError(f"field {f.name!r} has a negative offset {f.offset}")
        size = int(code[1]) * max(f.count, 1)
        if f.offset + size > ps:
            raise PointCloudLayoutError(
                f"field {f.name!r} at offset {f.offset} ({size} bytes: "
                f"{max(f.count, 1)} x {_DATATYPE_NAMES[f.datatype]}) does not fit in "
                f"point_step {ps}"
            )
    if h * w == 0:
        return
    if rs < w * ps:
        raise PointCloudLayoutError(
            f"row_step {rs} is smaller than width {w} x point_step {ps} = {w * ps}"
        )
    n = _nbytes(cloud.data)
    needed = (h - 1) * rs + w * ps
    if n < needed or n > h * rs:
        raise PointCloudLayoutError(
            f"len(data) {n} does not match height {h} x row_step {rs} = {h * rs} "
            f"(width {w}, point_step {ps}; at least {needed} bytes are needed)"
        )


def _stamp_ns(stamp: Any) -> int:
    sec = getattr(stamp, "sec", None)
    if sec is None:
        sec = stamp.secs  # rospy-style Time
        nsec = stamp.nsecs
    else:
        nsec = stamp.nanosec
    return int(sec) * 1_000_000_000 + int(nsec)


def _as_bytes_like(data: Any) -> bytes | memoryview | NDArray[np.uint8]:
    if isinstance(data, np.ndarray):
        if data.dtype == np.uint8 and data.ndim == 1:
            return data
        return np.ascontiguousarray(data).view(np.uint8).reshape(-1)
    if isinstance(data, bytes | bytearray | memoryview | array.array):
        return memoryview(data).cast("B")
    return np.asarray(data, dtype=np.uint8)  # a list of ints (e.g. some IDL bindings)


def from_ros_message(msg: Any) -> PointCloud2:
    """Turn any PointCloud2-shaped message into a :class:`PointCloud2`.

    Duck-typed: works for rosbags-deserialized messages, rclpy messages and DDS IDL objects
    alike (``msg.header.stamp.sec/.nanosec``, ``msg.header.frame_id``,
    ``msg.fields[i].name/.offset/.datatype/.count``, ``msg.data`` as bytes, ``array.array``,
    a uint8 numpy array or a list of ints). The bytes are not copied unless ``data`` is a
    list.

    Raises:
        PointCloudLayoutError: The layout does not add up.
    """
    fields = tuple(
        PointField(str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields
    )
    return PointCloud2(
        frame_id=str(msg.header.frame_id),
        stamp_ns=_stamp_ns(msg.header.stamp),
        height=int(msg.height),
        width=int(msg.width),
        fields=fields,
        is_bigendian=bool(msg.is_bigendian),
        point_step=int(msg.point_step),
        row_step=int(msg.row_step),
        data=_as_bytes_like(msg.data),
        is_dense=bool(msg.is_dense),
    )


def _field_dtype(cloud: PointCloud2, f: PointField) -> np.dtype[Any]:
    code = _DATATYPE_CODES.get(f.datatype)
    if code is None:
        raise PointCloudLayoutError(
            f"field {f.name!r} has unknown datatype {f.datatype} (expected 1..8: "
            + ", ".join(f"{v}={k}" for k, v in _DATATYPE_NAMES.items())
            + ")"
        )
    return np.dtype((">" if cloud.is_bigendian else "<") + code)


def _view(cloud: PointCloud2, offset: int, dtype: np.dtype[Any], count: int) -> NDArray[Any]:
    """A (height, width, count) strided view of ``count`` elements starting at ``offset``."""
    return np.ndarray(
        shape=(cloud.height, cloud.width, count),
        dtype=dtype,
        buffer=cloud.data,
        offset=offset,
        strides=(cloud.row_step, cloud.point_step, dtype.itemsize),
    )


def decode_xyz(cloud: PointCloud2, *, dtype: DTypeLike = np.float64) -> NDArray[Any]:
    """The ``x, y, z`` fields of every point.

    When ``x, y, z`` share a datatype and sit one element apart (the usual layout), this is
    one strided view of the bytes and one ``astype``; otherwise each coordinate is copied
    on its own.

    Args:
        cloud: The cloud.
        dtype: Output dtype (float64 by default).

    Returns:
        (N, 3) array, ``N = height * width``, row-major over (row, column), in the cloud's
        frame and units; non-finite rows are kept.

    Raises:
        PointCloudLayoutError: ``x``, ``y`` or ``z`` is missing (the message lists the fields
            present) or has an unknown datatype.
    """
    fx, fy, fz = cloud.field("x"), cloud.field("y"), cloud.field("z")
    n = cloud.num_points
    if n == 0:
        return np.zeros((0, 3), dtype=dtype)
    dx, dy, dz = (_field_dtype(cloud, f) for f in (fx, fy, fz))
    step = dx.itemsize
    # signalling NaNs (garbage bytes) raise "invalid" when cast; they come out as quiet NaNs
    with np.errstate(invalid="ignore"):
        if dx == dy == dz and fy.offset == fx.offset + step and fz.offset == fx.offset + 2 * step:
            view = _view(cloud, fx.offset, dx, 3)
            if not dx.isnative and dx.newbyteorder("=") != np.dtype(dtype):
                view = view.astype(dx.newbyteorder("="))  # swap apart from the cast: 2x faster
            return view.astype(dtype).reshape(n, 3)
        out = np.zeros((cloud.height, cloud.width, 3), dtype=dtype)
        for i, (f, dt) in enumerate(((fx, dx), (fy, dy), (fz, dz))):
            out[:, :, i] = _view(cloud, f.offset, dt, 1)[:, :, 0]
    return out.reshape(n, 3)


def decode_field(cloud: PointCloud2, name: str) -> NDArray[Any]:
    """One field of every point, as a native-endian copy.

    Args:
        cloud: The cloud.
        name: Field name.

    Returns:
        (N,) array when the field's ``count`` is 0 or 1, else (N, count); dtype is the
        field's datatype in native byte order.

    Raises:
        PointCloudLayoutError: No such field (the message lists the fields present), or its
            datatype is unknown.
    """
    f = cloud.field(name)
    dt = _field_dtype(cloud, f)
    count = max(f.count, 1)
    n = cloud.num_points
    if n == 0:
        return np.zeros((0,) if count == 1 else (0, count), dtype=dt.newbyteorder("="))
    values = _view(cloud, f.offset, dt, count).astype(dt.newbyteorder("="))
    return values.reshape(n) if count == 1 else values.reshape(n, count)


def decode_rgb(cloud: PointCloud2) -> NDArray[np.uint8]:
    """The PCL-packed colour of every point.

    Reads the field ``rgb`` (or else ``rgba``), FLOAT32 or UINT32, whose 32 bits are
    ``0xAARRGGBB``.

    Returns:
        (N, 3) uint8 ``r, g, b``.

    Raises:
        PointCloudLayoutError: Neither field exists, or it is not 4 bytes wide.
    """
    name = "rgb" if any(f.name == "rgb" for f in cloud.fields) else "rgba"
    values = decode_field(cloud, name)
    if values.ndim != 1 or values.dtype.itemsize != 4:
        raise PointCloudLayoutError(
            f"field {name!r} must be one 4-byte element (FLOAT32 or UINT32) to hold packed "
            f"colour; it has dtype {values.dtype} and shape {values.shape}"
        )
    bits = values.view(np.uint32)
    rgb = np.zeros((bits.shape[0], 3), dtype=np.uint8)
    rgb[:, 0] = (bits >> 16) & 0xFF
    rgb[:, 1] = (bits >> 8) & 0xFF
    rgb[:, 2] = bits & 0xFF
    return rgb


def _check_points(points: NDArray[Any]) -> NDArray[np.float32]:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3); got {pts.shape}")
    return np.ascontiguousarray(pts, dtype="<f4")  # explicit little-endian, as the cloud says


_XYZ_FIELDS = (
    PointField("x", 0, FLOAT32),
    PointField("y", 4, FLOAT32),
    PointField("z", 8, FLOAT32),
)


def encode_xyz(points: NDArray[Any], *, frame_id: str, stamp_ns: int) -> PointCloud2:
    """Pack points into an unorganized little-endian FLOAT32 ``x, y, z`` cloud.

    Args:
        points: (N, 3) coordinates in ``frame_id``, metres; converted to float32.
        frame_id: Header frame.
        stamp_ns: Header stamp, ns.

    Returns:
        A cloud with ``point_step`` 12, ``height`` 1, ``width`` N; ``is_dense`` is True when
        every coordinate is finite. ``data`` is a uint8 array.
    """
    pts = _check_points(points)
    n = pts.shape[0]
    data = pts.view(np.uint8).reshape(-1)
    return PointCloud2(
        frame_id=frame_id,
        stamp_ns=int(stamp_ns),
        height=1,
        width=n,
        fields=_XYZ_FIELDS,
        is_bigendian=False,
        point_step=12,
        row_step=12 * n,
        data=data,
        is_dense=bool(np.isfinite(pts).all()),
    )


def encode_xyzrgb(
    points: NDArray[Any], rgb: NDArray[np.uint8], *, frame_id: str, stamp_ns: int
) -> PointCloud2:
    """Pack points and colours into an unorganized little-endian ``x, y, z, rgb`` cloud.

    ``rgb`` is the PCL-packed FLOAT32 field whose bits are ``0x00RRGGBB``, as RViz and
    Foxglove read it.

    Args:
        points: (N, 3) coordinates in ``frame_id``, metres; converted to float32.
        rgb: (N, 3) uint8 colours.
        frame_id: Header frame.
        stamp_ns: Header stamp, ns.

    Returns:
        A cloud with ``point_step`` 16, ``height`` 1, ``width`` N.
    """
    pts = _check_points(points)
    colours = np.asarray(rgb)
    if colours.shape != pts.shape:
        raise ValueError(f"rgb must have shape {pts.shape} like points; got {colours.shape}")
    if colours.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8; got {colours.dtype}")
    n = pts.shape[0]
    records = np.zeros((n, 4), dtype="<f4")  # x, y, z, then rgb whose bits are 0x00RRGGBB
    records[:, :3] = pts
    c = colours.astype(np.uint32)
    records.view("<u4")[:, 3] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    fields = (*_XYZ_FIELDS, PointField("rgb", 12, FLOAT32))
    return PointCloud2(
        frame_id=frame_id,
        stamp_ns=int(stamp_ns),
        height=1,
        width=n,
        fields=fields,
        is_bigendian=False,
        point_step=16,
        row_step=16 * n,
        data=records.view(np.uint8).reshape(-1),
        is_dense=bool(np.isfinite(pts).all()),
    )


# Anchor colours of a turbo-like ramp (dark blue → cyan → green → yellow → red), chosen by
# eye; lightness rises then falls so low and high ends stay distinguishable.
_RAMP_RGB = np.array(
    [
        (48, 18, 59),
        (65, 105, 225),
        (30, 190, 235),
        (40, 235, 160),
        (150, 250, 60),
        (245, 200, 40),
        (245, 110, 25),
        (190, 30, 10),
        (122, 4, 3),
    ],
    dtype=np.float64,
)
_RAMP_LUT = np.stack(
    [
        np.rint(np.interp(np.linspace(0.0, 1.0, 256), np.linspace(0.0, 1.0, 9), _RAMP_RGB[:, c]))
        for c in range(3)
    ],
    axis=1,
).astype(np.uint8)
"""(256, 3) uint8: the ramp sampled at 256 even steps."""
_RAMP_LUT_PACKED = np.concatenate([_RAMP_LUT, np.zeros((256, 1), np.uint8)], axis=1).view(
    np.uint32
)[:, 0]
"""(256,) the same colours as 4-byte words (r, g, b, 0 in memory order) for one fast gather."""


def height_colors(z: NDArray[Any]) -> NDArray[np.uint8]:
    """Colour points by height with a turbo-like ramp from ``min(z)`` to ``max(z)``.

    Args:
        z: (N,) heights, metres. Non-finite values get the lowest colour; when every finite
            height is equal, all points get the middle colour.

    Returns:
        (N, 3) uint8 ``r, g, b`` (256 levels along the ramp).
    """
    heights = np.asarray(z, dtype=np.float64).reshape(-1)
    n = heights.shape[0]
    finite = np.isfinite(heights)
    all_finite = bool(finite.all())
    good = heights if all_finite else heights[finite]
    level = np.zeros(n, dtype=np.float64)
    if good.size:
        lo, hi = float(good.min()), float(good.max())
        scaled = (good - lo) * (255.0 / (hi - lo)) + 0.5 if hi > lo else np.full(good.size, 128.0)
        if all_finite:
            level = scaled
        else:
            level[finite] = scaled
    rgb0 = np.take(_RAMP_LUT_PACKED, level.astype(np.intp))
    return np.ascontiguousarray(rgb0.view(np.uint8).reshape(n, 4)[:, :3])
