"""Read-only access to a chunk folder: verified chunk reads and the store's geometry.

Everything here only reads. Unlike :class:`~rolling_bonxai.storage.filesystem.FileChunkStore`
it never touches a ``.timestamp`` (no access count), never quarantines a bad chunk and never
removes temporary files, so tools can look at a store that a running map owns.

A chunk is *verified* like the store verifies it on load: when its ``.timestamp`` holds our
integrity keys, the ``.chunk`` must match the new or the previous (size, crc32) pair; then it
must decode as a Bonxai ``CellOcc`` grid. A chunk written by C++ (no integrity keys) is only
decoded.
"""

from __future__ import annotations

import logging
import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import yaml

from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.errors import ChunkFormatError, StorageError
from rolling_bonxai.folder_tools import chunk_files
from rolling_bonxai.grid.bonxai_format import DecodedCells, decode_cells
from rolling_bonxai.storage.timestamp_file import read_timestamp_file
from rolling_bonxai.types import ChunkKey

__all__ = [
    "MANIFEST_NAME",
    "BadChunk",
    "StoreGeometry",
    "bbox_overlaps_chunk",
    "check_bbox",
    "infer_voxels_per_chunk",
    "iter_chunk_files",
    "read_manifest",
    "read_verified",
    "resolve_geometry",
    "same_resolution",
]

log = logging.getLogger(__name__)

MANIFEST_NAME: Final = "rolling_bonxai_store.yaml"
"""The store manifest written by newer stores (read leniently, never required)."""
_RESOLUTION_REL_TOL: Final = 1e-6
_MAX_MANIFEST_BYTES: Final = 64 * 1024


@dataclass(frozen=True, slots=True)
class BadChunk:
    """A chunk file that could not be used, and why.

    Attributes:
        key: Chunk coordinate.
        path: The ``.chunk`` file (left untouched).
        reason: What is wrong, e.g. ``"checksum mismatch: ..."`` or a decode error.
    """

    key: ChunkKey
    path: Path
    reason: str


@dataclass(frozen=True, slots=True)
class StoreGeometry:
    """Resolution and chunk size of a store, and where they came from.

    Attributes:
        resolution: Voxel edge in metres.
        chunk_size: Chunk edge in metres, or ``None`` when unknown.
        source: ``"argument"``, ``"manifest"``, ``"chunk files"`` or a mix of them.
    """

    resolution: float
    chunk_size: float | None
    source: str

    def coordinate_system(self) -> ChunkCoordinateSystem | None:
        """The A6 coordinate system, or ``None`` when the chunk size is unknown."""
        if self.chunk_size is None:
            return None
        return ChunkCoordinateSystem(self.resolution, self.chunk_size)


def iter_chunk_files(root: Path) -> Iterator[tuple[ChunkKey, Path]]:
    """``(key, <root>/<k>/<k>.chunk)`` for every chunk folder, sorted by key.

    Raises:
        StorageError: if ``root`` is not a folder.
    """
    return chunk_files(Path(root))


def read_verified(key: ChunkKey, chunk_file: Path) -> DecodedCells:
    """Read one chunk file, check it against its stamp's integrity keys, decode it.

    Nothing is written: the stamp is not touched and a bad file stays where it is.

    Args:
        key: The chunk coordinate (for messages).
        chunk_file: ``<root>/<k>/<k>.chunk``.

    Returns:
        The decoded cells (global voxel indices, log-odds, resolution).

    Raises:
        ChunkFormatError: if the file cannot be read, does not match its stamp's checksum,
            or does not decode.
    """
    try:
        data = chunk_file.read_bytes()
    except OSError as err:
        raise ChunkFormatError(f"{chunk_file}: cannot read ({err.strerror or err})") from err
    stamp_file = chunk_file.with_suffix(".timestamp")
    record = None
    if stamp_file.is_file():
        try:
            record = read_timestamp_file(stamp_file)
        except (ChunkFormatError, OSError) as err:
            # The store treats an unreadable stamp as missing; so do we.
            log.warning("chunk %s: unreadable timestamp, checksum not verified: %s", key, err)
    if record is not None and record.integrity is not None:
        integrity = record.integrity
        size, crc = len(data), zlib.crc32(data)
        if not integrity.matches(size, crc):
            raise ChunkFormatError(
                f"{chunk_file}: checksum mismatch: its .timestamp expects crc32 "
                f"{integrity.crc32:#010x} ({integrity.size_bytes} bytes), the file has crc32 "
                f"{crc:#010x} ({size} bytes)"
            )
    return decode_cells(data, source=str(chunk_file))


