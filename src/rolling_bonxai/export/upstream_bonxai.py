"""Files of upstream C++ Bonxai's ``ProbabilisticMap`` (facontidavide/Bonxai), both ways.

Upstream Bonxai cannot read our chunk files, and we cannot read its map files directly: its
cell ``Bonxai::ProbabilisticMap::CellT`` is one 4-byte bitfield word,
``int32_t update_id : 4; int32_t probability_log : 28;`` (``bonxai_map/probabilistic_map.hpp``),
while the Rolling-Bonxai fork's ``Bonxai::Occupancy::CellOcc`` (what our chunks hold) is two
full int32 fields. Only the Rolling-Bonxai fork reads our chunk files; upstream Bonxai reads
the files written here. The container around the cells (``Bonxai::Serialize`` with inner bits
2 and leaf bits 3) is the same for both.

Layout of one serialized ``CellT`` (GCC/Clang on little-endian targets allocate bitfields from
the least significant bit)::

    uint32 LE word:  bits 0..3   update_id        (signed 4-bit)
                     bits 4..31  probability_log  (signed 28-bit, fixed point, scale 1e6)

What the conversion loses (also in ``docs/export.md``):

* ``update_id`` is not kept: we write 0 (upstream's default; its scan counter cycles through
  1..3, so 0 never suppresses an update) and ignore it on read.
* ``probability_log`` has 28 bits: [-134217728, 134217727], i.e. log-odds ±134.2. Our int32
  values outside it are clamped (counted in the report); with any sane clamp (0.97 gives
  3476099) nothing is clamped.
* The resolution is written with six decimals (``%lf``), as in every Bonxai file.
* Upstream's ``logods()`` computes in double precision, the fork (and we) in float32, so the
  same probability can differ by 1 micro-unit between the two; values are copied as stored.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Protocol

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai._atomic import write_atomic
from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.errors import ChunkFormatError, StorageError
from rolling_bonxai.export._bonxai_container import pack_grid, parse_header, unpack_grid
from rolling_bonxai.export._store_reader import (
    BadChunk,
    iter_chunk_files,
    read_manifest,
    read_verified,
    same_resolution,
)
from rolling_bonxai.grid.bonxai_format import encode_cells

__all__ = [
    "PROBABILITY_LOG_MAX",
    "PROBABILITY_LOG_MIN",
    "UPSTREAM_CELL_TYPE_NAME",
    "UpstreamExportReport",
    "UpstreamImportReport",
    "decode_upstream",
    "encode_upstream",
    "export_upstream",
    "import_upstream",
    "import_upstream_to_store",
]

log = logging.getLogger(__name__)

UPSTREAM_CELL_TYPE_NAME: Final = "Bonxai::ProbabilisticMap::CellT"
"""Demangled name of upstream's cell type, as GCC/Clang write it in the header."""
_ACCEPTED_NAMES: Final = frozenset({UPSTREAM_CELL_TYPE_NAME, "struct " + UPSTREAM_CELL_TYPE_NAME})
PROBABILITY_LOG_MIN: Final = -(1 << 27)
PROBABILITY_LOG_MAX: Final = (1 << 27) - 1
_CELL_BYTES: Final = 4


class _HasCells(Protocol):
    """Anything with Bonxai cells: :class:`~rolling_bonxai.grid.occupancy.OccupancyMap`."""

    @property
    def resolution(self) -> float:
        """Voxel edge in metres."""
        ...

    def cells(self) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """(K, 3) int32 voxels and (K,) int32 log-odds."""
        ...


@dataclass(frozen=True, slots=True)
class UpstreamExportReport:
    """What :func:`export_upstream` wrote.

    Attributes:
        path: The file written.
        cells: Cells written.
        clamped: Cells whose log-odds were clamped to the 28-bit range.
        resolution: Voxel edge in metres.
        bad_chunks: Chunk files not exported (store input only).
    """

    path: Path
    cells: int
    clamped: int
    resolution: float
    bad_chunks: tuple[BadChunk, ...] = field(default=())


@dataclass(frozen=True, slots=True)
class UpstreamImportReport:
    """What :func:`import_upstream_to_store` wrote.

    Attributes:
        source: The upstream file read.
        dst_root: The chunk store written.
        cells: Cells written.
        chunks_written: Chunk files written.
        resolution: Voxel edge in metres (from the file).
        chunk_size: Chunk edge in metres.
    """

    source: Path
    dst_root: Path
    cells: int
    chunks_written: int
    resolution: float
    chunk_size: float


