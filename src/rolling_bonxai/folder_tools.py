"""Read-only tools for a chunk folder: inspect its chunks, export occupied voxels as PLY.

They walk the folder themselves (no :class:`FileChunkStore`, which probes writability and
cleans temporary files) so they never change what they look at.
"""

from __future__ import annotations

import logging
import re
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from rolling_bonxai.errors import ChunkFormatError, StorageError
from rolling_bonxai.types import ChunkKey

__all__ = ["ChunkInfo", "FolderReport", "chunk_files", "export_ply", "inspect_chunks"]

log = logging.getLogger(__name__)

_KEY_RE: Final = re.compile(r"^(-?(?:0|[1-9][0-9]*))_(-?(?:0|[1-9][0-9]*))_(-?(?:0|[1-9][0-9]*))$")
_QUARANTINE_DIR: Final = "_quarantine"


def chunk_files(root: Path) -> Iterator[tuple[ChunkKey, Path]]:
    """``(key, <root>/<k>/<k>.chunk)`` for every chunk folder, sorted by key."""
    if not root.is_dir():
        raise StorageError(f"{root} is not a folder: pass a chunk store folder")
    found: list[tuple[ChunkKey, Path]] = []
    for child in root.iterdir():
        match = _KEY_RE.match(child.name)
        if match is None or not child.is_dir():
            continue
        chunk = child / f"{child.name}.chunk"
        if chunk.is_file():
            found.append(((int(match[1]), int(match[2]), int(match[3])), chunk))
    yield from sorted(found)


@dataclass(frozen=True, slots=True)
class ChunkInfo:
    """One chunk file as :func:`inspect_chunks` found it.

    Attributes:
        key: Chunk coordinate.
        file_bytes: Size of the ``.chunk`` file.
        cells: Cells stored (0 if unreadable).
        occupied: Occupied cells (log-odds above the threshold).
        resolution_m: Voxel edge from the file header (0.0 if unreadable).
        integrity: ``"ok"`` (checksum matches), ``"no integrity keys"`` (e.g. written by
            C++), or ``"corrupt: <reason>"``.
    """

    key: ChunkKey
    file_bytes: int
    cells: int
    occupied: int
    resolution_m: float
    integrity: str


@dataclass(frozen=True, slots=True)
class FolderReport:
    """Everything :func:`inspect_chunks` learnt about a chunk folder."""

    root: Path
    chunks: list[ChunkInfo]
    quarantined: list[Path]

    @property
    def corrupt(self) -> list[ChunkInfo]:
        """Chunks whose integrity is not ok."""
        return [c for c in self.chunks if c.integrity.startswith("corrupt")]

    @property
    def resolutions(self) -> list[float]:
        """Distinct resolutions of the readable chunks, sorted."""
        return sorted({c.resolution_m for c in self.chunks if c.resolution_m > 0})

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict with totals and one entry per chunk."""
        return {
            "root": str(self.root),
            "chunks_on_disk": len(self.chunks),
            "cells": sum(c.cells for c in self.chunks),
            "occupied": sum(c.occupied for c in self.chunks),
            "file_bytes": sum(c.file_bytes for c in self.chunks),
            "resolutions_m": self.resolutions,
            "integrity": {
                "ok": sum(1 for c in self.chunks if c.integrity == "ok"),
                "no_integrity_keys": sum(
                    1 for c in self.chunks if c.integrity == "no integrity keys"
                ),
                "corrupt": len(self.corrupt),
            },
            "quarantined_files": [str(p) for p in self.quarantined],
            "per_chunk": [
                {
                    "key": list(c.key),
                    "file_bytes": c.file_bytes,
                    "cells": c.cells,
                    "occupied": c.occupied,
                    "resolution_m": c.resolution_m,
                    "integrity": c.integrity,
                }
                for c in self.chunks
            ],
        }


def inspect_chunks(root: Path, threshold_logodds: int = 0) -> FolderReport:
    """Read every chunk of a store folder (never writing to it) and check its integrity.

    Args:
        root: The store folder (``rolling.storage.full_save_folder_path``).
        threshold_logodds: Cells above it count as occupied (0 = probability 0.5).

    Returns:
        One :class:`ChunkInfo` per chunk and the quarantined files.

    Raises:
        StorageError: if ``root`` is not a folder, or holds no chunk store (neither a
            manifest nor any chunk folder: e.g. a data folder given by mistake).
    """
    from rolling_bonxai.grid.bonxai_format import decode_cells
    from rolling_bonxai.storage.manifest import MANIFEST_NAME
    from rolling_bonxai.storage.timestamp_file import read_timestamp_file

    files = list(chunk_files(root))
    if not files and not (root / MANIFEST_NAME).is_file():
        raise StorageError(
            f"{root} holds no chunk store: no {MANIFEST_NAME} and no <x>_<y>_<z>/<x>_<y>_<z>.chunk "
            "folders; pass the folder set by rolling.storage.full_save_folder_path"
        )
    infos: list[ChunkInfo] = []
    for key, chunk_file in files:
        try:
            data = chunk_file.read_bytes()
        except OSError as err:
            infos.append(ChunkInfo(key, 0, 0, 0, 0.0, f"corrupt: cannot read ({err})"))
            continue
        integrity = "no integrity keys"
        stamp_file = chunk_file.with_suffix(".timestamp")
        try:
            record = read_timestamp_file(stamp_file) if stamp_file.is_file() else None
        except (ChunkFormatError, OSError) as err:
            record = None
            integrity = f"corrupt: unreadable timestamp ({err})"
        if record is not None and record.integrity is not None:
            ok = record.integrity.matches(len(data), zlib.crc32(data))
            integrity = "ok" if ok else "corrupt: checksum mismatch"
        try:
            cells = decode_cells(data, source=str(chunk_file))
        except ChunkFormatError as err:
            infos.append(ChunkInfo(key, len(data), 0, 0, 0.0, f"corrupt: {err}"))
            continue
        occupied = int(np.count_nonzero(cells.logodds > threshold_logodds))
        infos.append(
            ChunkInfo(
                key, len(data), int(cells.voxels.shape[0]), occupied, cells.resolution, integrity
            )
        )
    qdir = root / _QUARANTINE_DIR
    quarantined = sorted(p for p in qdir.iterdir() if p.is_file()) if qdir.is_dir() else []
    return FolderReport(root, infos, quarantined)


def export_ply(
    root: Path,
    out: Path,
    *,
    binary: bool = True,
    threshold_logodds: int = 0,
) -> tuple[int, int]:
    """Write the occupied voxel centres of a chunk folder as a PLY point cloud.

    A thin wrapper of :func:`rolling_bonxai.export.export_store` (which also writes PCD, free
    voxels, probabilities and boxes): chunk by chunk, verified, atomic.

    Args:
        root: The store folder.
        out: The ``.ply`` file to write.
        binary: ``binary_little_endian`` (True) or ``ascii`` (False).
        threshold_logodds: Cells above it count as occupied.

    Returns:
        (vertices written, chunk files skipped because they could not be read or verified).

    Raises:
        StorageError: if ``root`` is not a folder or its chunks disagree on the resolution.
    """
    from rolling_bonxai.export.pointcloud_files import export_store

    report = export_store(root, out, fmt="ply", binary=binary, threshold_logodds=threshold_logodds)
    return report.points, len(report.bad_chunks)