def same_resolution(a: float, b: float) -> bool:
    """Whether two resolutions agree to the six decimals a chunk header keeps."""
    return math.isclose(a, b, rel_tol=_RESOLUTION_REL_TOL, abs_tol=5e-7)


def _find_number(doc: object, names: tuple[str, ...], depth: int = 0) -> float | None:
    """First finite positive number stored under one of ``names`` (top level or nested)."""
    if not isinstance(doc, dict) or depth > 2:
        return None
    for name in names:
        value = doc.get(name)
        if isinstance(value, int | float) and not isinstance(value, bool):
            number = float(value)
            if math.isfinite(number) and number > 0:
                return number
    for value in doc.values():
        found = _find_number(value, names, depth + 1)
        if found is not None:
            return found
    return None


def read_manifest(root: Path) -> tuple[float | None, float | None]:
    """Resolution and chunk size from ``<root>/rolling_bonxai_store.yaml``, if it exists.

    The manifest is read leniently: a missing or unreadable file, or missing keys, give
    ``None`` (logged), never an error. Keys looked for: ``resolution`` (or
    ``resolution_m``) and ``chunk_size`` (or ``chunk_size_m``), at the top level or nested.

    Args:
        root: The store folder.

    Returns:
        ``(resolution_m, chunk_size_m)``, each ``None`` when not found.
    """
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        return None, None
    try:
        text = path.read_bytes()[:_MAX_MANIFEST_BYTES]
        doc = yaml.safe_load(text)
    except (OSError, yaml.YAMLError) as err:
        log.warning("ignoring unreadable store manifest %s: %s", path, err)
        return None, None
    resolution = _find_number(doc, ("resolution", "resolution_m"))
    chunk_size = _find_number(doc, ("chunk_size", "chunk_size_m"))
    if chunk_size is None:
        n = _find_number(doc, ("voxels_per_chunk",))
        if n is not None and resolution is not None:
            chunk_size = n * resolution
    return resolution, chunk_size


def infer_voxels_per_chunk(
    extents: list[tuple[ChunkKey, np.ndarray, np.ndarray]], max_voxels: int = 1 << 14
) -> list[int]:
    """Voxels per chunk edge ``n`` consistent with where the cells of each chunk lie (A6).

    Chunk ``c`` owns voxels ``[c·n − ⌊n/2⌋, (c+1)·n − ⌊n/2⌋)`` per axis; each chunk's cell
    extent rules out the ``n`` for which some cell would fall outside.

    Args:
        extents: ``(key, vmin, vmax)`` per non-empty chunk; vmin/vmax are (3,) int voxel
            indices (inclusive) of the chunk's cells.
        max_voxels: Largest ``n`` tried.

    Returns:
        Every candidate ``n`` in ``[1, max_voxels]``, ascending (empty if none fits).
    """
    n = np.arange(1, max_voxels + 1, dtype=np.int64)
    ok = np.ones(n.shape, dtype=bool)
    half = n // 2
    for key, vmin, vmax in extents:
        for axis in range(3):
            c = int(key[axis])
            lo = c * n - half
            ok &= (lo <= int(vmin[axis])) & (int(vmax[axis]) < lo + n)
    return [int(v) for v in n[ok]]


