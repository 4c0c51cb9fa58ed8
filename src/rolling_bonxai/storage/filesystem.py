"""``FileChunkStore``: one directory per chunk, crash-safe writes (SPEC A9, C §8.1).

Layout (the C++ backend's, so both can read each other's maps)::

    <root>/<x>_<y>_<z>/<x>_<y>_<z>.chunk       chunk bytes (Bonxai format, opaque here)
    <root>/<x>_<y>_<z>/<x>_<y>_<z>.timestamp   YAML stamp + our integrity keys
    <root>/_quarantine/<x>_<y>_<z>.<reason>.<now_ns>.chunk / .timestamp

Write protocol (a SIGKILL at any instant leaves each file old or new, the pair consistent):

1. write the new ``.timestamp`` holding ``bytes``/``crc32`` of the new chunk and
   ``prev_bytes``/``prev_crc32`` of the chunk currently on disk;
2. write the ``.chunk``.

Each file write goes to a temporary file in the same directory, is flushed and fsynced,
``os.replace``-d over the target, and the directory is fsynced. On read a chunk is valid if
its (size, crc32) equals either pair of its stamp.

One owner per root: a writable store holds an OS lock on ``<root>/.rolling_bonxai.lock``
(:mod:`~rolling_bonxai.storage.lock`) from construction to :meth:`FileChunkStore.close`; a
second writable store on the same root, in this process or another, gets a
:class:`~rolling_bonxai.errors.StoreLockedError`. ``read_only=True`` takes no lock and never
writes, quarantines or removes anything (inspect, export, viewers). Within the owner,
operations on one key are serialized and different keys proceed in parallel.

The store describes itself with ``<root>/rolling_bonxai_store.yaml``
(:mod:`~rolling_bonxai.storage.manifest`): resolution, chunk size, cell format. Opened with a
``resolution`` and ``chunk_size``, the store checks them against the manifest and refuses a
mismatch (:class:`~rolling_bonxai.errors.StoreMismatchError`); a folder without a manifest
is adopted (see :meth:`FileChunkStore.__init__`).
"""

from __future__ import annotations

import errno
import logging
import re
import secrets
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from types import TracebackType
from typing import Final

import numpy as np

from rolling_bonxai._atomic import fsync_directory, write_atomic
from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.errors import ChunkFormatError, ConfigError, StorageError, StoreMismatchError
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.storage.lock import StoreLock
from rolling_bonxai.storage.manifest import (
    MANIFEST_NAME,
    MAX_MANIFEST_BYTES,
    StoreManifest,
    header_resolution_matches,
)
from rolling_bonxai.storage.timestamp_file import (
    ChunkIntegrity,
    TimestampRecord,
    format_timestamp,
    read_timestamp_file,
)

__all__ = ["QUARANTINE_DIR", "FileChunkStore"]

log = logging.getLogger(__name__)

QUARANTINE_DIR: Final = "_quarantine"
"""Sub-directory of the root where corrupt or stale chunks are moved aside."""
_TMP_SUFFIX: Final = ".rbtmp"
_KEY_RE: Final = re.compile(r"^(-?(?:0|[1-9][0-9]*))_(-?(?:0|[1-9][0-9]*))_(-?(?:0|[1-9][0-9]*))$")
_REASON_RE: Final = re.compile(r"[^A-Za-z0-9_-]+")
_ADOPTION_SAMPLES: Final = 8  # chunk files read to check a folder without a manifest

Key = tuple[int, int, int]


@dataclass(slots=True)
class _Entry:
    """What the index knows about one chunk on disk."""

    record: TimestampRecord | None
    disk: tuple[int, int] | None = None  # (size, crc32) of the .chunk, once known


def _reason(err: OSError) -> str:
    """Human meaning of an OSError's errno."""
    if err.errno in (errno.ENOSPC, errno.EDQUOT):
        return "disk full"
    if err.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return "read-only or not permitted"
    return err.strerror or type(err).__name__


