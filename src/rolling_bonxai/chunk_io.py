"""``ChunkIO``: asynchronous chunk loads and saves on thread pools (SPEC A10, C §8.3).

The only module with threads. The rolling map (the single writer of the in-memory grid)
calls every public method from its mapping thread; workers only turn bytes into cells and
back, and their results are merged at one point, :meth:`ChunkIO.poll`.

Loads run on ``num_load_threads`` workers, highest priority first (equal priorities in
request order). The executor is FIFO, so every request submits one generic job that pops
the best entry of our own heap when it runs; cancelled or re-prioritised entries are skipped.

Saves run on ``num_save_threads`` single-thread executors ("shards"); a key always goes to
the same shard (a stable hash of the key). Each key has an ordered list of operations (saves
and set-asides); a job claims the key (``_KeyOps.owner``, under the lock), runs the list
from its head until it is empty and releases the claim in the same locked block that finds
it empty, so no queued operation is ever stranded. A job that finds the key claimed returns
at once: the claimant drains the list. All disk operations of one key therefore run in
submission order and never two at once, whichever thread runs them. Consecutive saves of
one key collapse into one write of the newest snapshot, so an older snapshot can never
overwrite a newer one; a save queued behind another that is still waiting replaces it at
once, so a key holds at most the snapshot being written plus the newest one.

Priorities: loaders run at nice 5 (a load is on the mapping's critical path), the shard
savers at nice 19, so they never compete with the mapping thread for a core. When mapping
keeps every core busy they barely run, so the backlog is bounded: once the bytes of the
snapshots waiting for the disk exceed ``max_save_backlog_bytes``, one "urgent" saver at
nice 5 (started on first need) also drains keys, oldest queued job first, until the backlog
is back under the bound. Memory is then bounded by the bound plus what is being written,
and the mapping thread never waits, while the disk keeps up. When it does not (one write at
a time, each waiting for its fsyncs, against evictions flat out), :meth:`ChunkIO.submit_save`
waits past a hard limit, ``save_backlog_limit_bytes``, until writes made room; failed saves
do not count there, and a disk on which no save finishes for ``save_stall_timeout_s`` is not
waited for. Niceness is best effort (Linux per-thread nice; an
unprivileged thread cannot lower it again, hence two threads rather than one that switches).

A snapshot stays in memory until it is on disk, which gives the two properties the original
lacked (SPEC D1, D2):

* a load of a key with a save queued, running or failed is served from that snapshot at
  once (never from a half-written or stale file);
* a save that fails (disk full, read-only disk, any exception) keeps its snapshot, is
  reported by :meth:`~ChunkIO.poll` as a :class:`SaveFailure`, can be re-queued with
  :meth:`~ChunkIO.retry_failed_saves`, and makes :meth:`~ChunkIO.close` raise
  :class:`UnsavedChunksError` naming the key.

Decisions:

* A load of a key with no file returns ``cells=None`` and ``error=None`` (source
  ``"disk"``): "never saved", the map creates an empty chunk. It counts as completed.
* A load whose last queued operation is a set-aside returns ``cells=None`` from memory:
  the file is on its way to the quarantine, the key is no longer on disk.
* Checksum, format and resolution errors move the file to ``<root>/_quarantine`` (reason
  ``corrupt`` or ``wrong_resolution``); read errors (``StorageError``/``OSError``) do not.
* Cells are validated when a :class:`ChunkCells` is built and copied into read-only arrays,
  so a snapshot cannot change after ``submit_save``; voxel order is not preserved by a disk
  round trip (files store cells sorted by block).
* ``loads_completed`` counts every load that finished without an error (including those
  served from memory, also counted in ``loads_from_memory``); ``saves_completed`` counts
  save requests whose data is on disk (a snapshot superseded by a newer one of the same key
  counts when the newer one is written); ``saves_failed`` counts failed write attempts.
* The backlog counts each queued save at its snapshot's ``nbytes`` when queued (block copies,
  for an eviction, which the saver encodes straight to the file) until it is written; failed
  saves held for a retry count too (they hold memory), but only keys with a job to run are
  drained.
"""

from __future__ import annotations

import contextlib
import functools
import heapq
import itertools
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rolling_bonxai._interrupts import deferred_sigint
from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem, as_chunk_key
from rolling_bonxai.errors import ChunkFormatError, StorageError, UnsavedChunksError
from rolling_bonxai.grid import _kernels
from rolling_bonxai.grid.bonxai_format import decode_cells, encode_blocks, encode_cells
from rolling_bonxai.grid.voxel_grid import BoxBlocks
from rolling_bonxai.storage.base import ChunkStore
from rolling_bonxai.types import ChunkKey

__all__ = [
    "ChunkCells",
    "ChunkIO",
    "IOStats",
    "LoadResult",
    "SaveFailure",
    "UnsavedChunksError",
]

log = logging.getLogger(__name__)

_RESOLUTION_TOLERANCE = 5e-7 * (1.0 + 1e-9)  # six decimals in the header (%lf), float slack
_INT32_MIN = -(2**31)
_INT32_MAX = 2**31 - 1
_MAX_LISTED_KEYS = 20
CLOSE_STALL_TIMEOUT_S = 30.0
MAX_RETRY_PAUSE_S = 30.0
""":meth:`ChunkIO.poll`'s automatic retries of failed saves wait at most this long."""
""":meth:`ChunkIO.close` gives up when no I/O job finished for this long (a hung disk)."""


# ---------------------------------------------------------------------------------------------
# Value types
# ---------------------------------------------------------------------------------------------


_WORKER_NICENESS = 5  # loaders and the urgent saver: on the mapping's critical path
_SAVER_NICENESS = 19  # shard savers: only idle CPU (the urgent saver bounds their backlog)
DEFAULT_MAX_SAVE_BACKLOG_BYTES = 64 * 2**20
"""Default bound of the snapshots waiting for the disk before the urgent saver helps."""
DEFAULT_SAVE_BACKLOG_LIMIT_BYTES = 256 * 2**20
"""Default hard bound of the snapshots waiting for the disk: past it, saves wait for room."""
SAVE_STALL_TIMEOUT_S = 5.0
""":meth:`ChunkIO.submit_save` stops waiting for room when no save finished for this long."""
URGENT_SAVER_NAME = "rolling-bonxai-save-urgent"


def _yield_to_mapping_thread(niceness: int = _WORKER_NICENESS) -> None:
    """Lower this worker thread's CPU priority to ``niceness`` (Linux: per-thread nice).

    Best effort: on a 2-core robot computer the mapping thread should win the CPU; disk work
    may wait. Elsewhere, or when not permitted, the thread keeps its priority.
    """
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
    except (AttributeError, OSError):  # not Linux, or not permitted: keep the default
        log.debug("could not lower the priority of an I/O worker thread to nice %d", niceness)


