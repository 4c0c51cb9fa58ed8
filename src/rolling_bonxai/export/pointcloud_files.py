"""Stream a chunk store into one PLY or PCD point cloud, one chunk in memory at a time.

Points are voxel centres ``(i + 0.5) · resolution`` in metres, map frame (A5), as float32
``x y z``; optional fields are ``probability`` (float32, occupancy probability of the cell)
and ``state`` (uint8: 1 occupied, 0 free; written when free voxels are included).

The point count is only known at the end, so the records are streamed into a temporary body
file; the final file is then written to a second temporary name as header + body, fsynced
and renamed over the output. A failed export leaves no output and no temporary file, and the
store is never written to.
"""

from __future__ import annotations

import logging
import os
import secrets
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Final, Literal

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai._atomic import fsync_directory
from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.errors import ChunkFormatError, StorageError
from rolling_bonxai.export._store_reader import (
    BadChunk,
    bbox_overlaps_chunk,
    check_bbox,
    iter_chunk_files,
    read_manifest,
    read_verified,
    same_resolution,
)
from rolling_bonxai.grid.bonxai_format import DecodedCells

__all__ = ["ExportReport", "export_store", "point_dtype", "probability_array"]

log = logging.getLogger(__name__)

ExportFormat = Literal["ply", "pcd"]
_FORMATS: Final = ("ply", "pcd")
_COPY_CHUNK_BYTES: Final = 1 << 20


