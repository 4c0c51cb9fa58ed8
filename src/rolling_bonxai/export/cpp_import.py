"""Import a folder written by C++ Rolling-Bonxai, every voxel moved to the chunk that owns it.

The C++ map assigned voxels to chunks with three rules that disagree at chunk boundaries
(SPEC C §4, §9.4, bug D5): endpoints by the metric point, ray voxels by the voxel's corner,
bounds from floored metric boxes. So a C++ chunk file can hold voxels that, under our single
ownership rule (A6), belong to a neighbouring chunk, and the same voxel can be stored in two
chunk files. Loading such a folder directly keeps only the cells each file owns: the others
are dropped (0.9-5.4 % of cells, measured on real maps).

This import reads every chunk file (verified, never modified), routes every cell to its A6
owner and writes our chunks with :meth:`FileChunkStore.write` (atomic). Two passes keep the
memory bounded by one chunk plus the misplaced cells: the first collects the cells stored in
a foreign chunk, the second re-reads each chunk, adds the cells moved into it and writes it.

**Duplicates** (one voxel in several files): the copy with the largest ``|logodds|`` wins;
on a tie the copy stored in the owning chunk, then the one in the smallest chunk key. Each
C++ copy received a disjoint share of the voxel's updates, so none is complete; the copy
with the strongest evidence is the one that agrees with most of them (a sum of the copies is
not exact either, because every update was clamped separately). Log-odds are copied as
stored: C++ cells carry its +28 start offset (0.000028 log-odds), which changes no class
except for a cell at exactly 28, occupied in both maps.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.errors import ChunkFormatError, StorageError
from rolling_bonxai.export._store_reader import (
    BadChunk,
    iter_chunk_files,
    read_verified,
    same_resolution,
)
from rolling_bonxai.grid.bonxai_format import encode_cells
from rolling_bonxai.types import ChunkKey

__all__ = ["ImportReport", "import_cpp_folder", "resolve_duplicates"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ImportReport:
    """Counts of :func:`import_cpp_folder`.

    Attributes:
        src_root: The C++ folder read.
        dst_root: The store written.
        chunks_read: Source chunk files read.
        chunks_written: Chunk files written to ``dst_root``.
        cells_read: Cell copies in the source files read.
        cells_in_place: Copies stored in the chunk that owns them (what a naive import keeps).
        cells_foreign: Copies stored in a chunk that does not own them (a naive import
            drops them).
        cells_moved: Voxels written to another chunk than the file their kept copy came
            from (foreign copies that won or had no rival).
        duplicate_voxels: Voxels stored more than once, resolved by the duplicate rule.
        duplicate_copies_dropped: Copies discarded by it (``cells_read − cells_written``).
        cells_written: Voxels written (one per voxel).
        bad_chunks: Source files not imported (unreadable or undecodable).
        resolution: Voxel edge in metres.
        chunk_size: Chunk edge in metres.
    """

    src_root: Path
    dst_root: Path
    chunks_read: int
    chunks_written: int
    cells_read: int
    cells_in_place: int
    cells_foreign: int
    cells_moved: int
    duplicate_voxels: int
    duplicate_copies_dropped: int
    cells_written: int
    bad_chunks: tuple[BadChunk, ...] = field(default=())
    resolution: float = 0.0
    chunk_size: float = 0.0

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of the counts."""
        return {
            "src_root": str(self.src_root),
            "dst_root": str(self.dst_root),
            "chunks_read": self.chunks_read,
            "chunks_written": self.chunks_written,
            "cells_read": self.cells_read,
            "cells_in_place": self.cells_in_place,
            "cells_foreign": self.cells_foreign,
            "cells_moved": self.cells_moved,
            "duplicate_voxels": self.duplicate_voxels,
            "duplicate_copies_dropped": self.duplicate_copies_dropped,
            "cells_written": self.cells_written,
            "bad_chunks": [{"key": list(b.key), "reason": b.reason} for b in self.bad_chunks],
            "resolution_m": self.resolution,
            "chunk_size_m": self.chunk_size,
        }