def _check_box_inside(
    key: ChunkKey,
    box: tuple[NDArray[np.int64], NDArray[np.int64]],
    lo: NDArray[np.int64],
    hi: NDArray[np.int64],
) -> None:
    """Refuse block copies taken from a box that reaches outside the chunk ``key``."""
    if not (np.all(box[0] >= lo) and np.all(box[1] <= hi)):
        raise ValueError(
            f"cells copied from the voxel box {tuple(int(v) for v in box[0])}.."
            f"{tuple(int(v) for v in box[1])} reach outside chunk {key} (voxel bounds "
            f"{tuple(int(v) for v in lo)}..{tuple(int(v) for v in hi)})"
        )


def _frozen_int32(name: str, values: ArrayLike, ndim: int) -> NDArray[np.int32]:
    arr = np.asarray(values)
    if arr.size == 0:
        arr = arr.astype(np.int32)
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must be an integer array, got dtype {arr.dtype}")
    if arr.ndim != ndim or (ndim == 2 and arr.shape[1] != 3):
        shape = "(K, 3)" if ndim == 2 else "(K,)"
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if arr.size and arr.dtype != np.int32:
        lo, hi = int(arr.min()), int(arr.max())
        if lo < _INT32_MIN or hi > _INT32_MAX:
            raise ValueError(f"{name} must fit int32, got values in [{lo}, {hi}]")
    owned = arr.dtype == np.int32 and arr.flags.c_contiguous and arr.flags.owndata
    # A fresh array the caller hands over is frozen in place; anything else is copied.
    out = arr if owned else np.array(arr, dtype=np.int32, order="C", copy=True)
    out.flags.writeable = False
    return out


class ChunkCells:
    """The cells of one chunk, as saved to or loaded from disk.

    Both arrays are read-only: the constructor copies its inputs, except a C-contiguous int32
    array that owns its memory, which it freezes in place (no copy on the eviction path; the
    caller must not write through views it made earlier). A snapshot handed to
    :meth:`ChunkIO.submit_save` therefore cannot change afterwards.

    :meth:`from_blocks` builds one from block copies instead (what an eviction hands over):
    the cells are then worked out on first use, on whichever thread needs them first (the
    saver, usually), once, and then replace the copies. :meth:`blocks` goes the other way
    (a loader prepares the block rows a load is merged with) and keeps both.

    Attributes:
        voxels: (K, 3) int32 GLOBAL voxel indices (not chunk-relative), unique.
        logodds: (K,) int32 fixed-point log-odds (scale 1e6), aligned with ``voxels``.

    Raises:
        ValueError: On bad shapes, non-integer dtypes, values outside int32 or lengths that
            differ.
    """

    __slots__ = ("_blocks", "_box", "_count", "_keep_blocks", "_lock", "_logodds", "_voxels")

    def __init__(self, voxels: NDArray[np.int32], logodds: NDArray[np.int32]) -> None:
        vox = _frozen_int32("voxels", voxels, 2)
        lo = _frozen_int32("logodds", logodds, 1)
        if vox.shape[0] != lo.shape[0]:
            raise ValueError(
                f"voxels and logodds differ in length: {vox.shape[0]} != {lo.shape[0]}"
            )
        self._voxels: NDArray[np.int32] | None = vox
        self._logodds: NDArray[np.int32] | None = lo
        self._blocks: BoxBlocks | None = None
        self._box: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None
        self._count = int(lo.shape[0])
        self._lock = threading.Lock()
        self._keep_blocks = False

    @classmethod
    def from_blocks(
        cls, blocks: BoxBlocks, lo: NDArray[np.int64], hi: NDArray[np.int64]
    ) -> ChunkCells:
        """The cells of ``blocks``, copied from the voxel box [lo, hi) (computed lazily)."""
        cells = cls.__new__(cls)
        cells._voxels = cells._logodds = None
        cells._blocks = blocks
        cells._box = (np.asarray(lo, dtype=np.int64).copy(), np.asarray(hi, dtype=np.int64).copy())
        cells._count = blocks.cell_count
        cells._lock = threading.Lock()
        cells._keep_blocks = False
        return cells

    @classmethod
    def empty(cls) -> ChunkCells:
        """A chunk without cells."""
        return cls(np.zeros((0, 3), dtype=np.int32), np.zeros(0, dtype=np.int32))

    @property
    def voxels(self) -> NDArray[np.int32]:
        """(K, 3) int32 global voxel indices."""
        return self._materialized()[0]

    @property
    def logodds(self) -> NDArray[np.int32]:
        """(K,) int32 log-odds, aligned with ``voxels``."""
        return self._materialized()[1]

    @property
    def box(self) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
        """The voxel box the cells were copied from (``from_blocks``), else None."""
        return self._box

    def __len__(self) -> int:
        return self._count

    @property
    def nbytes(self) -> int:
        """Bytes held: the two arrays and the block rows, whichever exist."""
        voxels, logodds, blocks = self._voxels, self._logodds, self._blocks
        held = blocks.nbytes if blocks is not None else 0
        if voxels is not None and logodds is not None:
            held += int(voxels.nbytes + logodds.nbytes)
        return held

    def blocks(self) -> BoxBlocks:
        """The cells as block rows (made once, on first use, and kept from then on)."""
        blocks = self._blocks
        if blocks is not None and self._keep_blocks:
            return blocks
        with self._lock:
            self._keep_blocks = True  # a load merges them: the saver must not drop them
            if self._blocks is None:
                voxels, logodds = self._materialized_locked()
                self._blocks = BoxBlocks.from_cells(voxels, logodds)
            return self._blocks

    def encoded(self, resolution: float) -> bytes:
        """The chunk's Bonxai file (update ids 0), at ``resolution`` m.

        Encoded straight from the block rows when those are all it holds (an eviction's
        copies, in file order), else from the cells; the bytes are the same either way.
        """
        blocks = self._blocks
        if blocks is not None and self._voxels is None:
            data = encode_blocks(blocks.coords, blocks.logodds, blocks.mask, resolution)
            if data is not None:
                return data
        return encode_cells(self.voxels, self.logodds, resolution)

    def _materialized(self) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        voxels, logodds = self._voxels, self._logodds
        if voxels is not None and logodds is not None:
            return voxels, logodds
        with self._lock:  # a saver and a loader may both ask first
            return self._materialized_locked()

    def _materialized_locked(self) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        if self._voxels is None or self._logodds is None:
            assert self._blocks is not None
            vox, values = self._blocks.cells()
            vox.flags.writeable = False
            values.flags.writeable = False
            self._voxels, self._logodds = vox, values
            # The cells replace the copies: a snapshot waiting in the save queue holds one
            # form only (block rows of a sparse chunk are far larger than its cells),
            # unless a load of it asked for the rows.
            if not self._keep_blocks:
                self._blocks = None
        return self._voxels, self._logodds