def encode_upstream(
    voxels: NDArray[np.int32], logodds: NDArray[np.int32], resolution: float
) -> tuple[bytes, int]:
    """Serialize cells as an upstream ``VoxelGrid<ProbabilisticMap::CellT>``.

    Args:
        voxels: (K, 3) int32 unique global voxel indices.
        logodds: (K,) int32 fixed-point log-odds (scale 1e6).
        resolution: Voxel edge in metres.

    Returns:
        ``(file bytes, number of cells clamped to the 28-bit range)``; ``update_id`` = 0.

    Raises:
        ValueError: On bad shapes, duplicate voxels or a bad resolution.
    """
    vox = np.ascontiguousarray(voxels, dtype=np.int32).reshape(-1, 3)
    lo = np.asarray(logodds).reshape(-1).astype(np.int64)
    if lo.shape[0] != vox.shape[0]:
        raise ValueError(f"{vox.shape[0]} voxels but {lo.shape[0]} log-odds values")
    clipped = np.clip(lo, PROBABILITY_LOG_MIN, PROBABILITY_LOG_MAX)
    clamped = int(np.count_nonzero(clipped != lo))
    words = ((clipped << 4) & 0xFFFFFFFF).astype("<u4")  # update_id bits 0..3 = 0
    raw = words.view(np.uint8).reshape(-1, _CELL_BYTES)
    return pack_grid(UPSTREAM_CELL_TYPE_NAME, resolution, vox, raw), clamped


def decode_upstream(
    data: bytes, *, source: str = "<buffer>"
) -> tuple[NDArray[np.int32], NDArray[np.int32], float]:
    """Parse an upstream ``VoxelGrid<ProbabilisticMap::CellT>`` file.

    Returns:
        ``(voxels (K, 3) int32, logodds (K,) int32, resolution_m)``; ``update_id`` ignored.

    Raises:
        ChunkFormatError: On a wrong type name (e.g. one of our chunk files, whose cell is
            ``Bonxai::Occupancy::CellOcc``), bad bits, truncation or bad roots.
    """
    type_name, resolution, start = parse_header(data, source)
    if type_name not in _ACCEPTED_NAMES:
        hint = (
            ": this is a Rolling-Bonxai chunk file; read it with rolling_bonxai.OccupancyMap.load"
            if "Occupancy::CellOcc" in type_name
            else ""
        )
        raise ChunkFormatError(
            f"{source}: cell type {type_name!r} is not {UPSTREAM_CELL_TYPE_NAME!r}{hint}"
        )
    voxels, raw = unpack_grid(data, start, _CELL_BYTES, source)
    words = raw.reshape(-1).view("<i4") if raw.size else np.zeros(0, dtype="<i4")
    logodds = (words.astype(np.int32) >> 4).astype(np.int32)  # arithmetic: sign-extends 28 bits
    return voxels, logodds, resolution


def _store_cells(
    root: Path,
) -> tuple[NDArray[np.int32], NDArray[np.int32], float, tuple[BadChunk, ...]]:
    """Every verified cell of a store (foreign cells dropped when the chunk size is known)."""
    m_res, m_size = read_manifest(root)
    cs = ChunkCoordinateSystem(m_res, m_size) if m_res and m_size else None
    vox_parts: list[NDArray[np.int32]] = []
    lo_parts: list[NDArray[np.int32]] = []
    bad: list[BadChunk] = []
    resolution: float | None = None
    for key, path in iter_chunk_files(root):
        try:
            cells = read_verified(key, path)
        except ChunkFormatError as err:
            log.warning("not exporting chunk %s: %s", key, err)
            bad.append(BadChunk(key, path, str(err)))
            continue
        if resolution is None:
            resolution = cells.resolution
        elif not same_resolution(resolution, cells.resolution):
            raise StorageError(
                f"{path} has resolution {cells.resolution:g} m but other chunks have "
                f"{resolution:g} m: export one map at a time"
            )
        vox, lo = cells.voxels, cells.logodds
        if cs is not None:
            vlo, vhi = cs.chunk_voxel_bounds(key)
            inside = np.all((vox >= vlo) & (vox < vhi), axis=1)
            vox, lo = vox[inside], lo[inside]
        vox_parts.append(vox)
        lo_parts.append(lo)
    if resolution is None:
        if m_res is None:
            raise StorageError(
                f"{root} holds no readable chunk file: nothing to export (and no resolution)"
            )
        resolution = m_res
    voxels = np.concatenate(vox_parts) if vox_parts else np.zeros((0, 3), np.int32)
    logodds = np.concatenate(lo_parts) if lo_parts else np.zeros(0, np.int32)
    return voxels, logodds, resolution, tuple(bad)


