"""A read-only view of a whole chunk store, for planners and tools (no driving needed).

:class:`StoreView` answers the map's queries for any place in a saved store: it finds the
chunk that owns each voxel (A6), decodes that chunk on first use and keeps the most recently
used ``cache_chunks`` of them. It never writes: no ``.timestamp`` is touched, no store lock is
taken, nothing is quarantined. A corrupt chunk (checksum mismatch, undecodable) is listed in
:attr:`StoreView.bad_chunks` and reads as unknown, or raises with ``strict=True``; its file
stays untouched.

The view reads a snapshot: chunks written after it cached them are not re-read (call
:meth:`StoreView.clear_cache`), and chunk files created after it opened are not seen (call
:meth:`StoreView.refresh`).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.errors import ChunkFormatError
from rolling_bonxai.export._store_reader import (
    BadChunk,
    bbox_overlaps_chunk,
    check_bbox,
    iter_chunk_files,
    read_verified,
    resolve_geometry,
    same_resolution,
)
from rolling_bonxai.types import BoolArray, ChunkKey, LogoddsArray, Voxels

__all__ = ["CacheInfo", "StoreView"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class CacheInfo:
    """Counters of the view's chunk cache.

    Attributes:
        hits: Lookups served from the cache.
        misses: Lookups that decoded a chunk file.
        cached: Chunks in the cache now.
        peak: Most chunks ever held at once (never above ``limit``).
        limit: The bound (``cache_chunks``).
    """

    hits: int
    misses: int
    cached: int
    peak: int
    limit: int


class _ChunkTable:
    """One decoded chunk as a sorted table of packed local voxel keys (pure, immutable)."""

    __slots__ = ("keys", "logodds", "voxels")

    def __init__(self, voxels: Voxels, logodds: LogoddsArray, lo: NDArray[np.int64], n: int):
        packed = _pack(voxels.astype(np.int64) - lo, n)
        order = np.argsort(packed, kind="stable")
        self.keys = packed[order]
        self.voxels = voxels[order]
        self.logodds = logodds[order]

    def lookup(self, local: NDArray[np.int64], n: int) -> tuple[LogoddsArray, BoolArray]:
        """Log-odds and existence of (K, 3) local voxel indices of this chunk."""
        packed = _pack(local, n)
        if self.keys.size == 0:
            return np.zeros(packed.shape[0], np.int32), np.zeros(packed.shape[0], bool)
        idx = np.minimum(np.searchsorted(self.keys, packed), self.keys.shape[0] - 1)
        found: BoolArray = self.keys[idx] == packed
        values: LogoddsArray = np.where(found, self.logodds[idx], 0).astype(np.int32)
        return values, found


def _pack(local: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """Packed key of (K, 3) local voxel indices in [0, n)."""
    out: NDArray[np.int64] = local[:, 0] + n * (local[:, 1] + n * local[:, 2])
    return out


class StoreView:
    """Query a saved store without loading it: a bounded LRU cache of decoded chunks.

    Args:
        root: The store folder (``rolling.storage.full_save_folder_path``).
        cache_chunks: Most decoded chunks kept in memory (≥ 1).
        resolution: Voxel edge in metres; default from the manifest or the chunk headers.
        chunk_size: Chunk edge in metres; default from ``rolling_bonxai_store.yaml`` if
            present, else inferred from the cells of every chunk (one pass at open; an
            ambiguous store raises and asks for it).
        threshold_logodds: Occupied above it, free below it (0 = probability 0.5).
        strict: Raise :class:`ChunkFormatError` when a query needs a corrupt chunk, instead
            of reading it as unknown.

    Raises:
        ValueError: If ``cache_chunks`` < 1.
        StorageError: If ``root`` is not a store folder or its geometry cannot be found.
        ConfigError: If the chunk size is not a whole number of voxels.
    """

    def __init__(
        self,
        root: Path | str,
        *,
        cache_chunks: int = 64,
        resolution: float | None = None,
        chunk_size: float | None = None,
        threshold_logodds: int = 0,
        strict: bool = False,
    ) -> None:
        if isinstance(cache_chunks, bool) or not isinstance(cache_chunks, int) or cache_chunks < 1:
            raise ValueError(f"cache_chunks must be an int >= 1, got {cache_chunks!r}")
        self._root = Path(root)
        geometry = resolve_geometry(
            self._root, resolution=resolution, chunk_size=chunk_size, need_chunk_size=True
        )
        assert geometry.chunk_size is not None
        self._cs = ChunkCoordinateSystem(geometry.resolution, geometry.chunk_size)
        self._geometry_source = geometry.source
        self._limit = cache_chunks
        self._threshold = int(threshold_logodds)
        self._strict = strict
        self._cache: OrderedDict[ChunkKey, _ChunkTable] = OrderedDict()
        self._mutex = threading.RLock()  # queries from several threads share the cache
        self._bad: dict[ChunkKey, BadChunk] = {}
        self._hits = self._misses = self._peak = 0
        self._foreign = 0
        self._files: dict[ChunkKey, Path] = {}
        self.refresh()
        log.debug(
            "store view of %s: %d chunks, resolution %g m, chunk size %g m (%s)",
            self._root,
            len(self._files),
            self._cs.resolution,
            self._cs.chunk_size,
            self._geometry_source,
        )

    # ------------------------------------------------------------------ properties

    @property
    def root(self) -> Path:
        """The store folder."""
        return self._root

    @property
    def resolution(self) -> float:
        """Voxel edge in metres."""
        return self._cs.resolution

    @property
    def chunk_size(self) -> float:
        """Chunk edge in metres."""
        return self._cs.chunk_size

    @property
    def coordinate_system(self) -> ChunkCoordinateSystem:
        """The A6 coordinate system of the store."""
        return self._cs

    @property
    def bad_chunks(self) -> list[BadChunk]:
        """Chunks found corrupt so far (each listed once), sorted by key."""
        return [self._bad[k] for k in sorted(self._bad)]

    @property
    def foreign_cells(self) -> int:
        """Cells ignored so far because they lie outside the chunk whose file holds them."""
        return self._foreign

    def cache_info(self) -> CacheInfo:
        """Hits, misses and size of the chunk cache."""
        return CacheInfo(self._hits, self._misses, len(self._cache), self._peak, self._limit)

    def chunk_keys(self) -> list[ChunkKey]:
        """Keys of every chunk file in the store, sorted."""
        return sorted(self._files)

    def refresh(self) -> None:
        """Re-list the chunk files (new chunks become visible; the cache is kept)."""
        files = dict(iter_chunk_files(self._root))
        with self._mutex:
            self._files = files

    def clear_cache(self) -> None:
        """Forget every decoded chunk (re-read them on the next query)."""
        with self._mutex:
            self._cache.clear()

    # ------------------------------------------------------------------ chunk access

    def _table(self, key: ChunkKey) -> _ChunkTable | None:
        """The decoded chunk, from the cache or its file; ``None`` if absent or corrupt."""
        table = self._cache.get(key)
        if table is not None:
            self._cache.move_to_end(key)
            self._hits += 1
            return table
        path = self._files.get(key)
        if path is None:
            return None
        if key in self._bad:
            if self._strict:
                raise ChunkFormatError(self._bad[key].reason)
            return None
        self._misses += 1
        try:
            cells = read_verified(key, path)
            if not same_resolution(cells.resolution, self._cs.resolution):
                raise ChunkFormatError(
                    f"{path}: written at resolution {cells.resolution:g} m, the store uses "
                    f"{self._cs.resolution:g} m"
                )
        except ChunkFormatError as err:
            log.warning(
                "chunk %s of %s is unusable (file left untouched): %s", key, self._root, err
            )
            self._bad[key] = BadChunk(key, path, str(err))
            if self._strict:
                raise
            return None
        lo, hi = self._cs.chunk_voxel_bounds(key)
        vox = cells.voxels
        inside = np.all((vox >= lo) & (vox < hi), axis=1)
        if not inside.all():
            self._foreign += int(inside.size - np.count_nonzero(inside))
            table = _ChunkTable(vox[inside], cells.logodds[inside], lo, self._cs.voxels_per_chunk)
        else:
            table = _ChunkTable(vox, cells.logodds, lo, self._cs.voxels_per_chunk)
        del cells
        while len(self._cache) >= self._limit:
            self._cache.popitem(last=False)
        self._cache[key] = table
        self._peak = max(self._peak, len(self._cache))
        return table

    # ------------------------------------------------------------------ queries

    def logodds_at(self, voxels: ArrayLike) -> LogoddsArray:
        """Log-odds of each voxel; 0 where unknown (no cell, no chunk, or a corrupt chunk).

        Args:
            voxels: (N, 3) or (3,) integer global voxel indices.

        Returns:
            (N,) int32 fixed-point log-odds (scale 1e6).
        """
        return self._lookup(voxels)[0]

    def _lookup(self, voxels: ArrayLike) -> tuple[LogoddsArray, BoolArray]:
        with self._mutex:
            return self._lookup_locked(voxels)

    def _lookup_locked(self, voxels: ArrayLike) -> tuple[LogoddsArray, BoolArray]:
        vox = np.asarray(voxels)
        if vox.dtype.kind not in "iu":
            raise ValueError(f"voxel indices must be integers, got dtype {vox.dtype}")
        vox = vox.reshape(-1, 3).astype(np.int64)
        values = np.zeros(vox.shape[0], dtype=np.int32)
        exists = np.zeros(vox.shape[0], dtype=bool)
        if vox.shape[0] == 0:
            return values, exists
        chunks = self._cs.chunk_from_voxel(vox)
        uniq, inverse = np.unique(chunks, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        n = self._cs.voxels_per_chunk
        for i, ck in enumerate(uniq):
            key = (int(ck[0]), int(ck[1]), int(ck[2]))
            table = self._table(key)
            if table is None:
                continue
            rows = np.flatnonzero(inverse == i)
            lo, _ = self._cs.chunk_voxel_bounds(key)
            v, f = table.lookup(vox[rows] - lo, n)
            values[rows] = v
            exists[rows] = f
        return values, exists

    def _classify(self, points: ArrayLike) -> tuple[LogoddsArray, BoolArray]:
        return self._lookup(self._cs.voxel_from_point(np.asarray(points, dtype=np.float64)))

    def is_occupied(self, points: ArrayLike) -> BoolArray:
        """(N,) bool: the voxel of each (N, 3) point (metres, map frame) is occupied."""
        values, exists = self._classify(points)
        out: BoolArray = exists & (values > self._threshold)
        return out

    def is_free(self, points: ArrayLike) -> BoolArray:
        """(N,) bool: the voxel of each (N, 3) point (metres, map frame) is free."""
        values, exists = self._classify(points)
        out: BoolArray = exists & (values < self._threshold)
        return out

    def is_unknown(self, points: ArrayLike) -> BoolArray:
        """(N,) bool: the voxel of each point has no cell or sits exactly at the threshold."""
        values, exists = self._classify(points)
        out: BoolArray = ~exists | (values == self._threshold)
        return out

    def occupied_voxels(
        self, bbox_m: tuple[float, float, float, float, float, float] | None = None
    ) -> Voxels:
        """Occupied voxels of the store, chunk by chunk (only chunks overlapping the box).

        Args:
            bbox_m: ``(x0, y0, z0, x1, y1, z1)`` metres, map frame: only voxels whose centre
                lies in this closed box; ``None`` for the whole store.

        Returns:
            (K, 3) int32 voxel indices, grouped by chunk in key order.
        """
        box = check_bbox(bbox_m)
        res = self._cs.resolution
        parts: list[Voxels] = []
        with self._mutex:
            for key in self.chunk_keys():
                if box is not None and not bbox_overlaps_chunk(self._cs, key, box):
                    continue
                table = self._table(key)
                if table is None:
                    continue
                vox = table.voxels[table.logodds > self._threshold]
                if box is not None:
                    centres = (vox.astype(np.float64) + 0.5) * res
                    vox = vox[np.all((centres >= box[0]) & (centres <= box[1]), axis=1)]
                parts.append(vox)
        if not parts:
            return np.zeros((0, 3), dtype=np.int32)
        out: Voxels = np.concatenate(parts).astype(np.int32, copy=False)
        return out

    def __repr__(self) -> str:
        return (
            f"StoreView({str(self._root)!r}, chunks={len(self._files)}, "
            f"resolution={self._cs.resolution!r}, chunk_size={self._cs.chunk_size!r}, "
            f"cached={len(self._cache)}/{self._limit})"
        )