def _prepare_blocks(cells: ChunkCells) -> None:
    """Make (and keep) the block rows of ``cells`` now, on the calling worker."""
    cells.blocks()


@dataclass(frozen=True, slots=True)
class LoadResult:
    """A finished load, returned once by :meth:`ChunkIO.poll`.

    Attributes:
        key: Chunk coordinate (cx, cy, cz).
        cells: The chunk's cells; ``None`` if there is no file for the key (never saved, or
            set aside) or the load failed.
        source: ``"memory"`` if served from a snapshot whose save was not yet written,
            ``"disk"`` otherwise.
        error: Why the load failed (``ChunkFormatError`` for a bad file, ``StorageError`` or
            ``OSError`` for a read failure, or any unexpected exception); ``None`` on success.
        quarantined_to: Where a bad file was moved (``<root>/_quarantine/...``), else ``None``.
        foreign_cells: Cells of the file lying outside the chunk (dropped, SPEC D5).
    """

    key: ChunkKey
    cells: ChunkCells | None
    source: Literal["disk", "memory"]
    error: Exception | None = None
    quarantined_to: Path | None = None
    foreign_cells: int = 0


@dataclass(frozen=True, slots=True)
class SaveFailure:
    """A failed save or set-aside of ``key``; the snapshot is still held in memory.

    Attributes:
        key: Chunk coordinate (cx, cy, cz).
        error: The exception (usually ``StorageError`` naming the path and "disk full" etc.).
    """

    key: ChunkKey
    error: Exception


@dataclass(frozen=True, slots=True)
class IOStats:
    """A snapshot of :class:`ChunkIO` counters (see the module docstring for their meaning).

    ``unsaved_saves`` counts keys whose last write failed (held in memory, waiting for a
    retry: the queue a database outage fills); ``retry_rounds`` counts automatic retries.
    ``load_seconds`` and ``save_seconds`` sum worker wall time (decode + read, encode +
    write), so ``bytes_read / load_seconds`` is a per-worker throughput in B/s.
    ``save_backlog_bytes`` is the memory held by snapshots waiting for the disk (queued,
    being written or failed), ``peak_save_backlog_bytes`` its highest value so far;
    ``urgent_saves`` counts the disk operations (writes and set-asides) the urgent saver ran
    because that backlog was over its bound; ``save_waits`` counts the saves that waited for
    room because it was over its hard limit (the disk slower than the evictions), and
    ``save_wait_seconds`` the time they waited.
    """

    loads_requested: int
    loads_completed: int
    loads_from_memory: int
    loads_failed: int
    loads_cancelled: int
    saves_requested: int
    saves_completed: int
    saves_failed: int
    pending_loads: int
    pending_saves: int
    bytes_read: int
    bytes_written: int
    load_seconds: float
    save_seconds: float
    quarantined: int
    unsaved_saves: int = 0
    retry_rounds: int = 0
    save_backlog_bytes: int = 0
    peak_save_backlog_bytes: int = 0
    urgent_saves: int = 0
    save_waits: int = 0
    save_wait_seconds: float = 0.0


# ---------------------------------------------------------------------------------------------
# Internal state
# ---------------------------------------------------------------------------------------------


@dataclass(slots=True)
class _SaveOp:
    cells: ChunkCells
    nbytes: int  # what this snapshot adds to the backlog (see ChunkIO._backlog_bytes)
    covers: int = 1  # save requests it stands for (older ones it replaced while queued)


@dataclass(frozen=True, slots=True)
class _AsideOp:
    reason: str


@dataclass(slots=True)
class _KeyOps:
    """Outstanding disk operations of one key, in submission order."""

    ops: deque[_SaveOp | _AsideOp] = field(default_factory=deque)
    owner: int = 0  # the claim of the job draining ``ops`` (0: none); changed under the lock
    taken: int = 0  # ops at the head the claimant is performing now (never replaced)
    jobs: int = 0  # submitted jobs for this key not yet finished (and an urgent drain)
    failed_seq: int = -1  # jobs submitted at or before this sequence number skip
    error: Exception | None = None  # why the last attempt failed; None if it did not