def resolve_duplicates(
    voxels: NDArray[np.int32],
    logodds: NDArray[np.int32],
    in_place: NDArray[np.bool_],
    source_rank: NDArray[np.int64],
) -> tuple[NDArray[np.intp], int]:
    """Pick one copy per voxel: largest ``|logodds|``, then in-place, then lowest source.

    Args:
        voxels: (K, 3) int32 voxel of each copy.
        logodds: (K,) int32 log-odds of each copy.
        in_place: (K,) bool, the copy was stored in the chunk that owns the voxel.
        source_rank: (K,) int64 rank of the source chunk key (smaller wins a tie).

    Returns:
        ``(indices of the kept copies, number of voxels that had more than one copy)``.
    """
    if voxels.shape[0] == 0:
        return np.zeros(0, dtype=np.intp), 0
    strength = np.abs(logodds.astype(np.int64))
    order = np.lexsort(
        (
            source_rank,
            ~in_place,
            -strength,
            voxels[:, 2],
            voxels[:, 1],
            voxels[:, 0],
        )
    )
    v = voxels[order]
    first = np.r_[True, np.any(v[1:] != v[:-1], axis=1)]
    kept: NDArray[np.intp] = order[first]
    group_sizes = np.diff(np.r_[np.flatnonzero(first), v.shape[0]])
    return kept, int(np.count_nonzero(group_sizes > 1))


def _existing_chunks(dst: Path) -> int:
    return sum(1 for _ in iter_chunk_files(dst)) if dst.is_dir() else 0