def export_upstream(root_or_map: Path | str | _HasCells, path: Path | str) -> UpstreamExportReport:
    """Write a store or an in-memory map as an upstream Bonxai ``ProbabilisticMap`` grid file.

    Upstream reads it with ``Bonxai::GetHeaderInfo`` + ``Bonxai::Deserialize<CellT>`` into
    ``ProbabilisticMap::grid()``. The file needs every root block complete, so unlike the
    PLY/PCD export this holds all cells in memory (16 bytes per cell), as upstream will.

    Args:
        root_or_map: A chunk store folder, or an object with ``resolution`` and ``cells()``
            (e.g. :class:`~rolling_bonxai.OccupancyMap`).
        path: The file to write (atomically).

    Returns:
        Cells written, cells clamped to 28 bits, and bad chunks (not exported).

    Raises:
        StorageError: If the store is not a folder, mixes resolutions, or the file cannot be
            written.
    """
    bad: tuple[BadChunk, ...] = ()
    if isinstance(root_or_map, str | Path):
        root = Path(root_or_map)
        if not root.is_dir():
            raise StorageError(f"{root} is not a folder: pass a chunk store folder or a map")
        voxels, logodds, resolution, bad = _store_cells(root)
    else:
        voxels, logodds = root_or_map.cells()
        resolution = float(root_or_map.resolution)
    data, clamped = encode_upstream(voxels, logodds, resolution)
    out = Path(path)
    try:
        write_atomic(out, data)
    except OSError as err:
        raise StorageError(f"cannot write {out}: {err.strerror or err}") from err
    if clamped:
        log.warning("%d cells clamped to the 28-bit probability_log range", clamped)
    return UpstreamExportReport(out, int(voxels.shape[0]), clamped, resolution, bad)


def import_upstream(path: Path | str) -> tuple[NDArray[np.int32], NDArray[np.int32], float]:
    """Read an upstream Bonxai ``ProbabilisticMap`` grid file.

    Args:
        path: A file written by upstream ``Bonxai::Serialize(out, map.grid())`` or by
            :func:`export_upstream`.

    Returns:
        ``(voxels (K, 3) int32, logodds (K,) int32 scale 1e6, resolution_m)``.

    Raises:
        ChunkFormatError: If the file is not such a grid (the message names the problem).
        StorageError: If the file cannot be read.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise StorageError(f"cannot read {p}: {err.strerror or err}") from err
    return decode_upstream(data, source=str(p))


def import_upstream_to_store(
    path: Path | str, dst_root: Path | str, *, chunk_size: float, now_ns: int | None = None
) -> UpstreamImportReport:
    """Split an upstream ``ProbabilisticMap`` file into the chunks of a new store (A6).

    Args:
        path: The upstream grid file.
        dst_root: The store folder to fill; must hold no chunk yet.
        chunk_size: Chunk edge in metres (a whole number of voxels of the file's resolution).
        now_ns: Stamp of the written chunks (ns since the epoch); default: now.

    Returns:
        Cells and chunks written.

    Raises:
        ChunkFormatError: If the file is not an upstream grid.
        ConfigError: If ``chunk_size`` is not a whole number of voxels.
        StorageError: If ``dst_root`` already holds chunks or cannot be written.
    """
    from rolling_bonxai.storage.filesystem import FileChunkStore

    voxels, logodds, resolution = import_upstream(path)
    cs = ChunkCoordinateSystem(resolution, chunk_size)
    dst = Path(dst_root)
    if dst.is_dir() and any(True for _ in iter_chunk_files(dst)):
        raise StorageError(f"{dst} already holds chunks: import into a new or empty folder")
    stamp = time.time_ns() if now_ns is None else int(now_ns)
    store = FileChunkStore(dst, resolution=cs.resolution, chunk_size=cs.chunk_size)
    written = 0
    try:
        if voxels.shape[0]:
            keys = cs.chunk_from_voxel(voxels)
            order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
            keys, voxels, logodds = keys[order], voxels[order], logodds[order]
            starts = np.flatnonzero(np.r_[True, np.any(keys[1:] != keys[:-1], axis=1)])
            ends = np.r_[starts[1:], keys.shape[0]]
            for s, e in zip(starts, ends, strict=True):
                key = (int(keys[s, 0]), int(keys[s, 1]), int(keys[s, 2]))
                store.write(key, encode_cells(voxels[s:e], logodds[s:e], resolution), stamp)
                written += 1
    finally:
        close = getattr(store, "close", None)
        if callable(close):
            close()
    return UpstreamImportReport(
        Path(path), dst, int(voxels.shape[0]), written, resolution, cs.chunk_size
    )