@dataclass(frozen=True, slots=True)
class ExportReport:
    """What :func:`export_store` wrote and what it could not use.

    Attributes:
        out_path: The file written.
        fmt: ``"ply"`` or ``"pcd"``.
        points: Points written (occupied + free).
        occupied: Occupied voxels written (log-odds above the threshold).
        free: Free voxels written (log-odds below the threshold; 0 unless asked for).
        chunks_read: Chunk files read and exported.
        chunks_outside_bbox: Chunk files not read because they lie outside the box (only
            when the store's chunk size is known: argument or manifest).
        foreign_cells: Cells dropped because they lie outside the chunk whose file holds
            them (as the map drops them on load; only when the chunk size is known).
        bad_chunks: Chunk files not exported (unreadable, checksum mismatch, undecodable).
        resolution: Voxel edge in metres (``None`` if no chunk was read).
    """

    out_path: Path
    fmt: str
    points: int
    occupied: int
    free: int
    chunks_read: int
    chunks_outside_bbox: int
    foreign_cells: int
    bad_chunks: tuple[BadChunk, ...] = field(default=())
    resolution: float | None = None

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of the counts and the bad chunks."""
        return {
            "out_path": str(self.out_path),
            "format": self.fmt,
            "points": self.points,
            "occupied": self.occupied,
            "free": self.free,
            "chunks_read": self.chunks_read,
            "chunks_outside_bbox": self.chunks_outside_bbox,
            "foreign_cells": self.foreign_cells,
            "resolution_m": self.resolution,
            "bad_chunks": [
                {"key": list(b.key), "path": str(b.path), "reason": b.reason}
                for b in self.bad_chunks
            ],
        }


def point_dtype(*, with_probability: bool, with_state: bool) -> np.dtype[Any]:
    """The packed little-endian record of one exported point.

    Args:
        with_probability: Add ``probability`` (float32).
        with_state: Add ``state`` (uint8: 1 occupied, 0 free).

    Returns:
        A structured dtype without padding: x, y, z float32 (metres) and the options.
    """
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if with_probability:
        fields.append(("probability", "<f4"))
    if with_state:
        fields.append(("state", "u1"))
    return np.dtype(fields)


def probability_array(logodds: NDArray[np.int32]) -> NDArray[np.float32]:
    """Occupancy probability of (K,) fixed-point log-odds, in float32 as the original."""
    x = logodds.astype(np.float32) * np.float32(1e-6)
    with np.errstate(over="ignore"):
        out: NDArray[np.float32] = np.float32(1.0) - np.float32(1.0) / (np.float32(1.0) + np.exp(x))
    return out.astype(np.float32)


def _ply_header(dtype: np.dtype[Any], count: int, binary: bool, resolution: float | None) -> bytes:
    ply_types = {"<f4": "float", "|u1": "uchar"}
    fmt = "binary_little_endian" if binary else "ascii"
    lines = ["ply", f"format {fmt} 1.0", "comment rolling-bonxai voxel centres, metres"]
    if resolution is not None:
        lines.append(f"comment resolution {resolution:g} m")
    if dtype.names is not None and "state" in dtype.names:
        lines.append("comment state: 1 occupied, 0 free")
    lines.append(f"element vertex {count}")
    assert dtype.names is not None
    for name in dtype.names:
        lines.append(f"property {ply_types[dtype.fields[name][0].str]} {name}")  # type: ignore[index]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def _pcd_header(dtype: np.dtype[Any], count: int, binary: bool) -> bytes:
    assert dtype.names is not None
    names = list(dtype.names)
    sizes = [str(dtype.fields[n][0].itemsize) for n in names]  # type: ignore[index]
    types = ["F" if dtype.fields[n][0].kind == "f" else "U" for n in names]  # type: ignore[index]
    lines = [
        "# .PCD v0.7 - Point Cloud Data file format (rolling-bonxai voxel centres, metres)",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(sizes),
        "TYPE " + " ".join(types),
        "COUNT " + " ".join("1" for _ in names),
        f"WIDTH {count}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {count}",
        f"DATA {'binary' if binary else 'ascii'}",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def _write_rows(stream: BinaryIO, rows: NDArray[Any], binary: bool) -> None:
    if binary:
        stream.write(rows.tobytes())
        return
    assert rows.dtype.names is not None
    columns = []
    for name in rows.dtype.names:
        col = rows[name]
        columns.append(
            np.char.mod("%d", col) if col.dtype.kind == "u" else np.char.mod("%.9g", col)
        )
    lines = columns[0]
    for col in columns[1:]:
        lines = np.char.add(np.char.add(lines, " "), col)
    if lines.size:
        stream.write(("\n".join(lines.tolist()) + "\n").encode("ascii"))


class _Selection:
    """Turns one decoded chunk into the records to export (pure; no I/O)."""

    def __init__(
        self,
        dtype: np.dtype[Any],
        threshold_logodds: int,
        include_free: bool,
        box: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    ) -> None:
        self.dtype = dtype
        self.threshold = threshold_logodds
        self.include_free = include_free
        self.box = box

    def rows(
        self, voxels: NDArray[np.int32], logodds: NDArray[np.int32], resolution: float
    ) -> tuple[NDArray[Any], int, int]:
        """Records of the selected cells, and how many are occupied and free."""
        occupied = logodds > self.threshold
        keep = occupied | (logodds < self.threshold) if self.include_free else occupied.copy()
        centres = (voxels.astype(np.float64) + 0.5) * resolution
        if self.box is not None:
            keep &= np.all((centres >= self.box[0]) & (centres <= self.box[1]), axis=1)
        idx = np.flatnonzero(keep)
        rows = np.zeros(idx.shape[0], dtype=self.dtype)
        pts = centres[idx].astype(np.float32)
        rows["x"], rows["y"], rows["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        names = self.dtype.names or ()
        if "probability" in names:
            rows["probability"] = probability_array(logodds[idx])
        if "state" in names:
            rows["state"] = occupied[idx].astype(np.uint8)
        n_occ = int(np.count_nonzero(occupied[idx]))
        return rows, n_occ, int(idx.shape[0]) - n_occ


def _coordinate_system(root: Path, chunk_size: float | None) -> ChunkCoordinateSystem | None:
    """The store's A6 coordinate system when its chunk size is known (argument or manifest)."""
    m_res, m_size = read_manifest(root)
    size = chunk_size if chunk_size is not None else m_size
    if size is None:
        return None
    res = m_res
    if res is None:
        first = next(iter(iter_chunk_files(root)), None)
        if first is None:
            return None
        try:
            res = read_verified(*first).resolution
        except ChunkFormatError:
            return None  # reported when the export reaches it
    return ChunkCoordinateSystem(res, size)


