"""Point Cloud Data (PCD v0.7) files, KITTI-style pose files, and folders of keyframe scans.

Pure numpy, no PCL. Supported PCD encodings are ``DATA ascii`` and ``DATA binary`` (packed
little-endian records, as PCL writes them on every common platform); ``binary_compressed``
is refused with a clear message. NaN points are returned as they are: the mapper drops and
counts them.

A scan folder (the layout of the FAST-LIO / SC-PGO keyframe exports) holds
``Scans/%06d.pcd`` in the sensor **body** frame, ``optimized_poses.txt`` and/or
``odom_poses.txt`` with one KITTI line per scan (the 3×4 row-major ``[R | t]`` of
``world_from_body``, so ``p_world = R @ p_body + t``) and optionally ``times.txt`` (seconds).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.types import FloatArray, Points

__all__ = [
    "PcdHeader",
    "Scan",
    "ScanDataset",
    "ScanFolderSource",
    "read_kitti_poses",
    "read_pcd",
    "read_pcd_fields",
    "read_pcd_header",
]

log = logging.getLogger(__name__)

_MAX_HEADER_BYTES = 1 << 16
_TYPE_CODES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("I", 1): "<i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
    ("U", 1): "<u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
}
_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT")


@dataclass(frozen=True, slots=True)
class PcdHeader:
    """The parsed header of a PCD file.

    Attributes:
        version: The ``VERSION`` string (e.g. ``"0.7"``); empty when absent.
        fields: Field names, in record order (duplicates renamed ``name_1``, ...).
        sizes: Bytes per element of each field.
        types: ``"F"``, ``"I"`` or ``"U"`` per field.
        counts: Elements per field.
        width: ``WIDTH``.
        height: ``HEIGHT``.
        viewpoint: ``tx ty tz qw qx qy qz`` (not applied by the reader).
        points: Number of records.
        data: ``"ascii"``, ``"binary"`` or ``"binary_compressed"``.
        data_offset: Byte offset of the payload in the file.
    """

    version: str
    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    width: int
    height: int
    viewpoint: tuple[float, ...]
    points: int
    data: str
    data_offset: int

    @property
    def dtype(self) -> np.dtype[Any]:
        """The numpy structured dtype of one packed binary record."""
        entries: list[tuple[str, str] | tuple[str, str, tuple[int]]] = []
        for name, size, kind, count in zip(
            self.fields, self.sizes, self.types, self.counts, strict=True
        ):
            code = _TYPE_CODES[(kind, size)]
            entries.append((name, code) if count == 1 else (name, code, (count,)))
        return np.dtype(entries)


def _fail(path: Path, reason: str) -> ValueError:
    return ValueError(f"{path}: malformed PCD file: {reason}")


def _ints(path: Path, key: str, values: list[str]) -> tuple[int, ...]:
    try:
        out = tuple(int(v) for v in values)
    except ValueError:
        raise _fail(path, f"{key} must be integers, got {' '.join(values)!r}") from None
    if any(v < 0 for v in out):
        raise _fail(path, f"{key} must be non-negative, got {' '.join(values)!r}")
    return out


def _parse_header(path: Path, blob: bytes) -> PcdHeader:
    entries: dict[str, list[str]] = {}
    pos = 0
    data_offset = -1
    while pos < len(blob):
        end = blob.find(b"\n", pos)
        if end < 0:
            end = len(blob)
        raw = blob[pos:end]
        pos = end + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise _fail(path, "non-ASCII bytes in the header (no DATA line before them)") from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key == "DATA":
            entries[key] = values
            data_offset = pos
            break
        if key not in (*_HEADER_KEYS, "POINTS"):
            raise _fail(path, f"unknown header line {line!r}")
        if key in entries:
            raise _fail(path, f"duplicate header key {key}")
        entries[key] = values
    if data_offset < 0:
        raise _fail(path, "no DATA line in the first 64 KiB")
    if len(entries["DATA"]) != 1:
        raise _fail(path, f"DATA needs one value, got {entries['DATA']!r}")
    data = entries["DATA"][0].lower()
    if data not in ("ascii", "binary", "binary_compressed"):
        raise _fail(path, f"unknown DATA encoding {data!r}")
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT"):
        if key not in entries:
            raise _fail(path, f"missing {key} line")
    raw_fields = entries["FIELDS"]
    n_fields = len(raw_fields)
    sizes = _ints(path, "SIZE", entries["SIZE"])
    types = tuple(t.upper() for t in entries["TYPE"])
    counts = _ints(path, "COUNT", entries.get("COUNT", ["1"] * n_fields))
    if n_fields == 0 or not len(sizes) == len(types) == len(counts) == n_fields:
        raise _fail(
            path,
            f"FIELDS/SIZE/TYPE/COUNT lengths differ ({n_fields}, {len(sizes)}, {len(types)}, "
            f"{len(counts)})",
        )
    for name, size, kind, count in zip(raw_fields, sizes, types, counts, strict=True):
        if (kind, size) not in _TYPE_CODES:
            raise _fail(path, f"field {name!r} has unsupported TYPE {kind} SIZE {size}")
        if count < 1:
            raise _fail(path, f"field {name!r} has COUNT {count}")
    fields: list[str] = []
    for name in raw_fields:
        unique, k = name, 0
        while unique in fields:
            k += 1
            unique = f"{name}_{k}"
        fields.append(unique)
    (width,) = _ints(path, "WIDTH", entries["WIDTH"][:1] or ["x"])
    (height,) = _ints(path, "HEIGHT", entries["HEIGHT"][:1] or ["x"])
    points = width * height
    if "POINTS" in entries:
        (points,) = _ints(path, "POINTS", entries["POINTS"][:1] or ["x"])
        if points != width * height:
            raise _fail(path, f"POINTS {points} != WIDTH {width} * HEIGHT {height}")
    try:
        viewpoint = tuple(
            float(v) for v in entries.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])
        )
    except ValueError:
        raise _fail(path, "VIEWPOINT must be 7 numbers") from None
    if len(viewpoint) != 7:
        raise _fail(path, f"VIEWPOINT must be 7 numbers, got {len(viewpoint)}")
    version = entries.get("VERSION", [""])
    return PcdHeader(
        version=version[0] if version else "",
        fields=tuple(fields),
        sizes=sizes,
        types=types,
        counts=counts,
        width=width,
        height=height,
        viewpoint=viewpoint,
        points=points,
        data=data,
        data_offset=data_offset,
    )


def read_pcd_header(path: str | os.PathLike[str]) -> PcdHeader:
    """Parse only the header of a PCD file.

    Args:
        path: The ``.pcd`` file.

    Returns:
        The header.

    Raises:
        ValueError: naming the file and the reason, when the header is malformed.
        OSError: when the file cannot be read.
    """
    p = Path(path)
    with p.open("rb") as fh:
        blob = fh.read(_MAX_HEADER_BYTES)
    return _parse_header(p, blob)


def _decode(path: Path, header: PcdHeader, payload: bytes) -> NDArray[np.void]:
    dtype = header.dtype
    n = header.points
    if header.data == "binary_compressed":
        raise _fail(path, "DATA binary_compressed is not supported; re-save as binary or ascii")
    if header.data == "binary":
        need = n * dtype.itemsize
        if len(payload) < need:
            raise _fail(
                path,
                f"payload has {len(payload)} bytes, {n} records of {dtype.itemsize} need {need}",
            )
        if len(payload) > need:
            log.debug("%s: ignoring %d trailing bytes", path, len(payload) - need)
        return np.frombuffer(payload, dtype=dtype, count=n).copy()
    # ascii: one record per non-empty line, sum(counts) numbers each
    width = sum(header.counts)
    try:
        text = payload.decode("ascii")
    except UnicodeDecodeError:
        raise _fail(path, "non-ASCII bytes in the ascii payload") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if len(lines) != n:
        raise _fail(path, f"ascii payload has {len(lines)} rows, header says {n} points")
    values = np.zeros((n, width), dtype=np.float64)
    for i, ln in enumerate(lines):
        row = ln.split()
        if len(row) != width:
            raise _fail(path, f"ascii row {i} has {len(row)} values, expected {width}")
        try:
            values[i] = [float(v) for v in row]
        except ValueError:
            raise _fail(path, f"ascii row {i} is not numeric: {ln.strip()!r}") from None
    out = np.zeros(n, dtype=dtype)
    col = 0
    for name, count in zip(header.fields, header.counts, strict=True):
        block = values[:, col : col + count]
        out[name] = block[:, 0] if count == 1 else block
        col += count
    return out


def read_pcd_fields(path: str | os.PathLike[str]) -> dict[str, NDArray[Any]]:
    """Read every field of a PCD file.

    Args:
        path: The ``.pcd`` file (``DATA ascii`` or ``binary``).

    Returns:
        ``{field name: array}``; each array has shape (N,) or (N, COUNT) and the field's
        stored dtype (``F4`` → float32, ``U1`` → uint8, ...). Coordinates are in the file's
        own frame (the reader does not apply ``VIEWPOINT``).

    Raises:
        ValueError: naming the file and the reason, for a malformed or truncated file.
        OSError: when the file cannot be read.
    """
    p = Path(path)
    blob = p.read_bytes()
    header = _parse_header(p, blob[:_MAX_HEADER_BYTES])
    records = _decode(p, header, blob[header.data_offset :])
    names = records.dtype.names or ()
    return {name: np.ascontiguousarray(records[name]) for name in names}


def read_pcd(path: str | os.PathLike[str]) -> NDArray[np.floating[Any]]:
    """Read the ``x y z`` coordinates of a PCD file.

    Args:
        path: The ``.pcd`` file (``DATA ascii`` or ``binary``), with scalar fields ``x``,
            ``y`` and ``z`` among any others.

    Returns:
        (N, 3) xyz in the file's frame and unit (metres for our data), C-contiguous;
        float32 when all three fields are stored as ``F 4``, otherwise float64. NaN points
        are kept.

    Raises:
        ValueError: naming the file and the reason, for a malformed file or missing fields.
        OSError: when the file cannot be read.
    """
    p = Path(path)
    fields = read_pcd_fields(p)
    missing = [k for k in ("x", "y", "z") if k not in fields]
    if missing:
        raise _fail(p, f"no field(s) {', '.join(missing)}; has {', '.join(fields)}")
    cols = [fields[k] for k in ("x", "y", "z")]
    if any(c.ndim != 1 for c in cols):
        raise _fail(p, "x, y and z must have COUNT 1")
    dtype = np.float32 if all(c.dtype == np.float32 for c in cols) else np.float64
    return np.ascontiguousarray(np.stack(cols, axis=1).astype(dtype, copy=False))


def read_kitti_poses(path: str | os.PathLike[str]) -> FloatArray:
    """Read a KITTI-style pose file.

    Each non-empty line holds 12 numbers, the first three rows of a 4×4 homogeneous matrix in
    row-major order (``r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz``).

    Args:
        path: The text file.

    Returns:
        (M, 4, 4) float64 matrices with last row ``0 0 0 1``; metres for the translation.

    Raises:
        ValueError: naming the file and line, for a line that is not 12 finite numbers.
    """
    p = Path(path)
    rows: list[list[float]] = []
    for lineno, line in enumerate(p.read_text(encoding="ascii").splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 12:
            raise ValueError(f"{p}:{lineno}: expected 12 numbers, got {len(parts)}")
        try:
            values = [float(v) for v in parts]
        except ValueError:
            raise ValueError(f"{p}:{lineno}: not numeric: {line.strip()!r}") from None
        if not all(np.isfinite(values)):
            raise ValueError(f"{p}:{lineno}: non-finite value")
        rows.append(values)
    poses = np.zeros((len(rows), 4, 4))
    if rows:
        poses[:, :3, :] = np.asarray(rows).reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    return poses


@dataclass(frozen=True, slots=True, eq=False)
class Scan:
    """One keyframe of a :class:`ScanDataset`.

    Attributes:
        index: Position in the dataset (the ``%06d`` of the file name).
        points: (N, 3) float64 points, metres, in the dataset's ``frame`` (world or body).
        world_from_body: (4, 4) float64 pose of the body frame in the world.
        origin: (3,) float64 sensor origin in the world frame, metres (the pose applied to
            the dataset's ``sensor_in_body_m``).
        stamp_s: Timestamp in seconds from ``times.txt``, or None without that file.
    """

    index: int
    points: Points
    world_from_body: FloatArray
    origin: FloatArray
    stamp_s: float | None


class ScanDataset:
    """A folder of keyframe scans with one pose per scan.

    Args:
        folder: Holds ``Scans/*.pcd`` and the pose file(s).
        poses: ``"optimized"`` reads ``optimized_poses.txt`` (pose-graph corrected, the
            default), ``"odom"`` reads ``odom_poses.txt`` (raw odometry).
        frame: ``"world"`` returns points transformed by their pose; ``"body"`` returns them
            as stored.
        sensor_in_body_m: Position of the sensor's optical centre in the body frame, metres
            (for the Livox Avia data, (0.04165, 0.02326, -0.0284); the default body origin is
            within 5 cm of it).

    Raises:
        ValueError: when the folder lacks scans or the pose file, or their counts differ.
    """

    def __init__(
        self,
        folder: str | os.PathLike[str],
        poses: Literal["optimized", "odom"] = "optimized",
        frame: Literal["world", "body"] = "world",
        sensor_in_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        if poses not in ("optimized", "odom"):
            raise ValueError(f"poses must be 'optimized' or 'odom', got {poses!r}")
        if frame not in ("world", "body"):
            raise ValueError(f"frame must be 'world' or 'body', got {frame!r}")
        self.folder = Path(folder)
        self.frame = frame
        self.sensor_in_body_m = np.asarray(sensor_in_body_m, dtype=np.float64).reshape(3)
        self.scan_paths = sorted((self.folder / "Scans").glob("*.pcd"))
        if not self.scan_paths:
            raise ValueError(f"{self.folder}: no Scans/*.pcd")
        pose_file = self.folder / f"{poses}_poses.txt"
        if not pose_file.is_file():
            raise ValueError(f"{self.folder}: no {pose_file.name}")
        self.poses = read_kitti_poses(pose_file)
        if self.poses.shape[0] != len(self.scan_paths):
            raise ValueError(
                f"{self.folder}: {len(self.scan_paths)} scans but {self.poses.shape[0]} poses"
            )
        times = self.folder / "times.txt"
        self.stamps_s: FloatArray | None = None
        if times.is_file():
            stamps = np.loadtxt(times, dtype=np.float64, ndmin=1)
            if stamps.shape[0] == len(self.scan_paths):
                self.stamps_s = stamps
            else:
                log.warning("%s: %d times for %d scans, ignored", times, stamps.shape[0], len(self))

    def __len__(self) -> int:
        return len(self.scan_paths)

    def __getitem__(self, index: int) -> Scan:
        """Load scan ``index`` (negative indices count from the end)."""
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"scan index {index} out of range for {n} scans")
        index %= n
        pose = self.poses[index]
        body = read_pcd(self.scan_paths[index]).astype(np.float64)
        points = body @ pose[:3, :3].T + pose[:3, 3] if self.frame == "world" else body
        origin = pose[:3, :3] @ self.sensor_in_body_m + pose[:3, 3]
        stamp = None if self.stamps_s is None else float(self.stamps_s[index])
        return Scan(index, np.ascontiguousarray(points), pose.copy(), origin, stamp)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self[i]


class ScanFolderSource:
    """A :class:`ScanDataset` as a mapping source (frames in the body frame, poses known).

    Args:
        dataset: The folder (its ``frame`` must be ``"body"``).
        start: Skip the first ``start`` scans.
        max_scans: Stop after this many scans (None: all).
        frame_id: Name of the body frame in the frames.
    """

    offline = True

    def __init__(
        self,
        dataset: ScanDataset,
        *,
        start: int = 0,
        max_scans: int | None = None,
        frame_id: str = "body",
    ) -> None:
        if dataset.frame != "body":
            raise ValueError("ScanFolderSource needs a dataset opened with frame='body'")
        if not 0 <= start <= len(dataset):
            raise ValueError(
                f"start {start} is outside {dataset.folder}, which has {len(dataset)} scans: "
                f"give 0 .. {len(dataset)} (to resume a run, the number of scans it mapped)"
            )
        self.dataset = dataset
        self.start = start
        stop = len(dataset) if max_scans is None else min(len(dataset), self.start + max_scans)
        self.stop = stop
        self.frame_id = frame_id

    @property
    def total_frames(self) -> int:
        """Scans this source yields."""
        return self.stop - self.start

    def path_length_m(self) -> float:
        """Length of the pose path over the scans yielded, metres."""
        origins = self.dataset.poses[self.start : self.stop, :3, 3]
        return float(np.linalg.norm(np.diff(origins, axis=0), axis=1).sum())

    def describe(self) -> str:
        """One line: which folder and scans."""
        return f"{self.total_frames} scans of {self.dataset.folder}"

    def __iter__(self) -> Iterator[Any]:
        from rolling_bonxai.pipeline.source import BadItem, Frame

        for index in range(self.start, self.stop):
            stamp_ns = _scan_stamp_ns(self.dataset, index)
            try:
                scan = self.dataset[index]
            except (OSError, ValueError) as err:
                yield BadItem(index, stamp_ns, f"{self.dataset.scan_paths[index]}: {err}")
                continue
            yield Frame(
                points=scan.points,
                frame_id=self.frame_id,
                stamp_ns=stamp_ns,
                map_from_cloud=scan.world_from_body,
                sensor_origin_m=scan.origin,
                index=index,
            )


def _scan_stamp_ns(dataset: ScanDataset, index: int) -> int:
    """Stamp of scan ``index``: ``times.txt`` when present, else 10 Hz from zero."""
    if dataset.stamps_s is not None:
        return round(float(dataset.stamps_s[index]) * 1e9)
    return index * 100_000_000
