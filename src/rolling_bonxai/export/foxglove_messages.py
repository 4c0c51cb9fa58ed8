"""Foxglove messages built from the server's plain outputs (pure: values in, messages out).

Every builder takes numpy arrays or the dataclasses of :mod:`rolling_bonxai.pipeline.outputs`
and returns a message of Foxglove's own schemas (``foxglove.PointCloud``,
``foxglove.SceneUpdate``, ``foxglove.FrameTransforms``) or a JSON document with its JSON
Schema. Points are in the map frame, metres; stamps are int ns. This module imports
``foxglove`` (the ``viz`` extra) at the top: import it only after checking the extra
(:func:`rolling_bonxai.export.foxglove.require_foxglove`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Final

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    PointCloud,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    Timestamp,
    Vector3,
)
from numpy.typing import NDArray

from rolling_bonxai.pipeline.outputs import ChunkMarkersOut

__all__ = [
    "POINT_DTYPE",
    "TRAJECTORY_ENTITY_ID",
    "chunk_entity_id",
    "chunk_scene",
    "json_document",
    "json_schema",
    "pack_points",
    "point_cloud",
    "quaternion_from_rotation",
    "sensor_transform",
    "timestamp",
    "trajectory_scene",
]

POINT_DTYPE: Final = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("alpha", "u1"),
    ]
)
"""Layout of one point of the occupied-voxel cloud: 16 bytes, little-endian."""

TRAJECTORY_ENTITY_ID: Final = "trajectory"
_TRAJECTORY_COLOR: Final = (1.0, 0.2, 0.1, 1.0)
_NS: Final = 1_000_000_000


def timestamp(stamp_ns: int) -> Timestamp:
    """A Foxglove timestamp from int ns (negative stamps are clamped to 0)."""
    stamp = max(int(stamp_ns), 0)
    return Timestamp(stamp // _NS, stamp % _NS)


def pack_points(points_m: NDArray[Any], rgb: NDArray[np.uint8]) -> bytes:
    """Pack points and colours into :data:`POINT_DTYPE` records (alpha 255).

    Args:
        points_m: (N, 3) points, map frame, metres.
        rgb: (N, 3) uint8 colours.

    Returns:
        ``16 * N`` bytes.

    Raises:
        ValueError: if the shapes do not match.
    """
    points = np.asarray(points_m)
    if points.ndim != 2 or points.shape[1] != 3 or rgb.shape != points.shape:
        raise ValueError(
            f"points must be (N, 3) with (N, 3) colours, got {points.shape} and {rgb.shape}"
        )
    records = np.zeros(points.shape[0], dtype=POINT_DTYPE)
    records["x"] = points[:, 0]
    records["y"] = points[:, 1]
    records["z"] = points[:, 2]
    records["red"] = rgb[:, 0]
    records["green"] = rgb[:, 1]
    records["blue"] = rgb[:, 2]
    records["alpha"] = 255
    return records.tobytes()


_FIELDS: Final = (
    ("x", 0, PackedElementFieldNumericType.Float32),
    ("y", 4, PackedElementFieldNumericType.Float32),
    ("z", 8, PackedElementFieldNumericType.Float32),
    ("red", 12, PackedElementFieldNumericType.Uint8),
    ("green", 13, PackedElementFieldNumericType.Uint8),
    ("blue", 14, PackedElementFieldNumericType.Uint8),
    ("alpha", 15, PackedElementFieldNumericType.Uint8),
)
"""The fields of :data:`POINT_DTYPE` as Foxglove describes them."""


def point_cloud(
    points_m: NDArray[Any], rgb: NDArray[np.uint8], frame_id: str, stamp_ns: int
) -> PointCloud:
    """A ``foxglove.PointCloud`` with fields x, y, z (float32) and red, green, blue, alpha.

    Args:
        points_m: (N, 3) voxel centres, ``frame_id`` frame, metres.
        rgb: (N, 3) uint8 colours.
        frame_id: The map frame.
        stamp_ns: Stamp, ns.
    """
    fields = [PackedElementField(name=n, offset=o, type=t) for n, o, t in _FIELDS]
    return PointCloud(
        timestamp=timestamp(stamp_ns),
        frame_id=frame_id,
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        point_stride=POINT_DTYPE.itemsize,
        fields=fields,
        data=pack_points(points_m, rgb),
    )


def chunk_entity_id(key: tuple[int, int, int]) -> str:
    """The scene entity id of chunk ``key`` (``chunk/x_y_z``)."""
    return "chunk/{}_{}_{}".format(*key)


def chunk_scene(markers: ChunkMarkersOut) -> SceneUpdate:
    """Delete every chunk box, then one translucent cube entity per box.

    Dirty chunks are green, clean blue, pending loads grey (:data:`CHUNK_COLORS`); each
    entity carries its key and status as metadata.
    """
    stamp = timestamp(markers.stamp_ns)
    entities = []
    for box in markers.boxes:
        r, g, b, a = box.rgba
        cx, cy, cz = box.center_m
        cube = CubePrimitive(
            pose=Pose(position=Vector3(x=cx, y=cy, z=cz), orientation=Quaternion(w=1.0)),
            size=Vector3(x=box.size_m, y=box.size_m, z=box.size_m),
            color=Color(r=r, g=g, b=b, a=a),
        )
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=markers.frame_id,
                id=chunk_entity_id(box.key),
                metadata=[
                    KeyValuePair(key="chunk", value="{} {} {}".format(*box.key)),
                    KeyValuePair(key="status", value=box.status),
                ],
                cubes=[cube],
            )
        )
    return SceneUpdate(
        deletions=[SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.All)],
        entities=entities,
    )


def _decimate(positions: NDArray[np.float64], max_points: int) -> NDArray[np.float64]:
    """At most ``max_points`` rows, evenly spaced, always keeping the first and last."""
    n = positions.shape[0]
    if n <= max_points:
        return positions
    keep = np.unique(np.linspace(0, n - 1, max_points).round().astype(np.int64))
    return positions[keep]


def trajectory_scene(
    positions_m: NDArray[np.float64], frame_id: str, stamp_ns: int, *, max_points: int = 2000
) -> SceneUpdate:
    """The sensor's path as one line-strip entity (replaces the previous one by id).

    Args:
        positions_m: (K, 3) sensor positions in time order, map frame, metres.
        frame_id: The map frame.
        stamp_ns: Stamp, ns.
        max_points: Longer paths are thinned evenly to this many points (>= 2).
    """
    kept = _decimate(np.asarray(positions_m, dtype=np.float64), max(2, max_points))
    line = LinePrimitive(
        type=LinePrimitiveLineType.LineStrip,
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        thickness=3.0,
        scale_invariant=True,
        points=[Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in kept],
        color=Color(r=_TRAJECTORY_COLOR[0], g=_TRAJECTORY_COLOR[1], b=_TRAJECTORY_COLOR[2], a=1.0),
    )
    entity = SceneEntity(
        timestamp=timestamp(stamp_ns), frame_id=frame_id, id=TRAJECTORY_ENTITY_ID, lines=[line]
    )
    return SceneUpdate(entities=[entity])


def quaternion_from_rotation(rotation: NDArray[Any]) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)`` of a (3, 3) rotation matrix (``w >= 0``)."""
    r = np.asarray(rotation, dtype=np.float64)[:3, :3].tolist()  # floats: cheap to index
    m = _Rows(r)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = (
            (m[2, 1] - m[1, 2]) / s,
            (m[0, 2] - m[2, 0]) / s,
            (m[1, 0] - m[0, 1]) / s,
            0.25 * s,
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    norm = math.sqrt(sum(c * c for c in q))
    if q[3] < 0.0:
        norm = -norm
    return q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm


class _Rows:
    """``m[i, j]`` over nested lists of floats (numpy scalar indexing is slow)."""

    __slots__ = ("_rows",)

    def __init__(self, rows: list[list[float]]) -> None:
        self._rows = rows

    def __getitem__(self, index: tuple[int, int]) -> float:
        return self._rows[index[0]][index[1]]


def sensor_transform(
    map_from_sensor: NDArray[np.float64], parent_frame: str, child_frame: str, stamp_ns: int
) -> FrameTransforms:
    """``parent_frame → child_frame`` as ``foxglove.FrameTransforms``.

    Args:
        map_from_sensor: (4, 4) pose of the sensor in the map frame (metres).
        parent_frame: The map frame.
        child_frame: The sensor frame name shown in the viewer.
        stamp_ns: Stamp, ns.
    """
    pose = np.asarray(map_from_sensor, dtype=np.float64)
    qx, qy, qz, qw = quaternion_from_rotation(pose[:3, :3])
    tx, ty, tz = (float(v) for v in pose[:3, 3])
    transform = FrameTransform(
        timestamp=timestamp(stamp_ns),
        parent_frame_id=parent_frame,
        child_frame_id=child_frame,
        translation=Vector3(x=tx, y=ty, z=tz),
        rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
    )
    return FrameTransforms(transforms=[transform])


_JSON_NAMES: Final = {"int": "integer", "float": "number", "bool": "boolean", "str": "string"}


def json_schema(cls: type, title: str) -> dict[str, Any]:
    """A JSON Schema (draft 2020-12 subset) for a flat dataclass of int/float/bool/str fields.

    Raises:
        ValueError: if ``cls`` is not a dataclass or a field has another type.
    """
    if not dataclasses.is_dataclass(cls):
        raise ValueError(f"{cls!r} is not a dataclass")
    properties: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        annotation = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        kind = _JSON_NAMES.get(str(annotation))
        if kind is None:
            raise ValueError(f"field {cls.__name__}.{f.name} has type {f.type!r}, not a scalar")
        properties[f.name] = {"type": kind}
    return {
        "title": title,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


def json_document(value: Any) -> dict[str, Any]:
    """A JSON-ready dict of a flat dataclass instance (numpy scalars become Python ones)."""
    doc: dict[str, Any] = {}
    for f in dataclasses.fields(value):
        item = getattr(value, f.name)
        doc[f.name] = item.item() if isinstance(item, np.generic) else item
    return doc