def check_bbox(bbox_m: object) -> tuple[np.ndarray, np.ndarray] | None:
    """Validate a metric box ``(x0, y0, z0, x1, y1, z1)``; ``None`` passes through.

    Returns:
        ``(lo, hi)`` (3,) float64 arrays in metres, or ``None``.

    Raises:
        ValueError: if the box is not six finite numbers with ``lo <= hi``.
    """
    if bbox_m is None:
        return None
    box = np.asarray(bbox_m, dtype=np.float64).reshape(-1)
    if box.shape != (6,) or not np.isfinite(box).all():
        raise ValueError(f"bbox_m must be six finite numbers x0,y0,z0,x1,y1,z1, got {bbox_m!r}")
    lo, hi = box[:3].copy(), box[3:].copy()
    if np.any(lo > hi):
        raise ValueError(f"bbox_m {bbox_m!r}: each of x0,y0,z0 must be <= x1,y1,z1")
    return lo, hi


def bbox_overlaps_chunk(
    cs: ChunkCoordinateSystem, key: ChunkKey, box: tuple[np.ndarray, np.ndarray]
) -> bool:
    """Whether a chunk may hold a voxel whose centre lies in the closed box."""
    vlo, vhi = cs.chunk_voxel_bounds(key)
    res = cs.resolution
    centre_lo = (vlo.astype(np.float64) + 0.5) * res
    centre_hi = (vhi.astype(np.float64) - 0.5) * res
    return bool(np.all(centre_lo <= box[1]) and np.all(centre_hi >= box[0]))


def resolve_geometry(
    root: Path,
    *,
    resolution: float | None = None,
    chunk_size: float | None = None,
    need_chunk_size: bool = False,
) -> StoreGeometry:
    """Work out a store's resolution and chunk size: arguments, then manifest, then files.

    The resolution comes from the first readable chunk header when neither the argument nor
    the manifest gives it. The chunk size, when needed and not given, is inferred from the
    cell extents of every chunk (one pass, one chunk in memory at a time); it must be the
    only size consistent with them.

    Args:
        root: The store folder.
        resolution: Voxel edge in metres, or ``None``.
        chunk_size: Chunk edge in metres, or ``None``.
        need_chunk_size: Raise if the chunk size cannot be determined.

    Returns:
        The geometry.

    Raises:
        StorageError: if ``root`` is not a folder, holds no readable chunk and no resolution
            is known, or the chunk size is needed but ambiguous.
    """
    root = Path(root)
    if not root.is_dir():
        raise StorageError(f"{root} is not a folder: pass a chunk store folder")
    m_res, m_size = read_manifest(root)
    sources: list[str] = []
    res = resolution if resolution is not None else m_res
    size = chunk_size if chunk_size is not None else m_size
    if resolution is not None or chunk_size is not None:
        sources.append("argument")
    if (resolution is None and m_res is not None) or (chunk_size is None and m_size is not None):
        sources.append("manifest")
    need_scan = res is None or (need_chunk_size and size is None)
    if need_scan:
        extents: list[tuple[ChunkKey, np.ndarray, np.ndarray]] = []
        for key, path in iter_chunk_files(root):
            try:
                cells = read_verified(key, path)
            except ChunkFormatError as err:
                log.warning("chunk %s skipped while reading the store geometry: %s", key, err)
                continue
            if res is None:
                res = cells.resolution
            if cells.voxels.shape[0]:
                extents.append((key, cells.voxels.min(axis=0), cells.voxels.max(axis=0)))
            if not (need_chunk_size and size is None):
                break
        if res is None:
            raise StorageError(
                f"{root} holds no readable chunk file and no {MANIFEST_NAME}: the resolution "
                "is unknown; pass a chunk store folder"
            )
        if need_chunk_size and size is None:
            candidates = infer_voxels_per_chunk(extents)
            if len(candidates) != 1:
                shown = ", ".join(str(c) for c in candidates[:5]) or "none"
                raise StorageError(
                    f"{root} has no {MANIFEST_NAME} and the chunk size cannot be inferred from "
                    f"its cells (voxels per chunk could be {shown}"
                    f"{', ...' if len(candidates) > 5 else ''}): pass chunk_size= "
                    "(rolling.coordinate_system.chunk_size of the map that wrote it)"
                )
            size = candidates[0] * res
        sources.append("chunk files")
    assert res is not None
    return StoreGeometry(float(res), None if size is None else float(size), " + ".join(sources))