def import_cpp_folder(
    src_root: Path | str,
    dst_root: Path | str,
    *,
    resolution: float,
    chunk_size: float,
    now_ns: int | None = None,
) -> ImportReport:
    """Import a C++ Rolling-Bonxai chunk folder into a new store, voxels in their A6 chunks.

    Args:
        src_root: The C++ folder (``<x>_<y>_<z>/<x>_<y>_<z>.chunk`` files); only read.
        dst_root: The store to create; must differ from ``src_root`` and hold no chunk.
        resolution: Voxel edge in metres of the C++ map; every file must agree (six decimals).
        chunk_size: Chunk edge in metres of the C++ map (``rolling.coordinate_system
            .chunk_size``); a whole number of voxels.
        now_ns: Stamp for the written chunks (ns since the epoch); default: now.

    Returns:
        The counts (see :class:`ImportReport`).

    Raises:
        ConfigError: If ``chunk_size`` is not a whole number of voxels.
        StorageError: If a folder is missing, ``dst_root`` is ``src_root`` or already holds
            chunks, a file's resolution differs from ``resolution`` (nothing is written
            then), or a chunk cannot be written.
    """
    from rolling_bonxai.storage.filesystem import FileChunkStore

    src, dst = Path(src_root), Path(dst_root)
    cs = ChunkCoordinateSystem(resolution, chunk_size)
    if not src.is_dir():
        raise StorageError(f"{src} is not a folder: pass the C++ storage folder")
    if dst.resolve() == src.resolve():
        raise StorageError(f"destination {dst} is the source folder: import into a new folder")
    existing = _existing_chunks(dst)
    if existing:
        raise StorageError(
            f"{dst} already holds {existing} chunks: import into a new or empty folder"
        )
    files = list(iter_chunk_files(src))
    rank = {key: i for i, (key, _) in enumerate(files)}

    # Pass 1: verify every file, count, and keep the cells stored in a foreign chunk.
    foreign_vox: list[NDArray[np.int32]] = []
    foreign_lo: list[NDArray[np.int32]] = []
    foreign_rank: list[NDArray[np.int64]] = []
    bad: list[BadChunk] = []
    good: list[tuple[ChunkKey, Path]] = []
    cells_read = cells_in_place = 0
    for key, path in files:
        try:
            cells = read_verified(key, path)
        except ChunkFormatError as err:
            log.warning("not importing chunk %s: %s", key, err)
            bad.append(BadChunk(key, path, str(err)))
            continue
        if not same_resolution(cells.resolution, cs.resolution):
            raise StorageError(
                f"{path} has resolution {cells.resolution:g} m, not {cs.resolution:g} m: pass "
                "the resolution of the C++ map (occupancy.resolution); nothing was written"
            )
        owner = cs.chunk_from_voxel(cells.voxels)
        home = np.all(owner == np.asarray(key, dtype=np.int32), axis=1)
        cells_read += int(home.size)
        cells_in_place += int(np.count_nonzero(home))
        if not home.all():
            away = ~home
            foreign_vox.append(cells.voxels[away])
            foreign_lo.append(cells.logodds[away])
            foreign_rank.append(np.full(int(np.count_nonzero(away)), rank[key], dtype=np.int64))
        good.append((key, path))
        del cells
    f_vox = np.concatenate(foreign_vox) if foreign_vox else np.zeros((0, 3), np.int32)
    f_lo = np.concatenate(foreign_lo) if foreign_lo else np.zeros(0, np.int32)
    f_rank = np.concatenate(foreign_rank) if foreign_rank else np.zeros(0, np.int64)
    f_owner = cs.chunk_from_voxel(f_vox) if f_vox.shape[0] else np.zeros((0, 3), np.int32)
    by_owner: dict[ChunkKey, NDArray[np.intp]] = {}
    if f_vox.shape[0]:
        uniq, inverse = np.unique(f_owner, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        for i, k in enumerate(uniq):
            by_owner[(int(k[0]), int(k[1]), int(k[2]))] = np.flatnonzero(inverse == i)

    # Pass 2: each owner chunk = its own in-place cells + the cells moved into it.
    stamp = time.time_ns() if now_ns is None else int(now_ns)
    good_paths = dict(good)
    owners = sorted(set(good_paths) | set(by_owner))
    store = FileChunkStore(dst, resolution=cs.resolution, chunk_size=cs.chunk_size)
    chunks_written = cells_written = cells_moved = dup_voxels = 0
    try:
        for key in owners:
            parts_v: list[NDArray[np.int32]] = []
            parts_l: list[NDArray[np.int32]] = []
            parts_home: list[NDArray[np.bool_]] = []
            parts_rank: list[NDArray[np.int64]] = []
            if key in good_paths:
                cells = read_verified(key, good_paths[key])
                home = np.all(
                    cs.chunk_from_voxel(cells.voxels) == np.asarray(key, dtype=np.int32), axis=1
                )
                parts_v.append(cells.voxels[home])
                parts_l.append(cells.logodds[home])
                parts_home.append(np.ones(int(np.count_nonzero(home)), dtype=bool))
                parts_rank.append(np.full(int(np.count_nonzero(home)), rank[key], np.int64))
                del cells
            moved_idx = by_owner.get(key)
            if moved_idx is not None:
                parts_v.append(f_vox[moved_idx])
                parts_l.append(f_lo[moved_idx])
                parts_home.append(np.zeros(moved_idx.shape[0], dtype=bool))
                parts_rank.append(f_rank[moved_idx])
            vox = np.concatenate(parts_v)
            lo = np.concatenate(parts_l)
            is_home = np.concatenate(parts_home)
            kept, dups = resolve_duplicates(vox, lo, is_home, np.concatenate(parts_rank))
            dup_voxels += dups
            cells_moved += int(np.count_nonzero(~is_home[kept]))
            if kept.shape[0] == 0:
                continue
            store.write(key, encode_cells(vox[kept], lo[kept], cs.resolution), stamp)
            chunks_written += 1
            cells_written += int(kept.shape[0])
    finally:
        close = getattr(store, "close", None)
        if callable(close):
            close()
    report = ImportReport(
        src_root=src,
        dst_root=dst,
        chunks_read=len(good),
        chunks_written=chunks_written,
        cells_read=cells_read,
        cells_in_place=cells_in_place,
        cells_foreign=cells_read - cells_in_place,
        cells_moved=cells_moved,
        duplicate_voxels=dup_voxels,
        duplicate_copies_dropped=cells_read - cells_written,
        cells_written=cells_written,
        bad_chunks=tuple(bad),
        resolution=cs.resolution,
        chunk_size=cs.chunk_size,
    )
    log.info(
        "imported %s: %d cells read, %d moved to their owning chunk, %d duplicates resolved",
        src,
        cells_read,
        cells_moved,
        dup_voxels,
    )
    return report