def export_store(
    root: Path | str,
    out_path: Path | str,
    *,
    fmt: ExportFormat = "ply",
    include_free: bool = False,
    with_probability: bool = False,
    bbox_m: tuple[float, float, float, float, float, float] | None = None,
    threshold_logodds: int = 0,
    binary: bool = True,
    chunk_size: float | None = None,
) -> ExportReport:
    """Write the voxels of a chunk store as one PLY or PCD point cloud, chunk by chunk.

    Memory stays bounded by one decoded chunk whatever the store's size. Each chunk is
    verified first (checksum against its ``.timestamp`` when it has one, then decoding);
    a bad chunk is listed in the report and not exported. Nothing in the store is written.

    Args:
        root: The store folder (``rolling.storage.full_save_folder_path``).
        out_path: The ``.ply`` / ``.pcd`` file to write (replaced atomically).
        fmt: ``"ply"`` (binary_little_endian 1.0) or ``"pcd"`` (v0.7, ``DATA binary``).
        include_free: Also write free voxels and a ``state`` field (1 occupied, 0 free).
        with_probability: Add a float32 ``probability`` field.
        bbox_m: ``(x0, y0, z0, x1, y1, z1)`` in metres, map frame: only voxels whose centre
            lies in this closed box; ``None`` for all.
        threshold_logodds: Occupied above it, free below it (0 = probability 0.5).
        binary: Binary (default) or ASCII body (``ascii`` PLY, ``DATA ascii`` PCD).
        chunk_size: Chunk edge in metres of the store, if the manifest does not give it;
            when known, chunks outside ``bbox_m`` are not read and cells outside their
            chunk are dropped (as the map drops them on load).

    Returns:
        The counts, including every bad chunk.

    Raises:
        ValueError: On a bad ``fmt``, ``bbox_m`` or threshold.
        StorageError: If ``root`` is not a folder, its chunks disagree on the resolution,
            or the output cannot be written (no partial output is left behind).
    """
    if fmt not in _FORMATS:
        raise ValueError(f"fmt must be one of {', '.join(_FORMATS)}, got {fmt!r}")
    if isinstance(threshold_logodds, bool) or not isinstance(threshold_logodds, int | np.integer):
        raise ValueError(f"threshold_logodds must be an int, got {threshold_logodds!r}")
    box = check_bbox(bbox_m)
    root, out = Path(root), Path(out_path)
    if not root.is_dir():
        raise StorageError(f"{root} is not a folder: pass a chunk store folder")
    cs = _coordinate_system(root, chunk_size)
    selection = _Selection(
        point_dtype(with_probability=with_probability, with_state=include_free),
        int(threshold_logodds),
        include_free,
        box,
    )
    token = secrets.token_hex(6)
    body_path = out.with_name(f".{out.name}.{token}.body.tmp")
    final_tmp = out.with_name(f".{out.name}.{token}.tmp")
    counts = {"occupied": 0, "free": 0, "read": 0, "outside": 0, "foreign": 0}
    bad: list[BadChunk] = []
    resolution: float | None = None if cs is None else cs.resolution
    try:
        with body_path.open("wb") as body:
            for key, chunk_file in iter_chunk_files(root):
                if box is not None and cs is not None and not bbox_overlaps_chunk(cs, key, box):
                    counts["outside"] += 1
                    continue
                try:
                    cells: DecodedCells | None = read_verified(key, chunk_file)
                except ChunkFormatError as err:
                    log.warning("not exporting chunk %s: %s", key, err)
                    bad.append(BadChunk(key, chunk_file, str(err)))
                    continue
                assert cells is not None
                if resolution is None:
                    resolution = cells.resolution
                elif not same_resolution(cells.resolution, resolution):
                    raise StorageError(
                        f"{chunk_file} has resolution {cells.resolution:g} m but other chunks "
                        f"have {resolution:g} m: export one map at a time"
                    )
                voxels, logodds = cells.voxels, cells.logodds
                if cs is not None:
                    lo, hi = cs.chunk_voxel_bounds(key)
                    inside = np.all((voxels >= lo) & (voxels < hi), axis=1)
                    counts["foreign"] += int(inside.size - np.count_nonzero(inside))
                    voxels, logodds = voxels[inside], logodds[inside]
                rows, n_occ, n_free = selection.rows(voxels, logodds, resolution)
                _write_rows(body, rows, binary)
                counts["occupied"] += n_occ
                counts["free"] += n_free
                counts["read"] += 1
                # Drop this chunk before the next one is decoded: one chunk in memory.
                del cells, voxels, logodds, rows
        total = counts["occupied"] + counts["free"]
        dtype = selection.dtype
        header = (
            _ply_header(dtype, total, binary, resolution)
            if fmt == "ply"
            else _pcd_header(dtype, total, binary)
        )
        with final_tmp.open("wb") as final, body_path.open("rb") as body:
            final.write(header)
            shutil.copyfileobj(body, final, _COPY_CHUNK_BYTES)
            final.flush()
            os.fsync(final.fileno())
        final_tmp.replace(out)
        fsync_directory(out.parent)
    except OSError as err:
        raise StorageError(f"cannot write {out}: {err.strerror or err}") from err
    finally:
        body_path.unlink(missing_ok=True)
        final_tmp.unlink(missing_ok=True)
    report = ExportReport(
        out_path=out,
        fmt=fmt,
        points=counts["occupied"] + counts["free"],
        occupied=counts["occupied"],
        free=counts["free"],
        chunks_read=counts["read"],
        chunks_outside_bbox=counts["outside"],
        foreign_cells=counts["foreign"],
        bad_chunks=tuple(bad),
        resolution=resolution,
    )
    log.info(
        "exported %d points (%d occupied, %d free) from %d chunks to %s; %d bad chunks",
        report.points,
        report.occupied,
        report.free,
        report.chunks_read,
        out,
        len(bad),
    )
    return report