class ChunkIO:
    """Loads and saves chunks on two thread pools; the mapping thread polls the results.

    Args:
        store: The chunk store (thread-safe).
        coordinate_system: Gives the configured resolution and each chunk's voxel bounds.
        num_load_threads: Load workers, >= 1 (``rolling.asyncio.num_load_threads``).
        num_save_threads: Save workers, >= 1 (``rolling.asyncio.num_save_threads``).
        clock_ns: Wall clock in ns since the Unix epoch, called by the workers for the
            ``.timestamp`` fields and quarantine names.
        retry_after_s: If set, :meth:`poll` re-queues failed saves by itself: first this many
            seconds after a failure, then with the pause doubling up to
            :data:`MAX_RETRY_PAUSE_S` while they keep failing (a database that went away);
            the pause resets once nothing is left unsaved. ``None``: only
            :meth:`retry_failed_saves` retries.
        max_save_backlog_bytes: Bytes of snapshots waiting for the disk (>= 0) beyond which
            the urgent saver (nice 5) helps the savers (nice 19), oldest queued job first,
            until the backlog is back under it (``rolling.asyncio.max_save_backlog_mib``).
            0: it helps whenever anything waits.
        save_backlog_limit_bytes: Hard bound of that backlog, taken as
            ``max_save_backlog_bytes`` where lower (``rolling.asyncio.save_backlog_limit_mib``):
            :meth:`submit_save` waits for room past it (see there).
        save_stall_timeout_s: :meth:`submit_save` stops waiting for room once no save
            finished for this long (> 0), and waits again only once one has.

    Raises:
        ValueError: If a thread count is below 1, a backlog bound is not an int >= 0, or the
            stall timeout is not positive.
    """

    def __init__(
        self,
        store: ChunkStore,
        coordinate_system: ChunkCoordinateSystem,
        num_load_threads: int = 3,
        num_save_threads: int = 1,
        clock_ns: Callable[[], int] = time.time_ns,
        retry_after_s: float | None = None,
        max_save_backlog_bytes: int = DEFAULT_MAX_SAVE_BACKLOG_BYTES,
        save_backlog_limit_bytes: int = DEFAULT_SAVE_BACKLOG_LIMIT_BYTES,
        save_stall_timeout_s: float = SAVE_STALL_TIMEOUT_S,
    ) -> None:
        if retry_after_s is not None and not (0.0 < float(retry_after_s) <= MAX_RETRY_PAUSE_S):
            raise ValueError(
                f"retry_after_s must be in (0, {MAX_RETRY_PAUSE_S:g}] s or None, got "
                f"{retry_after_s!r}"
            )
        self._retry_first_s = None if retry_after_s is None else float(retry_after_s)
        self._retry_pause_s = self._retry_first_s or 0.0
        self._retry_due: float | None = None
        self._retry_rounds = 0
        for name, value in (
            ("num_load_threads", num_load_threads),
            ("num_save_threads", num_save_threads),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        bound = max_save_backlog_bytes
        limit = save_backlog_limit_bytes
        for name, value, default in (
            ("max_save_backlog_bytes", bound, DEFAULT_MAX_SAVE_BACKLOG_BYTES),
            ("save_backlog_limit_bytes", limit, DEFAULT_SAVE_BACKLOG_LIMIT_BYTES),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(
                    f"{name} must be an integer >= 0 (bytes), got {value!r}; the default is "
                    f"{default} ({default // 2**20} MiB)"
                )
        if not (isinstance(save_stall_timeout_s, int | float) and save_stall_timeout_s > 0):
            raise ValueError(
                f"save_stall_timeout_s must be a number > 0 (s), got {save_stall_timeout_s!r}"
            )
        self._store = store
        self._cs = coordinate_system
        self._resolution = float(coordinate_system.resolution)
        self._clock_ns = clock_ns
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)  # a load or save job finished
        self._closing = False
        self._closed = False
        self._seq = 0
        # loads
        self._heap: list[tuple[float, int, ChunkKey]] = []
        self._queued: dict[ChunkKey, tuple[float, int, ChunkKey]] = {}
        self._running: set[ChunkKey] = set()
        self._finished: list[LoadResult] = []
        self._finished_keys: set[ChunkKey] = set()
        # saves
        self._keys: dict[ChunkKey, _KeyOps] = {}
        self._save_jobs = 0  # queued or running save jobs (see _submit_save_job_locked)
        self._progress = 0  # jobs finished so far: close() waits while it grows
        self._failures: list[SaveFailure] = []
        self._internal_errors: list[BaseException] = []
        self._claims = itertools.count(1)  # claim tokens (_KeyOps.owner)
        # the backlog and the urgent saver
        self._max_backlog_bytes = bound
        self._backlog_bytes = 0  # sum of _SaveOp.nbytes over every op held in self._keys
        self._peak_backlog_bytes = 0
        self._limit_bytes = max(limit, bound)
        self._stall_s = float(save_stall_timeout_s)
        self._stalled_at: int | None = None  # self._progress when a wait for room gave up
        self._save_waits = 0
        self._save_wait_seconds = 0.0
        self._flushing = 0  # callers inside flushing(): their waits are expected
        self._submitted: deque[tuple[int, ChunkKey, _KeyOps]] = deque()  # jobs, oldest first
        self._urgent_wake = threading.Condition(self._lock)
        self._urgent_thread: threading.Thread | None = None  # started on first need
        self._urgent_stop = False
        self._urgent_saves = 0
        # counters
        self._loads_requested = 0
        self._loads_completed = 0
        self._loads_from_memory = 0
        self._loads_failed = 0
        self._loads_cancelled = 0
        self._saves_requested = 0
        self._saves_completed = 0
        self._saves_failed = 0
        self._load_seconds = 0.0
        self._save_seconds = 0.0
        self._load_pool = ThreadPoolExecutor(
            num_load_threads,
            "rolling-bonxai-load",
            initializer=functools.partial(_yield_to_mapping_thread, _WORKER_NICENESS),
        )
        # One thread per shard; a key's jobs queue FIFO on its shard (see the docstring).
        self._save_pools = tuple(
            ThreadPoolExecutor(
                1,
                f"rolling-bonxai-save-{i}",
                initializer=functools.partial(_yield_to_mapping_thread, _SAVER_NICENESS),
            )
            for i in range(num_save_threads)
        )

    def __enter__(self) -> ChunkIO:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ChunkIO(root={self._store.location!r}, closed={self._closed})"

    # ------------------------------------------------------------------ queries

    def on_disk(self, key: ChunkKey) -> bool:
        """Whether the key has data to load: a file, or a snapshot whose save is pending.

        False while a set-aside of the key is the last operation queued for it. O(1), no
        filesystem access.
        """
        return self.on_disk_many([key])[0]

    def on_disk_many(self, keys: Iterable[ChunkKey]) -> list[bool]:
        """``on_disk`` of each key, in order (one lock for all)."""
        checked = [as_chunk_key(key) for key in keys]
        with self._lock:  # the keys with operations queued: their last one decides
            states = self._keys
            queued = {
                key: isinstance(states[key].ops[-1], _SaveOp)
                for key in checked
                if key in states and states[key].ops
            }
        stored = self._store.contains_many(checked)
        return [queued.get(key, found) for key, found in zip(checked, stored, strict=True)]

    def snapshot(self, key: ChunkKey) -> ChunkCells | None:
        """The newest snapshot of ``key`` held in memory (save pending or failed), else None."""
        key = as_chunk_key(key)
        with self._lock:
            return self._snapshot_locked(key)

    def _snapshot_locked(self, key: ChunkKey) -> ChunkCells | None:
        state = self._keys.get(key)
        if state is None or not state.ops:
            return None
        last = state.ops[-1]
        return last.cells if isinstance(last, _SaveOp) else None

    def pending_loads(self) -> frozenset[ChunkKey]:
        """Keys whose load is queued, running, or finished but not yet returned by poll."""
        with self._lock:
            return frozenset(self._queued) | self._running | self._finished_keys

    def pending_saves(self) -> frozenset[ChunkKey]:
        """Keys with save or set-aside work queued or running (not those waiting for retry)."""
        with self._lock:
            return frozenset(k for k, s in self._keys.items() if s.ops and s.error is None)

    def unsaved_keys(self) -> frozenset[ChunkKey]:
        """Keys whose last write attempt failed; their data is held in memory only."""
        with self._lock:
            return frozenset(k for k, s in self._keys.items() if s.ops and s.error is not None)

    def stats(self) -> IOStats:
        """A snapshot of the counters."""
        with self._lock:
            pending_loads = len(self._queued) + len(self._running) + len(self._finished_keys)
            pending_saves = sum(1 for s in self._keys.values() if s.ops and s.error is None)
            return IOStats(
                loads_requested=self._loads_requested,
                loads_completed=self._loads_completed,
                loads_from_memory=self._loads_from_memory,
                loads_failed=self._loads_failed,
                loads_cancelled=self._loads_cancelled,
                saves_requested=self._saves_requested,
                saves_completed=self._saves_completed,
                saves_failed=self._saves_failed,
                pending_loads=pending_loads,
                pending_saves=pending_saves,
                bytes_read=self._store.bytes_read,
                bytes_written=self._store.bytes_written,
                load_seconds=self._load_seconds,
                save_seconds=self._save_seconds,
                quarantined=self._store.quarantined_count,
                unsaved_saves=sum(1 for s in self._keys.values() if s.ops and s.error is not None),
                retry_rounds=self._retry_rounds,
                save_backlog_bytes=self._backlog_bytes,
                peak_save_backlog_bytes=self._peak_backlog_bytes,
                urgent_saves=self._urgent_saves,
                save_waits=self._save_waits,
                save_wait_seconds=self._save_wait_seconds,
            )

    # ------------------------------------------------------------------ loads

    def _check_open(self) -> None:
        if self._closing:
            raise RuntimeError("ChunkIO is closed")

    def request_load(self, key: ChunkKey, priority: float) -> bool:
        """Queue a load; higher ``priority`` first, equal priorities in request order.

        A key whose save is pending (queued, running or failed) is served from memory: its
        result is available at the next :meth:`poll` and no disk read happens (a loader
        prepares the snapshot's block rows for the merge meanwhile).

        Args:
            key: Chunk coordinate (cx, cy, cz).
            priority: Finite number; a higher value loads earlier.

        Returns:
            True if a new load was registered; False if the key's load is already queued,
            running or waiting to be polled (a queued one takes the higher priority).

        Raises:
            ValueError: If the key is not three integers or the priority is not finite.
            RuntimeError: After :meth:`close`.
        """
        key = as_chunk_key(key)
        prio = float(priority)
        if not math.isfinite(prio):
            raise ValueError(f"priority must be finite, got {priority!r}")
        with self._lock:
            self._check_open()
            entry = self._queued.get(key)
            if entry is not None:
                if -prio < entry[0]:
                    raised = (-prio, entry[1], key)
                    self._queued[key] = raised
                    heapq.heappush(self._heap, raised)
                return False
            if key in self._running or key in self._finished_keys:
                return False
            self._loads_requested += 1
            state = self._keys.get(key)
            if state is not None and state.ops:
                snapshot = self._snapshot_locked(key)
                self._finish_load_locked(LoadResult(key, snapshot, "memory"), memory=True)
                if snapshot is None or not len(snapshot):
                    return True
                # The merge needs block rows: a loader makes them meanwhile, not the mapping
                # thread (which takes them, or waits for the rest, when it merges).
                future = self._load_pool.submit(_prepare_blocks, snapshot)
            else:
                self._seq += 1
                entry = (-prio, self._seq, key)
                self._queued[key] = entry
                heapq.heappush(self._heap, entry)
                self._compact_heap_locked()
                future = self._load_pool.submit(self._load_job)
        future.add_done_callback(self._job_done)
        return True

    def cancel_load(self, key: ChunkKey) -> bool:
        """Remove a queued (not yet running) load; True if one was removed."""
        key = as_chunk_key(key)
        with self._lock:
            if self._queued.pop(key, None) is None:
                return False
            self._loads_cancelled += 1
            self._compact_heap_locked()
            return True

    def wait_for_loads(
        self, keys: Iterable[ChunkKey] | None = None, timeout_s: float | None = None
    ) -> bool:
        """Block until the given loads (all if None) are no longer queued or running.

        For callers that need a deterministic map (tests, offline replays); the mapping loop
        itself only polls.

        Returns:
            True if they finished (results wait for :meth:`poll`), False on timeout.
        """
        wanted = None if keys is None else frozenset(as_chunk_key(k) for k in keys)

        def done() -> bool:
            if wanted is None:
                return not self._queued and not self._running
            return wanted.isdisjoint(self._queued) and wanted.isdisjoint(self._running)

        with self._changed:
            return self._changed.wait_for(done, timeout_s)

    def _compact_heap_locked(self) -> None:
        """Drop stale heap entries once they outnumber the live ones."""
        if len(self._heap) > 2 * len(self._queued) + 64:
            live = set(self._queued.values())
            self._heap = [e for e in self._heap if e in live]
            heapq.heapify(self._heap)

    def _finish_load_locked(self, result: LoadResult, *, memory: bool = False) -> None:
        self._finished.append(result)
        self._finished_keys.add(result.key)
        if result.error is None:
            self._loads_completed += 1
            if memory:
                self._loads_from_memory += 1
        else:
            self._loads_failed += 1

    def _load_job(self) -> None:
        """Pop the best queued load (if any is left) and run it."""
        with self._lock:
            key: ChunkKey | None = None
            while self._heap:
                entry = heapq.heappop(self._heap)
                if self._queued.get(entry[2]) == entry:
                    key = entry[2]
                    del self._queued[key]
                    self._running.add(key)
                    break
            if key is None:
                return
        start = time.perf_counter()
        result: LoadResult | None = None
        try:
            result = self._load_from_disk(key)
        except Exception as err:  # any failure comes back through poll()
            log.error("loading chunk %s failed unexpectedly: %r", key, err)
            result = LoadResult(key, None, "disk", err)
        finally:
            with self._changed:
                self._load_seconds += time.perf_counter() - start
                self._running.discard(key)
                self._progress += 1
                if result is not None:
                    self._finish_load_locked(result)
                self._changed.notify_all()

    def _load_from_disk(self, key: ChunkKey) -> LoadResult:
        store = self._store
        try:
            data = store.read(key, self._clock_ns())
        except KeyError:
            return LoadResult(key, None, "disk")
        except ChunkFormatError as err:
            return self._quarantine_bad(key, err, "corrupt")
        except (StorageError, OSError) as err:
            log.warning("cannot read chunk %s (file left in place): %s", key, err)
            return LoadResult(key, None, "disk", err)
        source = store.describe_key(key)
        try:
            decoded = decode_cells(data, source=source)
        except ChunkFormatError as err:
            return self._quarantine_bad(key, err, "corrupt")
        if abs(decoded.resolution - self._resolution) > _RESOLUTION_TOLERANCE:
            mismatch = ChunkFormatError(
                f"{source}: written at resolution {decoded.resolution:g}, map uses "
                f"{self._resolution:g}; set occupancy.resolution to match or use another "
                "storage folder"
            )
            return self._quarantine_bad(key, mismatch, "wrong_resolution")
        lo, hi = self._cs.chunk_voxel_bounds(key)
        vox = decoded.voxels
        inside = np.all((vox >= lo) & (vox < hi), axis=1)
        foreign = int(inside.size - np.count_nonzero(inside))
        if foreign:
            log.warning(
                "chunk %s: dropped %d of %d cells lying outside the chunk (written by a map "
                "that stored voxels in two chunks)",
                key,
                foreign,
                inside.size,
            )
            cells = ChunkCells(vox[inside], decoded.logodds[inside])
        else:
            cells = ChunkCells(vox, decoded.logodds)
        cells.blocks()  # the merge on the mapping thread then copies rows, not cells
        return LoadResult(key, cells, "disk", foreign_cells=foreign)

    def _quarantine_bad(self, key: ChunkKey, err: ChunkFormatError, reason: str) -> LoadResult:
        try:
            where: Path | str | None = self._store.quarantine(key, reason, self._clock_ns())
        except (KeyError, StorageError, OSError) as qerr:
            log.error("bad chunk %s (%s) could not be moved aside: %s", key, err, qerr)
            err.add_note(f"moving the file aside failed: {qerr}")
            where = None
        else:
            log.warning("bad chunk %s moved to %s: %s", key, where, err)
        moved = where if isinstance(where, Path) else None  # a database row has no path
        return LoadResult(key, None, "disk", err, moved)

    # ------------------------------------------------------------------ saves

    def submit_save(self, key: ChunkKey, cells: ChunkCells) -> None:
        """Queue a save of ``cells`` as the chunk ``key`` (FIFO; encoding in the worker).

        The snapshot is held in memory until it is on disk; loads of the key are served
        from it meanwhile. Once queued, it waits while the snapshots the savers still have
        to write exceed the hard limit (``save_backlog_limit_bytes``): the disk is slower
        than the evictions, and memory would grow without end. Failed saves held for a
        retry do not count (nothing drains them but a retry), and when no save finished for
        ``save_stall_timeout_s`` (a hung disk) it stops waiting, logs a warning and does
        not wait again until a save finishes.

        Args:
            key: Chunk coordinate (cx, cy, cz).
            cells: The chunk's cells; every voxel must lie inside the chunk.

        Raises:
            ValueError: If the key is not three integers or a voxel lies outside the chunk.
            RuntimeError: After :meth:`close`.
        """
        key = as_chunk_key(key)
        if not isinstance(cells, ChunkCells):
            raise ValueError(f"cells must be a ChunkCells, got {type(cells).__name__}")
        if len(cells):
            lo, hi = self._cs.chunk_voxel_bounds(key)
            if cells.box is not None:
                _check_box_inside(key, cells.box, lo, hi)
            elif _kernels.count_outside_box(cells.voxels, lo, hi):
                outside = ~np.all((cells.voxels >= lo) & (cells.voxels < hi), axis=1)
                first = tuple(int(v) for v in cells.voxels[int(np.flatnonzero(outside)[0])])
                raise ValueError(
                    f"{int(outside.sum())} voxels lie outside chunk {key} (voxel bounds "
                    f"{tuple(int(v) for v in lo)}..{tuple(int(v) for v in hi)}), e.g. {first}"
                )
        with self._lock:
            self._check_open()
            self._saves_requested += 1
            self._queue_op_locked(key, _SaveOp(cells, cells.nbytes))
            if self._backlog_bytes > self._limit_bytes:
                self._wait_for_room_locked()

    @contextlib.contextmanager
    def flushing(self) -> Iterator[None]:
        """Saves submitted in the block are a flush's (a caller that waits for every save).

        One that waits for room under the hard limit still waits, so memory stays bounded,
        but that wait is expected: it is neither warned of nor counted in ``save_waits``,
        which count the waits that slowed mapping.
        """
        with self._lock:
            self._flushing += 1
        try:
            yield
        finally:
            with self._lock:
                self._flushing -= 1

    def _draining_bytes_locked(self) -> int:
        """Backlog bytes the savers will write: all but those of keys whose save failed."""
        held = 0
        for state in self._keys.values():
            if state.error is not None:
                held += sum(op.nbytes for op in state.ops if isinstance(op, _SaveOp))
        return self._backlog_bytes - held

    def _wait_for_room_locked(self) -> None:
        """Wait until the savers' backlog is under the hard limit (see :meth:`submit_save`)."""
        if self._stalled_at == self._progress:
            return  # gave up on this disk; no save finished since
        started = last_change = time.monotonic()
        last_progress = self._progress
        waited = False
        flushing = self._flushing > 0
        while self._draining_bytes_locked() > self._limit_bytes:
            if not waited and self._save_waits == 0 and not flushing:
                log.warning(
                    "saves cannot keep up with evictions: %.0f MiB of chunks wait for the disk, "
                    "so mapping waits for them (rolling.asyncio.save_backlog_limit_mib)",
                    self._backlog_bytes / 2**20,
                )
            waited = True
            self._changed.wait(self._stall_s / 4)
            now = time.monotonic()
            if self._progress != last_progress:
                last_progress, last_change = self._progress, now
            elif now - last_change >= self._stall_s:
                self._stalled_at = self._progress
                log.warning(
                    "no chunk save finished for %g s: mapping goes on without waiting for the "
                    "disk, and the %.0f MiB of chunks waiting for it stay in memory",
                    self._stall_s,
                    self._backlog_bytes / 2**20,
                )
                break
        if waited and not flushing:
            self._save_waits += 1
            self._save_wait_seconds += time.monotonic() - started

    def set_aside(self, key: ChunkKey, reason: str) -> None:
        """Queue moving the key's files into the quarantine, ordered with its saves.

        Used for stale chunks (temporal policy): the old file is kept aside and a later save
        of the key creates a new file. A key without files is left alone.

        Raises:
            ValueError: If the key is not three integers.
            RuntimeError: After :meth:`close`.
        """
        key = as_chunk_key(key)
        with self._lock:
            self._check_open()
            self._queue_op_locked(key, _AsideOp(str(reason)))

    def retry_failed_saves(self) -> int:
        """Re-queue every key whose last write failed; returns how many were re-queued."""
        with self._lock:
            failed = [k for k, s in self._keys.items() if s.ops and s.error is not None]
            for key in failed:
                self._submit_save_job_locked(key)
        if failed:
            log.info("retrying %d failed chunk saves", len(failed))
        return len(failed)

    def _queue_op_locked(self, key: ChunkKey, op: _SaveOp | _AsideOp) -> None:
        state = self._keys.get(key)
        if state is None:
            state = self._keys[key] = _KeyOps()
        if isinstance(op, _SaveOp):
            last = state.ops[-1] if len(state.ops) > state.taken else None
            if isinstance(last, _SaveOp):  # waiting, not being written: the newer replaces it
                op.covers += last.covers
                self._backlog_bytes -= last.nbytes
                state.ops[-1] = op
            else:
                state.ops.append(op)
            self._backlog_bytes += op.nbytes
            self._peak_backlog_bytes = max(self._peak_backlog_bytes, self._backlog_bytes)
        else:
            state.ops.append(op)
        self._submit_save_job_locked(key)

    def _shard(self, key: ChunkKey) -> ThreadPoolExecutor:
        """The one save thread of ``key`` (a stable hash: the same key, the same thread)."""
        cx, cy, cz = key
        mixed = (cx * 73_856_093) ^ (cy * 19_349_663) ^ (cz * 83_492_791)
        return self._save_pools[mixed % len(self._save_pools)]

    def _submit_save_job_locked(self, key: ChunkKey) -> None:
        """Submit one job for ``key`` to its shard; the counters change only once it is queued.

        The job decrements them in its ``finally`` under the same lock, so they cannot leak.
        The job is also remembered, in submission order, for the urgent saver.
        """
        self._seq += 1
        state = self._keys[key]
        self._shard(key).submit(self._save_job, key, state, self._seq)
        state.jobs += 1
        self._save_jobs += 1
        submitted = self._submitted
        submitted.append((self._seq, key, state))
        while submitted and not self._runnable_locked(*submitted[0]):
            submitted.popleft()  # stale: drained, claimed, failed or replaced
        if self._backlog_bytes > self._max_backlog_bytes and submitted:
            self._wake_urgent_locked()

    def _runnable_locked(self, seq: int, key: ChunkKey, state: _KeyOps) -> bool:
        """Whether the job ``seq`` of ``key`` would still find work that nobody claimed."""
        return (
            state.owner == 0
            and bool(state.ops)
            and seq > state.failed_seq
            and self._keys.get(key) is state
        )

    def _claim_locked(self, state: _KeyOps) -> int:
        """Claim ``state`` for the calling job (its owner was 0); returns the claim token."""
        token = next(self._claims)
        state.owner = token
        state.error = None
        return token

    def _save_job(self, key: ChunkKey, state: _KeyOps, seq: int) -> None:
        """Drain the key's queued operations in order, unless another job has claimed them.

        Jobs submitted before the key's last failure skip: their operations were part of
        the failed attempt and wait for :meth:`retry_failed_saves` or a newer save.
        """
        token = 0
        try:
            with self._lock:
                if seq > state.failed_seq and state.owner == 0:
                    token = self._claim_locked(state)
            if token:
                self._run_key_ops(key, state, token, urgent=False)
        except BaseException as err:  # a bug: poll() raises it
            self._record_internal_error(key, err)
            if not isinstance(err, Exception):
                raise
        finally:
            self._end_job(key, state, token)

    def _record_internal_error(self, key: ChunkKey, err: BaseException) -> None:
        log.error("ChunkIO save job of chunk %s failed: %r", key, err)
        with self._lock:
            self._internal_errors.append(err)

    def _end_job(self, key: ChunkKey, state: _KeyOps, token: int) -> None:
        """A save job (or urgent drain) ended: release a claim it still holds, count it."""
        with self._changed:
            if token and state.owner == token:  # left by an exception inside the drain
                state.owner = 0
                state.taken = 0
            state.jobs -= 1
            self._save_jobs -= 1
            self._progress += 1
            if not state.ops and state.jobs <= 0 and self._keys.get(key) is state:
                del self._keys[key]
            self._changed.notify_all()

    def _run_key_ops(self, key: ChunkKey, state: _KeyOps, token: int, *, urgent: bool) -> None:
        """Perform ``state.ops`` from the head until empty or a failure, then release.

        The claim ``token`` is released in the locked block that finds the list empty (or
        records the failure), so an operation queued later gets a job that can claim it.
        """
        while True:
            with self._lock:
                if not state.ops:
                    state.owner = 0
                    return
                head = state.ops[0]
                count = 1
                if isinstance(head, _SaveOp):
                    while count < len(state.ops) and isinstance(state.ops[count], _SaveOp):
                        count += 1
                    op: _SaveOp | _AsideOp = state.ops[count - 1]  # newest of the run
                else:
                    op = head
                state.taken = count
            start = time.perf_counter()
            error: Exception | None = None
            try:
                self._perform(key, op)
            except Exception as err:  # any failure comes back through poll()
                error = err
            elapsed = time.perf_counter() - start
            with self._lock:
                state.taken = 0
                self._save_seconds += elapsed
                if urgent:
                    self._urgent_saves += 1
                if error is None:
                    for _ in range(count):
                        done = state.ops.popleft()
                        if isinstance(done, _SaveOp):
                            self._backlog_bytes -= done.nbytes
                            self._saves_completed += done.covers
                    continue
                state.error = error
                state.failed_seq = self._seq
                self._failures.append(SaveFailure(key, error))
                self._saves_failed += 1
                state.owner = 0
            log.warning("saving chunk %s failed (kept in memory): %s", key, error)
            return

    # ------------------------------------------------------------------ the urgent saver

    def _wake_urgent_locked(self) -> None:
        """The backlog is over its bound: start the urgent saver if needed and wake it."""
        if self._urgent_thread is None:
            if self._closing:
                return  # close() gives every key a job; the shards are not starved then
            thread = threading.Thread(target=self._urgent_loop, name=URGENT_SAVER_NAME, daemon=True)
            try:
                thread.start()  # from the mapping thread: it inherits its priority
            except RuntimeError as err:  # no thread left: the savers still work, slower
                log.warning("could not start the urgent chunk saver: %s", err)
                return
            self._urgent_thread = thread
        self._urgent_wake.notify()

    def _pick_urgent_locked(self) -> tuple[ChunkKey, _KeyOps] | None:
        """The key of the oldest runnable job while the backlog is over its bound, else None."""
        submitted = self._submitted
        while self._backlog_bytes > self._max_backlog_bytes and submitted:
            seq, key, state = submitted.popleft()
            if self._runnable_locked(seq, key, state):
                return key, state
        return None

    def _urgent_loop(self) -> None:
        """The urgent saver: drain the oldest waiting keys while the backlog is too big."""
        _yield_to_mapping_thread(_WORKER_NICENESS)
        while True:
            with self._urgent_wake:
                picked = None if self._urgent_stop else self._pick_urgent_locked()
                while picked is None:
                    if self._urgent_stop:
                        return
                    self._urgent_wake.wait()
                    picked = None if self._urgent_stop else self._pick_urgent_locked()
                key, state = picked
                token = self._claim_locked(state)
                state.jobs += 1  # counted like a job: flush() and close() wait for it
                self._save_jobs += 1
            try:
                self._run_key_ops(key, state, token, urgent=True)
            except Exception as err:  # a bug: poll() raises it; the saver goes on
                self._record_internal_error(key, err)
            finally:
                self._end_job(key, state, token)

    def _stop_urgent(self, wait: bool) -> None:
        with self._lock:
            self._urgent_stop = True
            self._urgent_wake.notify_all()
            thread = self._urgent_thread
        if wait and thread is not None:
            thread.join()

    def _perform(self, key: ChunkKey, op: _SaveOp | _AsideOp) -> None:
        if isinstance(op, _SaveOp):
            data = op.cells.encoded(self._resolution)
            self._store.write(key, data, self._clock_ns())
            return
        try:
            self._store.quarantine(key, op.reason, self._clock_ns())
        except KeyError:
            log.debug("set-aside of chunk %s: no file, nothing to move", key)

    # ------------------------------------------------------------------ poll, flush, close

    def _job_done(self, future: Future[None]) -> None:
        """Record an exception that escaped a job's own handling (a bug); poll raises it."""
        if future.cancelled():
            return
        err = future.exception()
        if err is not None:
            log.error("ChunkIO worker failed: %r", err)
            with self._lock:
                self._internal_errors.append(err)

    def poll(
        self, into: list[LoadResult] | None = None
    ) -> tuple[list[LoadResult], list[SaveFailure]]:
        """Return finished loads and save failures not returned before. Never blocks.

        Args:
            into: If given, the finished loads are appended to this list in the same step
                that takes them out of ``ChunkIO`` (no exception can fall between the two
                and lose them), and the returned load list is empty.

        Raises:
            RuntimeError: If a worker job itself crashed (a bug; chained to the exception);
                the results are then kept for the next call.
        """
        loads: list[LoadResult] = []
        failures: list[SaveFailure] = []
        with self._lock:
            internal, self._internal_errors = self._internal_errors, []
            if not internal:  # else results stay for the next poll
                if into is not None:
                    into.extend(self._finished)
                    self._finished.clear()
                else:
                    loads, self._finished = self._finished, []
                failures, self._failures = self._failures, []
                self._finished_keys.clear()
        if internal:
            raise RuntimeError(
                f"{len(internal)} ChunkIO worker job(s) crashed; results may be missing"
            ) from internal[0]
        if self._retry_first_s is not None:
            self._auto_retry()
        return loads, failures

    def _auto_retry(self) -> None:
        """Re-queue failed saves when their pause is over (no I/O here: jobs are submitted)."""
        with self._lock:
            unsaved = any(s.ops and s.error is not None for s in self._keys.values())
        now = time.monotonic()
        if not unsaved:
            self._retry_due = None
            self._retry_pause_s = self._retry_first_s or 0.0
        elif self._retry_due is None:
            self._retry_due = now + self._retry_pause_s
        elif now >= self._retry_due:
            self._retry_rounds += 1
            self.retry_failed_saves()
            self._retry_pause_s = min(2.0 * self._retry_pause_s, MAX_RETRY_PAUSE_S)
            self._retry_due = now + self._retry_pause_s

    def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until every queued save and set-aside has been attempted (not loads).

        Returns:
            True if nothing is left unsaved (no failed key) and the wait did not time out.
        """
        with self._changed:
            done = self._changed.wait_for(lambda: self._save_jobs <= 0, timeout_s)
            return done and not any(s.ops for s in self._keys.values())

    def close(
        self, timeout_s: float | None = None, stall_timeout_s: float = CLOSE_STALL_TIMEOUT_S
    ) -> None:
        """Cancel queued loads, finish running ones, write every pending save, stop threads.

        Then closes the store (releasing its lock): a ChunkIO owns the store it was given.
        Saves still running when it gives up keep the store open until the process ends.

        Always ends: it waits while the workers make progress, and gives up when
        ``timeout_s`` (total, None = no total limit) expires or no job finished for
        ``stall_timeout_s`` seconds (a hung disk). Every key with queued work gets a job
        (failed saves get one more attempt). Idempotent. Saves still running when it gives
        up go on in the background (threads cannot be killed) and are reported as unsaved.
        A KeyboardInterrupt on the main thread is held back until the end (see
        :func:`rolling_bonxai._interrupts.deferred_sigint`).

        Raises:
            UnsavedChunksError: (a ``StorageError``) after everything else was done, if some
                snapshots are not on disk; it names the keys and reasons, and the data stays
                available through :meth:`snapshot`.
        """
        with deferred_sigint():
            self._close(timeout_s, stall_timeout_s)

    def _close(self, timeout_s: float | None, stall_timeout_s: float) -> None:
        deadline = None if timeout_s is None else time.monotonic() + max(0.0, timeout_s)
        with self._lock:
            if self._closing:
                return
            self._closing = True
            cancelled = len(self._queued)
            self._queued.clear()
            self._heap.clear()
            self._loads_cancelled += cancelled
            for key in [k for k, s in self._keys.items() if s.ops]:
                self._submit_save_job_locked(key)
        saves_done = self._wait_with_progress(
            lambda: self._save_jobs <= 0, deadline, stall_timeout_s
        )
        loads_done = self._wait_with_progress(lambda: not self._running, deadline, stall_timeout_s)
        self._stop_urgent(wait=saves_done)
        for pool in self._save_pools:
            pool.shutdown(wait=saves_done)
        self._load_pool.shutdown(wait=loads_done)
        with self._lock:
            self._closed = True
            unsaved = {k: s for k, s in self._keys.items() if s.ops}
        stats = self.stats()
        log.info(
            "chunk I/O closed: %d saves written, %d failed, %d loads cancelled; save backlog "
            "peak %.1f MiB (bound %.1f MiB), %d operations run by the urgent saver",
            stats.saves_completed,
            stats.saves_failed,
            cancelled,
            stats.peak_save_backlog_bytes / 2**20,
            self._max_backlog_bytes / 2**20,
            stats.urgent_saves,
        )
        if saves_done:  # saves still running after a timeout keep the store (and its lock)
            self._store.close()  # the store's lock is released with the I/O that owned it
        if unsaved:
            why = "still being written when close() gave up" + (
                "" if saves_done else f" (no progress for {stall_timeout_s:g} s, or timeout)"
            )
            raise self._unsaved_error(unsaved, why)

    def _wait_with_progress(
        self, done: Callable[[], bool], deadline: float | None, stall_timeout_s: float
    ) -> bool:
        """Wait until ``done()``; False once ``deadline`` passed or no job finished for a while."""
        with self._changed:
            while not done():
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    return False
                wait_s = (
                    stall_timeout_s if deadline is None else min(stall_timeout_s, deadline - now)
                )
                seen = self._progress
                self._changed.wait(max(0.0, wait_s))  # every finished job notifies
                if self._progress == seen and not done():
                    if deadline is None or time.monotonic() < deadline:
                        log.error(
                            "chunk I/O: no job finished for %.1f s; giving up waiting",
                            stall_timeout_s,
                        )
                    return False
            return True

    def _unsaved_error(self, unsaved: dict[ChunkKey, _KeyOps], why: str) -> UnsavedChunksError:
        parts = []
        for key in sorted(unsaved)[:_MAX_LISTED_KEYS]:
            err = unsaved[key].error
            parts.append(f"{key}: {err}" if err is not None else f"{key}: {why}")
        more = len(unsaved) - _MAX_LISTED_KEYS
        if more > 0:
            parts.append(f"... and {more} more")
        message = (
            f"{len(unsaved)} chunk(s) could not be saved to {self._store.location} and exist only "
            "in memory: " + "; ".join(parts)
        )
        log.error("%s", message)
        return UnsavedChunksError(message, frozenset(unsaved))