def _storage_error(action: str, path: Path, err: OSError) -> StorageError:
    return StorageError(
        f"cannot {action} {path}: {_reason(err)} ({err.strerror or err}); check free space and "
        "permissions of the folder set by rolling.storage.full_save_folder_path"
    )


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` crash-safely (:func:`write_atomic`, our temporary suffix).

    Raises:
        OSError: On failure; the temporary file is removed and ``path`` is untouched.
    """
    write_atomic(path, data, temp_suffix=_TMP_SUFFIX)


def _writer_name() -> str:
    try:
        version = metadata.version("rolling-bonxai")
    except metadata.PackageNotFoundError:
        version = "(development)"
    return f"rolling-bonxai {version}"


class FileChunkStore:
    """Synchronous, thread-safe chunk store on a local filesystem.

    Args:
        root: Base folder (``rolling.storage.full_save_folder_path``); created if missing
            (unless ``read_only``).
        resolution: Voxel edge in metres the store must hold; with ``chunk_size``, checked
            against the manifest (or recorded in a new one). ``None`` (both): the geometry is
            not checked and no manifest is written (the store treats chunks as opaque bytes).
        chunk_size: Chunk edge in metres (a whole number of voxels); given with
            ``resolution``.
        read_only: Take no lock and never write: no folder creation, no manifest, no
            temporary-file clean-up, no access stamps, no quarantine (``write``, ``touch`` and
            ``quarantine`` raise :class:`StorageError`). For inspect, export and viewers,
            which may run while a mapper owns the store.
        clock_ns: Wall clock for the manifest's ``created_ns``, ns since the Unix epoch.

    Opening a folder that has chunk files but no manifest (written by C++ or by an older
    rolling-bonxai) *adopts* it: up to 8 chunk files are read; a header with another
    resolution, or cells outside their chunk for ``chunk_size``, is a mismatch; otherwise
    the manifest is written from ``resolution`` and ``chunk_size`` (the chunk size cannot be
    read from chunk files, so the one asked for is recorded, and this is logged).

    Raises:
        ConfigError: If ``root`` is empty, or the geometry is not a whole number of voxels.
        ValueError: If only one of ``resolution`` and ``chunk_size`` is given.
        StoreLockedError: If another writable store (this or another process) holds the
            root; names the holder's pid, host and start time.
        StoreMismatchError: If the manifest or the chunk files disagree with ``resolution``
            or ``chunk_size``; names both values.
        StorageError: If the folder cannot be created, locked or written, or the manifest is
            unreadable (names path and reason).
    """

    def __init__(
        self,
        root: Path | str,
        *,
        resolution: float | None = None,
        chunk_size: float | None = None,
        read_only: bool = False,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if isinstance(root, str) and not root.strip():
            raise ConfigError(
                "storage folder is empty: set rolling.storage.full_save_folder_path to a "
                "writable directory"
            )
        if (resolution is None) != (chunk_size is None):
            raise ValueError(
                "FileChunkStore needs both resolution and chunk_size (or neither), got "
                f"resolution={resolution!r}, chunk_size={chunk_size!r}"
            )
        self._root = Path(root)
        self._coords = (
            ChunkCoordinateSystem(resolution, chunk_size)
            if resolution is not None and chunk_size is not None
            else None
        )
        self._read_only = bool(read_only)
        self._clock_ns = clock_ns
        self._lock = threading.Lock()
        self._key_locks: dict[Key, threading.Lock] = {}
        self._index: dict[Key, _Entry] = {}
        self._bytes_written = 0
        self._bytes_read = 0
        self._quarantined = 0
        self._owner: StoreLock | None = None
        self._closed = False
        self._manifest: StoreManifest | None = None
        if self._read_only:
            if not self._root.is_dir():
                raise StorageError(
                    f"{self._root} is not a folder: pass the folder of an existing chunk store "
                    "(rolling.storage.full_save_folder_path)"
                )
            self._scan()
            self._manifest = self._open_manifest()
            return
        try:
            self._root.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise _storage_error("create the storage folder", self._root, err) from err
        # The lock comes before anything that writes or removes files in the root.
        self._owner = StoreLock(self._root)
        try:
            probe = self._root / f".write_test.{secrets.token_hex(6)}{_TMP_SUFFIX}"
            try:
                probe.write_bytes(b"")
                probe.unlink()
            except OSError as err:
                with suppress(OSError):
                    probe.unlink()
                raise _storage_error("write into the storage folder", self._root, err) from err
            self._scan()
            self._manifest = self._open_manifest()
        except BaseException:
            self._owner.release()
            self._owner = None
            raise

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Release the store's lock (idempotent); writes are refused afterwards.

        Reads still work. Call it when the map is closed (``RollingOccupancyMap.close`` does).
        """
        self._closed = True
        if self._owner is not None:
            self._owner.release()
            self._owner = None

    def __enter__(self) -> FileChunkStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def read_only(self) -> bool:
        """Whether the store was opened read-only (no lock, never writes)."""
        return self._read_only

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    @property
    def manifest(self) -> StoreManifest | None:
        """The store's geometry, from its manifest or recorded at open.

        Read-only, a folder without a manifest gets one inferred in memory (never written);
        ``None`` for a store without a manifest opened without a geometry.
        """
        return self._manifest

    def _check_writable(self, action: str) -> None:
        if self._read_only:
            raise StorageError(
                f"cannot {action} in {self._root}: the store was opened read-only "
                "(FileChunkStore(root, read_only=True))"
            )
        if self._closed:
            raise StorageError(f"cannot {action} in {self._root}: the store is closed")

    # ------------------------------------------------------------------ manifest

    def _open_manifest(self) -> StoreManifest | None:
        """Read and check the manifest, or adopt the folder and write one (see the class)."""
        path = self._root / MANIFEST_NAME
        try:
            with path.open("rb") as stream:
                text: bytes | None = stream.read(MAX_MANIFEST_BYTES + 1)
        except FileNotFoundError:
            text = None
        except OSError as err:
            raise _storage_error("read the store manifest", path, err) from err
        coords = self._coords
        if text is not None:
            manifest = StoreManifest.from_text(text, source=str(path))
            if coords is not None:
                manifest.check(coords.resolution, coords.chunk_size, store=str(self._root))
            return manifest
        if coords is None:
            log.debug("%s has no manifest and no geometry was given: not checked", self._root)
            return None
        self._check_chunks_fit(coords)
        manifest = StoreManifest.for_geometry(
            coords.resolution,
            coords.chunk_size,
            created_ns=self._clock_ns(),
            created_by=_writer_name(),
        )
        if self._read_only:
            return manifest
        try:
            _atomic_write(path, manifest.to_text().encode("utf-8"))
        except OSError as err:
            raise _storage_error("write the store manifest", path, err) from err
        if self._index:
            log.warning(
                "adopted %s (%d chunks, no %s): resolution checked against the chunk headers; "
                "the chunk size (%g m) cannot be read from chunk files and was recorded as "
                "given",
                self._root,
                len(self._index),
                MANIFEST_NAME,
                coords.chunk_size,
            )
        else:
            log.info("new chunk store %s: wrote %s", self._root, MANIFEST_NAME)
        return manifest

    def _check_chunks_fit(self, coords: ChunkCoordinateSystem) -> None:
        """Refuse a folder whose chunk files were made with another geometry.

        Reads up to ``_ADOPTION_SAMPLES`` chunk files; unreadable ones are skipped (their
        own load will report them).

        Raises:
            StoreMismatchError: If a header has another resolution, or a chunk holds cells
                outside its own voxel range for ``coords`` (another chunk size).
        """
        for key in sorted(self._index)[:_ADOPTION_SAMPLES]:
            chunk = self.chunk_path(key)
            try:
                cells = decode_cells(chunk.read_bytes(), source=str(chunk))
            except (OSError, ChunkFormatError) as err:
                log.debug("adoption check skips %s: %s", chunk, err)
                continue
            advice = (
                "choose a new folder for rolling.storage.full_save_folder_path, or set the "
                "parameters to the store's values"
            )
            if not header_resolution_matches(cells.resolution, coords.resolution):
                raise StoreMismatchError(
                    f"chunk store {self._root} holds chunks of resolution {cells.resolution!r} m "
                    f"(e.g. {chunk}), but this map asks for occupancy.resolution "
                    f"{coords.resolution!r} m: {advice}"
                )
            if cells.voxels.shape[0] == 0:
                continue
            owners = coords.chunk_from_voxel(cells.voxels)
            if not bool(np.all(owners == np.asarray(key, dtype=owners.dtype))):
                raise StoreMismatchError(
                    f"chunk store {self._root} was made with another chunk size: {chunk} holds "
                    f"cells outside chunk {self.key_name(key)} for "
                    f"rolling.coordinate_system.chunk_size {coords.chunk_size!r} m "
                    f"({coords.voxels_per_chunk} voxels): {advice}"
                )

    # ------------------------------------------------------------------ paths and index

    @property
    def root(self) -> Path:
        """The base folder."""
        return self._root

    @property
    def location(self) -> str:
        """The base folder, as text (the :class:`~rolling_bonxai.storage.base.ChunkStore` API)."""
        return str(self._root)

    def adopt(self, key: Key) -> bool:
        """Always True: with one owner every read is current (nothing to remember)."""
        del key
        return True

    def changed_elsewhere(self) -> frozenset[Key]:
        """Always empty: a folder has one owner (the store lock), nobody else writes it."""
        return frozenset()

    def describe_key(self, key: Key) -> str:
        """The chunk's file path, for messages."""
        return str(self.chunk_path(key))

    @staticmethod
    def key_name(key: Key) -> str:
        """``"<x>_<y>_<z>"`` in plain decimal, e.g. ``"-3_7_-2"``."""
        x, y, z = key
        return f"{int(x)}_{int(y)}_{int(z)}"

    def chunk_path(self, key: Key) -> Path:
        """``<root>/<x>_<y>_<z>/<x>_<y>_<z>.chunk``."""
        name = self.key_name(key)
        return self._root / name / f"{name}.chunk"

    def timestamp_path(self, key: Key) -> Path:
        """``<root>/<x>_<y>_<z>/<x>_<y>_<z>.timestamp``."""
        name = self.key_name(key)
        return self._root / name / f"{name}.timestamp"

    def keys(self) -> frozenset[Key]:
        """Keys of every chunk on disk (from the index; no filesystem access)."""
        with self._lock:
            return frozenset(self._index)

    def contains(self, key: Key) -> bool:
        """Whether a ``.chunk`` exists for ``key`` (from the index; no filesystem access)."""
        with self._lock:
            return key in self._index

    def contains_many(self, keys: Iterable[Key]) -> list[bool]:
        """``contains`` of each key, in order, under one lock."""
        with self._lock:
            index = self._index
            return [key in index for key in keys]

    def timestamp(self, key: Key) -> ChunkTimestamp | None:
        """The chunk's stamp from the index; ``None`` if absent or its stamp was unreadable."""
        with self._lock:
            entry = self._index.get(key)
        return None if entry is None or entry.record is None else entry.record.stamp

    @property
    def bytes_written(self) -> int:
        """Chunk bytes written by this store since construction."""
        return self._bytes_written

    @property
    def bytes_read(self) -> int:
        """Chunk bytes read by this store since construction."""
        return self._bytes_read

    @property
    def quarantined_count(self) -> int:
        """Chunks moved aside by :meth:`quarantine` since construction."""
        return self._quarantined

    def _scan(self) -> None:
        """Build the index from the root, removing temporary files left by a crash."""
        try:
            children = sorted(self._root.iterdir())
        except OSError as err:
            raise _storage_error("list the storage folder", self._root, err) from err
        for child in children:
            if child.name.endswith(_TMP_SUFFIX) and child.is_file():
                if not self._read_only:
                    self._remove_leftover(child)
                continue
            if not child.is_dir() or child.name == QUARANTINE_DIR:
                continue
            match = _KEY_RE.match(child.name)
            if match is None:
                log.warning("ignoring %s: directory name is not <x>_<y>_<z>", child)
                continue
            key = (int(match[1]), int(match[2]), int(match[3]))
            if not self._read_only:
                try:
                    for leftover in child.glob(f"*{_TMP_SUFFIX}"):
                        self._remove_leftover(leftover)
                except OSError as err:
                    log.warning("cannot list %s: %s", child, err)
            if self.chunk_path(key).is_file():
                self._index[key] = _Entry(record=self._load_record(key))
        log.debug("indexed %d chunks in %s", len(self._index), self._root)

    @staticmethod
    def _remove_leftover(path: Path) -> None:
        try:
            path.unlink()
            log.info("removed temporary file left by an interrupted write: %s", path)
        except OSError as err:
            log.warning("cannot remove leftover temporary file %s: %s", path, err)

    def _load_record(self, key: Key) -> TimestampRecord | None:
        path = self.timestamp_path(key)
        try:
            return read_timestamp_file(path)
        except FileNotFoundError:
            return None
        except (ChunkFormatError, OSError) as err:
            log.warning("unreadable timestamp %s (treated as missing): %s", path, err)
            return None

    @contextmanager
    def _locked(self, key: Key) -> Iterator[None]:
        with self._lock:
            lock = self._key_locks.setdefault(key, threading.Lock())
        with lock:
            yield

    # ------------------------------------------------------------------ operations

    def write(self, key: Key, data: bytes, now_ns: int) -> ChunkTimestamp:
        """Store a chunk atomically (stamp first, then chunk; see the module docstring).

        Args:
            key: Chunk coordinate (x, y, z).
            data: The chunk's bytes.
            now_ns: Wall-clock time, ns since the Unix epoch; becomes ``modified``.

        Returns:
            The stamp now on disk (``creation``, ``accessed`` and ``count`` kept from the old
            stamp; a new chunk gets ``creation = accessed = now`` and ``count = 0``).

        Raises:
            StorageError: If a file cannot be written ("disk full", "read-only or not
                permitted", ...); the previous chunk stays readable.
        """
        self._check_writable("write a chunk")
        payload = bytes(data)
        with self._locked(key):
            chunk = self.chunk_path(key)
            stamp_path = self.timestamp_path(key)
            with self._lock:
                entry = self._index.get(key)
            old_record = entry.record if entry is not None else None
            prev = entry.disk if entry is not None and entry.disk is not None else None
            if prev is None:
                prev = self._disk_pair(chunk)
            if old_record is not None and entry is not None:
                old = old_record.stamp
                stamp = ChunkTimestamp(old.creation_ns, now_ns, old.accessed_ns, old.count)
            else:
                stamp = ChunkTimestamp(now_ns, now_ns, now_ns, 0)
            pair = (len(payload), zlib.crc32(payload))
            integrity = ChunkIntegrity(
                pair[0],
                pair[1],
                None if prev is None else prev[0],
                None if prev is None else prev[1],
            )
            record = TimestampRecord(stamp, integrity)
            try:
                new_dir = not chunk.parent.is_dir()
                chunk.parent.mkdir(exist_ok=True)
                if new_dir:
                    fsync_directory(self._root)
            except OSError as err:
                raise _storage_error("create the chunk folder", chunk.parent, err) from err
            old_stamp_text = self._read_small(stamp_path)
            try:
                _atomic_write(stamp_path, format_timestamp(stamp, integrity))
            except OSError as err:
                raise _storage_error("write timestamp", stamp_path, err) from err
            try:
                _atomic_write(chunk, payload)
            except OSError as err:
                self._restore_stamp(key, stamp_path, old_stamp_text, entry, record)
                raise _storage_error("write chunk", chunk, err) from err
            with self._lock:
                self._index[key] = _Entry(record=record, disk=pair)
                self._bytes_written += len(payload)
        return stamp

    def _restore_stamp(
        self,
        key: Key,
        stamp_path: Path,
        old_text: bytes | None,
        entry: _Entry | None,
        new_record: TimestampRecord,
    ) -> None:
        """After a failed chunk write, put the old stamp back (best effort)."""
        try:
            if old_text is None:
                stamp_path.unlink(missing_ok=True)
            else:
                _atomic_write(stamp_path, old_text)
            return
        except OSError as err:
            log.warning("cannot restore %s after a failed write: %s", stamp_path, err)
        # The new stamp stayed; its prev pair still validates the old chunk.
        if entry is not None:
            with self._lock:
                self._index[key] = _Entry(record=new_record, disk=entry.disk)

    @staticmethod
    def _read_small(path: Path) -> bytes | None:
        try:
            return path.read_bytes()
        except OSError:
            return None

    def _disk_pair(self, chunk: Path) -> tuple[int, int] | None:
        """(size, crc32) of the chunk file on disk, or ``None`` if it cannot be read."""
        try:
            data = chunk.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as err:
            log.warning("cannot read %s to record its checksum: %s", chunk, err)
            return None
        return len(data), zlib.crc32(data)

    def read(self, key: Key, now_ns: int) -> bytes:
        """Read a chunk, verify it against its stamp, then record the access.

        A read-only store records no access and, on a checksum mismatch, reads the stamp
        again once (the owner may have rewritten the chunk since the view was opened).

        Args:
            key: Chunk coordinate (x, y, z).
            now_ns: Wall-clock time, ns since the Unix epoch; becomes ``accessed``.

        Returns:
            The chunk's bytes.

        Raises:
            KeyError: If no ``.chunk`` exists for ``key``.
            ChunkFormatError: If the stamp has integrity keys and the chunk matches neither
                the new nor the previous (size, crc32).
            StorageError: If the file cannot be read.
        """
        with self._locked(key):
            chunk = self.chunk_path(key)
            try:
                data = chunk.read_bytes()
            except FileNotFoundError:
                with self._lock:
                    self._index.pop(key, None)
                raise KeyError(key) from None
            except OSError as err:
                raise _storage_error("read chunk", chunk, err) from err
            with self._lock:
                entry = self._index.get(key)
            if entry is None:
                entry = _Entry(record=self._load_record(key))
            pair = (len(data), zlib.crc32(data))
            integrity = entry.record.integrity if entry.record is not None else None
            if self._read_only and integrity is not None and not integrity.matches(*pair):
                # The owner may have rewritten the chunk since this view was opened.
                entry = _Entry(record=self._load_record(key))
                integrity = entry.record.integrity if entry.record is not None else None
            if integrity is not None and not integrity.matches(*pair):
                expected = f"crc32 {integrity.crc32:#010x} ({integrity.size_bytes} bytes)"
                if integrity.prev_crc32 is not None:
                    expected += (
                        f" or previous crc32 {integrity.prev_crc32:#010x} "
                        f"({integrity.prev_size_bytes} bytes)"
                    )
                raise ChunkFormatError(
                    f"{chunk}: checksum mismatch: expected {expected}, got crc32 "
                    f"{pair[1]:#010x} ({pair[0]} bytes)"
                )
            entry.disk = pair
            with self._lock:
                self._index[key] = entry
                self._bytes_read += len(data)
            if not self._read_only and not self._closed:
                self._touch_locked(key, now_ns, entry)
        return data

    def touch(self, key: Key, now_ns: int) -> ChunkTimestamp | None:
        """Record an access: ``accessed = now_ns``, ``count += 1`` (atomic stamp rewrite).

        A missing or unreadable stamp is replaced by a fresh one with ``count = 1`` (as C++).
        Failures are logged, not raised.

        Args:
            key: Chunk coordinate (x, y, z).
            now_ns: Wall-clock time, ns since the Unix epoch.

        Returns:
            The new stamp, or ``None`` if the key is unknown, the write failed, or the store
            is read-only or closed.
        """
        if self._read_only or self._closed:
            return None
        with self._locked(key):
            with self._lock:
                entry = self._index.get(key)
            if entry is None:
                return None
            return self._touch_locked(key, now_ns, entry)

    def _touch_locked(self, key: Key, now_ns: int, entry: _Entry) -> ChunkTimestamp | None:
        if entry.record is not None:
            old = entry.record.stamp
            stamp = ChunkTimestamp(old.creation_ns, old.modified_ns, now_ns, old.count + 1)
            integrity = entry.record.integrity
        else:
            stamp = ChunkTimestamp(now_ns, now_ns, now_ns, 1)
            integrity = None
        if entry.disk is not None:
            integrity = ChunkIntegrity(entry.disk[0], entry.disk[1])
        path = self.timestamp_path(key)
        try:
            _atomic_write(path, format_timestamp(stamp, integrity))
        except OSError as err:
            log.warning("cannot record access to %s: %s (%s)", path, _reason(err), err)
            return None
        with self._lock:
            self._index[key] = _Entry(record=TimestampRecord(stamp, integrity), disk=entry.disk)
        return stamp

    def quarantine(self, key: Key, reason: str, now_ns: int) -> Path:
        """Move a chunk and its stamp into ``<root>/_quarantine`` and forget the key.

        The files are renamed, never rewritten or deleted. Used for corrupt chunks and for
        stale chunks of the temporal policy.

        Args:
            key: Chunk coordinate (x, y, z).
            reason: Short label put in the file name (sanitized to ``[A-Za-z0-9_-]``).
            now_ns: Wall-clock time, ns since the Unix epoch, put in the file name.

        Returns:
            Path of the moved ``.chunk`` (or of the moved ``.timestamp`` if only it existed).

        Raises:
            KeyError: If neither file exists.
            StorageError: If the files cannot be moved.
        """
        self._check_writable("quarantine a chunk")
        label = _REASON_RE.sub("_", reason).strip("_") or "unspecified"
        with self._locked(key):
            chunk, stamp_path = self.chunk_path(key), self.timestamp_path(key)
            candidates = ((chunk, ".chunk"), (stamp_path, ".timestamp"))
            sources = [(src, ext) for src, ext in candidates if src.is_file()]
            if not sources:
                with self._lock:
                    self._index.pop(key, None)
                raise KeyError(key)
            qdir = self._root / QUARANTINE_DIR
            base = f"{self.key_name(key)}.{label}.{int(now_ns)}"
            try:
                qdir.mkdir(exist_ok=True)
                suffix_n = 0
                while (qdir / f"{base}.chunk").exists() or (qdir / f"{base}.timestamp").exists():
                    suffix_n += 1
                    base = f"{self.key_name(key)}.{label}.{int(now_ns)}-{suffix_n}"
                # The chunk goes first: a crash in between leaves an orphan stamp, which the
                # index ignores, never an unguarded chunk.
                for src, ext in sources:
                    src.replace(qdir / f"{base}{ext}")
                fsync_directory(qdir)
                fsync_directory(chunk.parent)
            except OSError as err:
                raise _storage_error("quarantine", chunk, err) from err
            moved = qdir / f"{base}{sources[0][1]}"
            with self._lock:
                self._index.pop(key, None)
                self._quarantined += 1
            with suppress(OSError):
                chunk.parent.rmdir()
        log.warning("quarantined chunk %s (%s) to %s", self.key_name(key), reason, moved)
        return moved
