"""``RollingOccupancyMap``: keep the chunks near the robot in memory, the rest on disk.

One in-memory ``OccupancyMap`` holds the cells of every *active* chunk; the chunk
partition (``ChunkCoordinateSystem``) says which voxel belongs to which chunk, and the
update kernel skips voxels of inactive chunks. Leaving a chunk means taking its cells out
of the grid (and handing them to ``ChunkIO`` to save if they changed); returning means
reading them back and putting them in. This class is the only writer of the grid: the
I/O workers only turn bytes into cells and back, and their results are merged at the
start of each insert.

An insert reads like the algorithm:

1. merge finished loads (and note failed saves), retry failed reads,
2. let the transition manager decide whether the reference chunk moved,
3. if it did, request loads / create fresh chunks / deactivate what the policy no longer
   wants,
4. integrate the scan into every active chunk (hits win across chunk borders too),
5. take this scan's share of deactivated chunks out of the grid and hand dirty ones to
   the saver.

Threads and interrupts (docs/threads.md): queries may come from any thread. Each step that
changes the grid or the chunk bookkeeping holds a readers-writer lock for writing, each
query holds it for reading, so a query sees the map between two steps, never inside one.
Every multi-step change leaves a consistent state after any prefix of its steps (an
exception between two steps loses nothing), and on the main thread an insert, a flush and
``close`` hold back Ctrl-C until they end (``deferred_sigint``).

Between scans an idle-maintenance thread (``_idle.IdleWorker``) does what is left of steps 1
and 5, one chunk per write-lock step, and steps aside for every mapping call, so an insert
waits for at most one chunk (``rolling.asyncio.idle_maintenance``; never in deterministic
mode).
"""

from __future__ import annotations

import logging
import math
import statistics
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rolling_bonxai._at_exit import close_at_exit, forget_at_exit
from rolling_bonxai._idle import IdleStep, IdleWorker
from rolling_bonxai._interrupts import deferred_sigint
from rolling_bonxai._rwlock import ReadWriteLock
from rolling_bonxai.chunk_io import (
    ChunkCells,
    ChunkIO,
    IOStats,
    LoadResult,
)
from rolling_bonxai.chunks import (
    ChunkCoordinateSystem,
    ChunkTimestamp,
    CubeWanted,
    LoadingPolicy,
    NeighborhoodPolicy,
    PlanarNeighborhoodPolicy,
    PolicyContext,
    TransitionManager,
    TransitionState,
    cube_window_change,
    make_policy,
    neighbourhood_window,
    prepare_window,
    wanted_chunks,
)
from rolling_bonxai.config import RollingParams
from rolling_bonxai.errors import ChunkFormatError, StorageError, UnsavedChunksError
from rolling_bonxai.grid import ChunkFilter, OccupancyMap, OccupancyOptions, OccupancyStats
from rolling_bonxai.grid.occupancy import summarize_cells
from rolling_bonxai.grid.scan import as_points, scan_endpoints, within_heights
from rolling_bonxai.storage.base import ChunkStore, is_database_url, open_store
from rolling_bonxai.types import ChunkKey

__all__ = ["RollingOccupancyMap", "RollingStats", "UpdateStats"]

log = logging.getLogger(__name__)

_REFERENCE_PRIORITY = 2.0  # the robot's own chunk loads before everything else
_MAX_SEARCH_RADIUS = 16
_RETRY_S = 1.0  # pause before reading a chunk again after an I/O error
_REFRESH_PRIORITY = -1e9  # behind every load the window asks for
_DB_RETRY_S = 0.5  # first pause before a failed save to a database is retried (doubles)
_MAINTENANCE_SHARE = 0.25  # time for load merges per scan, as a share of the update time
_TYPICAL_UPDATES = 31  # updates whose median time sets the maintenance budgets
_EVICTION_SPREAD_SCANS = 8  # a transition's evictions are shared out over this many scans
_EVICTION_SHARE = 0.25  # time for evictions per scan, as a share of the update time
_COMPACT_FREE_SHARE = 0.25  # free rows, as a share of the blocks, that start a compaction
_COMPACT_SLICE_BLOCKS = 1024  # blocks one compaction slice moves (2.3 MB of rows)
_IDLE_POLL_S = 0.02  # idle thread: pause between looks at loads still in flight, seconds
_FLUSH_ROUNDS = 3  # flush: rounds of saving chunks that loads from pending saves made dirty
# Entries of the update's table of active chunks (any nonzero entry is active to the kernel).
_TABLE_CLEAN = 1
_TABLE_DIRTY = 2
MAX_RESIDENT_CHUNKS = 4096
"""Most chunks ``make_resident`` loads at once."""
DETERMINISTIC_READ_TIMEOUT_S = 30.0
"""How long a deterministic (offline) insert retries a chunk whose read fails, seconds."""
_INT32_VOXEL_REACH = 2.0**31 - 2  # voxel indices (with a margin for rounding) fit int32


@dataclass(frozen=True, slots=True)
class UpdateStats:
    """What one ``insert_point_cloud`` did.

    Attributes:
        points_in: rows of the input cloud.
        points_nonfinite: rows dropped for NaN/Inf coordinates.
        points_outside_z: rows dropped by the occupancy_min_z / occupancy_max_z filter.
        dropped_points: endpoints in chunks that were not active (their rays still count).
        changed_cells: cells created or changed.
        transition: the reference chunk moved (or this was the first cloud).
        chunks_loaded: chunks merged from finished loads before this update.
        chunks_created: fresh empty chunks created (not on disk, stale or unreadable).
        chunks_evicted: chunks taken out of memory.
        loads_requested: chunk loads queued.
        duration_s: wall time of the call, seconds.
        integrate_s: of which the occupancy update itself, seconds.
        maintenance_s: the rest: merging loads, window changes and eviction work, seconds.
    """

    points_in: int
    points_nonfinite: int
    points_outside_z: int
    dropped_points: int
    changed_cells: int
    transition: bool
    chunks_loaded: int
    chunks_created: int
    chunks_evicted: int
    loads_requested: int
    duration_s: float
    integrate_s: float
    maintenance_s: float


@dataclass(frozen=True, slots=True)
class RollingStats:
    """Aggregated state of the rolling map (``stats(full=True)`` adds cell classes)."""

    active_chunks: int
    dirty_chunks: int
    clean_chunks: int
    pending_loads: int
    evicting_chunks: int
    pending_saves: int
    unsaved_chunks: int
    dropped_points: int
    corrupt_chunks: int
    failed_saves: int
    chunks_saved: int
    chunks_loaded: int
    transition_state: str
    current_chunk: ChunkKey
    occupancy: OccupancyStats
    io: IOStats | None
    folded_chunks: int = 0  # resident chunks refreshed with another robot's save
    idle_chunks_evicted: int = 0  # chunks the idle thread took out of memory between scans
    idle_chunks_merged: int = 0  # finished loads the idle thread merged between scans


@dataclass(slots=True)
class _Counters:
    dropped_points: int = 0
    corrupt_chunks: int = 0
    failed_saves: int = 0
    chunks_saved: int = 0
    chunks_loaded: int = 0
    nonfinite_points: int = 0
    folded_chunks: int = 0
    idle_chunks_evicted: int = 0
    idle_chunks_merged: int = 0


_COUNTER_FIELDS = tuple(_Counters.__dataclass_fields__)


@dataclass(frozen=True, slots=True)
class _Integrated:
    dropped_points: int
    changed_cells: int
    nonfinite_points: int


def _check_origin(origin: ArrayLike) -> NDArray[np.float64]:
    sensor = np.asarray(origin, dtype=np.float64).reshape(-1)
    if sensor.shape != (3,) or not np.all(np.isfinite(sensor)):
        raise ValueError(f"origin must be 3 finite numbers, got {origin!r}")
    return sensor


class _StoreMetadata(Mapping[ChunkKey, ChunkTimestamp]):
    """Read-only view of the store's ``.timestamp`` index for the loading policies."""

    def __init__(self, store: ChunkStore | None) -> None:
        self._store = store

    def __getitem__(self, key: ChunkKey) -> ChunkTimestamp:
        stamp = self._store.timestamp(key) if self._store is not None else None
        if stamp is None:
            raise KeyError(key)
        return stamp

    def __iter__(self) -> Iterator[ChunkKey]:
        return iter(self._store.keys() if self._store is not None else ())

    def __len__(self) -> int:
        return len(self._store.keys()) if self._store is not None else 0


def occupancy_options(params: RollingParams) -> OccupancyOptions:
    """The sensor model of ``params`` (probabilities, converted to log-odds once)."""
    sensor = params.sensor_model
    return OccupancyOptions(
        hit=sensor.hit,
        miss=sensor.miss,
        clamp_min=sensor.min,
        clamp_max=sensor.max,
        threshold=params.occupancy.occupancy_threshold,
    )


def make_loading_policy(params: RollingParams) -> LoadingPolicy:
    """The loading policy named in ``params``, built from its own parameters (A8)."""
    policy = params.rolling.loading_policy
    name = policy.canonical_name
    kwargs: dict[str, Any]
    if name == "planar":
        kwargs = {
            "radius": policy.planar.radius,
            "z_min": policy.planar.z_min,
            "z_max": policy.planar.z_max,
            "use_relative": policy.planar.use_relative,
        }
    elif name == "temporal":
        kwargs = {
            "radius": policy.temporal.radius,
            "age_weightage": policy.temporal.age_weightage,
            "max_age_s": policy.temporal.max_age_s,
        }
    else:
        kwargs = {"radius": policy.neighborhood.radius}
    return make_policy(name, **kwargs)


class RollingOccupancyMap:
    """A probabilistic occupancy map of unbounded extent with bounded memory.

    Args:
        params: all parameters (``RollingParams()`` gives the original's defaults).
        clock_ns: wall clock in ns since the Unix epoch (for ``.timestamp`` files and the
            temporal policy); injectable for tests.
        deterministic: wait for every wanted chunk's load before integrating a scan, so the
            same scans give the same map on any machine speed (offline runs: bags, folders,
            the demo). Off by default: live mapping never waits on the disk. Also turns
            off the idle-maintenance thread (``rolling.asyncio.idle_maintenance``), whose
            work depends on timing.

    With ``rolling.asyncio.enable_io`` false there is no disk at all: chunks that leave the
    window are forgotten (a sliding local map).
    """

    def __init__(
        self,
        params: RollingParams | None = None,
        *,
        clock_ns: Callable[[], int] = time.time_ns,
        deterministic: bool = False,
    ) -> None:
        self._params = params if params is not None else RollingParams()
        self._deterministic = deterministic
        p = self._params
        self._clock_ns = clock_ns
        self._coords = ChunkCoordinateSystem(
            p.occupancy.resolution, p.rolling.coordinate_system.chunk_size
        )
        # New blocks append: a scan's blocks lie together, not in the holes evictions leave
        # (docs/decisions.md); ``_compact_slice`` closes the holes between scans.
        self._map = OccupancyMap(p.occupancy.resolution, occupancy_options(p), append_rows=True)
        self._compacting = False  # a compaction of the grid's rows is under way
        self._transitions = TransitionManager(
            p.rolling.transition_manager.hysteresis_ratio, self._coords
        )
        self._policy = make_loading_policy(p)
        prepare_window(self._policy, _search_radius(self._policy, (0, 0, 0)))
        self._store: ChunkStore | None = None
        self._io: ChunkIO | None = None
        if not p.rolling.asyncio.enable_io and p.rolling.storage.target.strip():
            log.warning(
                "nothing will be saved to %s: rolling.asyncio.enable_io is false, so chunks "
                "that leave the window are forgotten; set it to true to keep them",
                p.rolling.storage.target.strip(),
            )
        if p.rolling.asyncio.enable_io:
            options = self._map.options
            self._store = open_store(
                p.rolling.storage.target,
                resolution=p.occupancy.resolution,
                chunk_size=p.rolling.coordinate_system.chunk_size,
                clamp=(options.clamp_min_logodds, options.clamp_max_logodds),
            )
            self._io = ChunkIO(
                self._store,
                self._coords,
                num_load_threads=p.rolling.asyncio.num_load_threads,
                num_save_threads=p.rolling.asyncio.num_save_threads,
                max_save_backlog_bytes=p.rolling.asyncio.max_save_backlog_bytes,
                save_backlog_limit_bytes=p.rolling.asyncio.save_backlog_limit_bytes,
                clock_ns=clock_ns,
                # A database comes back by itself: retry failed saves with a growing pause.
                retry_after_s=_DB_RETRY_S if is_database_url(p.rolling.storage.target) else None,
            )
        self._metadata = _StoreMetadata(self._store)
        self._active: dict[ChunkKey, bool] = {}  # chunk in memory -> dirty
        self._wanted: set[ChunkKey] | CubeWanted = set()
        self._pinned: set[ChunkKey] = set()  # made resident on request, beyond the policy
        self._pending: set[ChunkKey] = set()
        self._evicting: dict[ChunkKey, bool] = {}  # deactivated, cells still in the grid
        # Chunks in memory (active or evicting) known to hold no cell: created empty and not
        # written to since. Taking one out of the grid needs no work.
        self._cell_free: set[ChunkKey] = set()
        self._ready: list[LoadResult] = []  # finished loads not merged yet
        self._retry_at: dict[ChunkKey, float] = {}  # failed reads: monotonic time to ask again
        self._refreshing: set[ChunkKey] = set()  # clean chunks reloaded for others' saves
        self._last_integrate_s = 0.0
        self._recent_integrate_s: deque[float] = deque(maxlen=_TYPICAL_UPDATES)
        # The active chunks as the update kernel's lookup table, kept from scan to scan:
        # 0 for inactive, else _TABLE_CLEAN or _TABLE_DIRTY as the chunk's dirty flag. Kept
        # in step by ``_activate`` and ``_deactivate``, the only ways a key comes or goes;
        # a flag flips in ``_set_dirty`` or, clean to dirty, in ``_mark_touched_dirty``
        # (with the dict). None: rebuild.
        self._table: ChunkFilter | None = None
        self._counters = _Counters()
        self._closed = False
        self._lock = ReadWriteLock()  # writers: the grid-changing steps; readers: queries
        # Transition work between scans (docs/threads.md); its thread starts after the first
        # mapping call and is stopped and joined by close().
        self._idle: IdleWorker | None = None
        self._idle_evictions = 0  # chunks the gap after the last scan may take out
        if p.rolling.asyncio.idle_maintenance and not deterministic:
            self._idle = IdleWorker(self._idle_step, poll_s=_IDLE_POLL_S)
        log.info(
            "rolling map: resolution %.3f m, chunk %.2f m (%d voxels), policy %s, storage %s",
            p.occupancy.resolution,
            self._coords.chunk_size,
            self._coords.voxels_per_chunk,
            self._policy.describe(),
            self._store.location if self._store is not None else "off (sliding window)",
        )
        close_at_exit(self)  # a program that never closes it still saves its chunks

    # ------------------------------------------------------------------ locking
    @contextmanager
    def _reading(self) -> Iterator[None]:
        """Hold the map lock for reading (a query); Ctrl-C cannot leak the lock."""
        with deferred_sigint():
            self._lock.acquire_read()
            try:
                yield
            finally:
                self._lock.release_read()

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """Hold the map lock for writing (one step that changes the grid or its bookkeeping)."""
        with deferred_sigint():
            self._lock.acquire_write()
            try:
                yield
            finally:
                self._lock.release_write()

    def _mapping_call(self) -> AbstractContextManager[None]:
        """Mark a public call that changes the map: the idle thread yields until it ends."""
        return self._idle.mapping_call() if self._idle is not None else nullcontext()

    # ------------------------------------------------------------------ context
    def __enter__(self) -> RollingOccupancyMap:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --------------------------------------------------------------- properties
    @property
    def params(self) -> RollingParams:
        """The parameters this map was built with."""
        return self._params

    @property
    def coordinate_system(self) -> ChunkCoordinateSystem:
        """Which voxel belongs to which chunk."""
        return self._coords

    @property
    def resolution(self) -> float:
        """Voxel edge length, metres."""
        return self._map.resolution

    @property
    def current_chunk(self) -> ChunkKey:
        """The transition manager's reference chunk."""
        return self._transitions.reference_chunk

    @property
    def transition_state(self) -> TransitionState:
        """The transition manager's state."""
        return self._transitions.state

    @property
    def dropped_points(self) -> int:
        """Endpoints dropped so far because their chunk was not in memory."""
        return self._counters.dropped_points

    @property
    def store(self) -> ChunkStore | None:
        """The chunk store, or None when I/O is disabled."""
        return self._store

    def active_chunks(self) -> list[ChunkKey]:
        """Chunks in memory, sorted."""
        with self._reading():
            return sorted(self._active)

    def dirty_chunks(self) -> list[ChunkKey]:
        """Active chunks an update touched since they were loaded or saved, sorted."""
        with self._reading():
            return sorted(k for k, dirty in self._active.items() if dirty)

    def pending_chunks(self) -> list[ChunkKey]:
        """Chunks whose load is in flight, sorted."""
        with self._reading():
            return sorted(self._pending)

    # ------------------------------------------------------------------ updates
    def insert_point_cloud(
        self, points: ArrayLike, origin: ArrayLike, max_range: float | None = None
    ) -> UpdateStats:
        """Integrate one scan given in the map frame.

        Args:
            points: (N, 3) float points in the map frame, metres. An empty (0, 3) cloud is
                valid: it moves the window without touching cells.
            origin: (3,) sensor position in the map frame, metres.
            max_range: metres; defaults to ``sensor_model.max_range``.

        Returns:
            What the update did.

        Each step holds the map lock for writing (queries from other threads wait between
        steps); on the main thread a Ctrl-C is held back until the insert ends.
        """
        self._check_open()
        started = time.perf_counter()
        # Every check comes before the first state change: a refused cloud has no effect.
        cloud, n_in, n_outside_z = self._filter_height(points)
        sensor = _check_origin(origin)
        range_m = self._params.sensor_model.max_range if max_range is None else max_range
        self._check_reach(cloud, sensor, range_m)

        with deferred_sigint(), self._mapping_call():
            merge_started = time.perf_counter()
            with self._writing():
                loaded = self._merge_finished_loads(math.inf if self._deterministic else None)
                self._retry_failed_loads()
                self._request_refreshes()
            merged_s = time.perf_counter() - merge_started
            moved = self._transitions.update(sensor)
            with self._writing():
                created, evicted, requested = self._update_window(sensor) if moved else (0, 0, 0)
            if self._deterministic:
                with self._writing():
                    loaded += self._wait_for_wanted()
            integrate_started = time.perf_counter()
            with self._writing():
                result = self._integrate(cloud, sensor, range_m)
            self._last_integrate_s = time.perf_counter() - integrate_started
            self._recent_integrate_s.append(self._last_integrate_s)
            with self._writing():
                budget_s = self._eviction_budget_s() - merged_s
                deadline = time.perf_counter() + budget_s
                if self._idle is None:
                    share = 0 if loaded and budget_s <= 0 else self._eviction_share(moved)
                    self._drain_evictions(share, budget_s)
                else:  # the gap after this scan takes the next share; the scan, the rest
                    self._drain_evictions(self._idle_evictions, budget_s)
                    self._idle_evictions = self._eviction_share(transition=False)
                while self._compact_slice() and time.perf_counter() < deadline:
                    pass

        duration_s = time.perf_counter() - started
        return UpdateStats(
            points_in=n_in,
            points_nonfinite=result.nonfinite_points,
            points_outside_z=n_outside_z,
            dropped_points=result.dropped_points,
            changed_cells=result.changed_cells,
            transition=moved,
            chunks_loaded=loaded,
            chunks_created=created,
            chunks_evicted=evicted,
            loads_requested=requested,
            duration_s=duration_s,
            integrate_s=self._last_integrate_s,
            maintenance_s=duration_s - self._last_integrate_s,
        )

    def _wait_for_wanted(self) -> int:
        """Block until every requested load finished and merge them (deterministic mode).

        Read errors are retried after their pause until the chunk loads, for at most
        :data:`DETERMINISTIC_READ_TIMEOUT_S`.

        Raises:
            StorageError: a wanted chunk could not be read for that long. An offline run
                cannot go on without it: starting it empty would later be saved over the
                good file.
        """
        merged = 0
        if self._io is None:
            return 0
        started = time.monotonic()
        while self._pending or any(k in self._wanted for k in self._retry_at):
            self._io.wait_for_loads()
            merged += self._merge_finished_loads(math.inf)
            failing = sorted(k for k in self._retry_at if k in self._wanted)
            if failing and time.monotonic() - started > DETERMINISTIC_READ_TIMEOUT_S:
                raise StorageError(
                    f"chunks {failing} could not be read for {DETERMINISTIC_READ_TIMEOUT_S:g} s "
                    "(see the errors logged above); an offline run cannot go on without them: "
                    "fix the store (permissions, disk) and resume (replay --start)"
                )
            if self._retry_at:
                time.sleep(min(_RETRY_S, 0.05))
                self._retry_failed_loads()
        return merged

    def _integrate(
        self, cloud: NDArray[np.float64], sensor: NDArray[np.float64], range_m: float
    ) -> _Integrated:
        """Update every active chunk with one scan and mark the chunks it touched dirty."""
        chunk_filter = self._chunk_filter()
        self._map.insert_point_cloud(cloud, sensor, range_m, chunk_filter=chunk_filter)
        result = self._map.last_result
        assert result is not None
        self._mark_touched_dirty(chunk_filter, self._reach_chunks(sensor, range_m))
        nonfinite = self._map.dropped_nonfinite_points - self._counters.nonfinite_points
        self._counters.nonfinite_points = self._map.dropped_nonfinite_points
        self._counters.dropped_points += result.dropped_points
        return _Integrated(result.dropped_points, result.changed_cells, nonfinite)

    def _mark_touched_dirty(
        self, chunk_filter: ChunkFilter, reach: tuple[ChunkKey, ChunkKey]
    ) -> None:
        """Mark dirty the clean chunks the update touched, all of them within ``reach``.

        Only those need a look: the table already knows which touched chunks were dirty,
        and most of a scan's chunks were written to by the scans before it. Only the part
        of the table the scan can reach is read (a large window's table is 100 times
        larger).
        """
        touched = chunk_filter.take_touched(_TABLE_CLEAN, _TABLE_DIRTY, reach)  # table set too
        for key in touched:
            self._active[key] = True
            self._cell_free.discard(key)

    def _reach_chunks(
        self, sensor: NDArray[np.float64], range_m: float
    ) -> tuple[ChunkKey, ChunkKey]:
        """(lo, hi), inclusive: the chunks of every voxel within ``range_m`` of ``sensor``.

        A scan touches no voxel farther than its range from the sensor (points past it
        are cut to it); one voxel of margin on each side covers the rounding. In Python
        ints: a handful of numpy calls would cost more than the table pass they save.
        """
        inv = 1.0 / self._map.resolution
        n, offset = self._coords.voxels_per_chunk, self._coords.voxel_offset
        x, y, z = sensor.tolist()
        lo = [(math.floor((c - range_m) * inv) - 1 + offset) // n for c in (x, y, z)]
        hi = [(math.floor((c + range_m) * inv) + 1 + offset) // n for c in (x, y, z)]
        return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])

    def _check_reach(
        self, cloud: NDArray[np.float64], sensor: NDArray[np.float64], range_m: float
    ) -> None:
        """Refuse a bad ``max_range`` or a scan whose voxels leave the int32 range.

        Every endpoint lies within ``max_range`` of the sensor, so ``|sensor| + max_range``
        bounds them; only past that bound is the scan itself checked (the same validation
        the occupancy update would do after the window had moved).

        Raises:
            ValueError: As the occupancy update would, but before anything changed.
        """
        try:
            range_f = float(range_m)
        except (TypeError, ValueError):
            range_f = math.nan
        if not (math.isfinite(range_f) and range_f > 0):
            raise ValueError(
                f"max_range must be a positive finite number of metres, got {range_m!r}"
            )
        x, y, z = sensor.tolist()  # finite (``_check_origin``): Python floats are cheaper
        reach = (max(abs(x), abs(y), abs(z)) + range_f) / self._map.resolution
        if reach >= _INT32_VOXEL_REACH:
            scan_endpoints(cloud, sensor, range_f, 1.0 / self._map.resolution)

    def _filter_height(self, points: ArrayLike) -> tuple[NDArray[np.float64], int, int]:
        """Drop points outside [occupancy_min_z, occupancy_max_z] (inclusive), as the node did."""
        cloud = as_points(points)
        n_in = int(cloud.shape[0])
        occ = self._params.occupancy
        if math.isinf(occ.occupancy_min_z) and math.isinf(occ.occupancy_max_z):
            return cloud, n_in, 0
        kept, n_outside = within_heights(cloud, occ.occupancy_min_z, occ.occupancy_max_z)
        return kept, n_in, n_outside

    def _context(self, position: NDArray[np.float64]) -> PolicyContext:
        return PolicyContext(
            robot_position=(float(position[0]), float(position[1]), float(position[2])),
            current_chunk=self._transitions.reference_chunk,
            now_ns=self._clock_ns(),
            metadata=self._metadata,
        )

    def _update_window(self, position: NDArray[np.float64]) -> tuple[int, int, int]:
        """Bring the active set in line with the policy. Returns (created, evicted, requested)."""
        ctx = self._context(position)
        radius = _search_radius(self._policy, ctx.current_chunk)
        if type(self._policy) is NeighborhoodPolicy:  # the same cube around any chunk
            leaving, entering = self._cube_window_change(self._policy, ctx.current_chunk, radius)
        else:
            leaving, entering = self._judged_window_change(ctx, radius)
        evicted = self._evict(leaving)
        if self._io is not None:
            for key in [k for k in self._pending if k not in self._wanted]:
                if self._io.cancel_load(key):
                    self._pending.discard(key)
        created, requested = self._bring_in_all(entering, ctx)
        return created, evicted, requested

    def _bring_in_all(
        self, entering: list[tuple[ChunkKey, float]], ctx: PolicyContext
    ) -> tuple[int, int]:
        """``_bring_in`` each ``(key, priority)``, in order; returns (created, requested).

        Each run of keys with nothing on disk and nothing in memory (most of a new face of
        the window) is created at once, in its place in the order.
        """
        keys = [key for key, _ in entering]
        on_disk = self._io.on_disk_many(keys) if self._io is not None else [False] * len(keys)
        created = requested = 0
        fresh: list[ChunkKey] = []
        for (key, priority), disk in zip(entering, on_disk, strict=True):
            if not disk and not self._known(key):
                fresh.append(key)
                continue
            created += self._create_empties(fresh)
            fresh = []
            is_reference = key == ctx.current_chunk
            outcome = self._bring_in(
                key, _REFERENCE_PRIORITY if is_reference else priority, ctx, on_disk=disk
            )
            created += outcome == "created"
            requested += outcome == "requested"
        return created + self._create_empties(fresh), requested

    def _known(self, key: ChunkKey) -> bool:
        """Whether ``key`` is active, on its way in, or deactivated with its cells in memory."""
        return key in self._active or key in self._pending or key in self._evicting

    def _judged_window_change(
        self, ctx: PolicyContext, radius: int
    ) -> tuple[list[ChunkKey], list[tuple[ChunkKey, float]]]:
        """(leaving, entering) for any policy, asked about every chunk within ``radius``.

        Sets ``_wanted``. Only chunks neither in memory nor on their way enter (one face of
        the window after a move), in the policy's order.
        """
        wanted = wanted_chunks(self._policy, ctx, radius)
        wanted_keys = dict(wanted).keys()  # set operations in C, not a Python loop
        self._wanted = wanted_keys | self._pinned
        leaving = [key for key in self._active if key not in self._wanted]
        absent = wanted_keys - self._active.keys() - self._pending
        return leaving, [(key, p) for key, p in wanted if key in absent]

    def _cube_window_change(
        self, policy: NeighborhoodPolicy, centre: ChunkKey, radius: int
    ) -> tuple[list[ChunkKey], list[tuple[ChunkKey, float]]]:
        """``_judged_window_change`` for the neighbourhood policy, from arrays (window.py)."""
        self._wanted = CubeWanted(centre, radius, set(self._pinned))
        offsets, priorities = neighbourhood_window(policy, radius)
        return cube_window_change(
            list(self._active), centre, radius, offsets, priorities, self._pinned, self._pending
        )

    def _bring_in(
        self, key: ChunkKey, priority: float, ctx: PolicyContext, *, on_disk: bool
    ) -> str:
        """Make ``key`` active or on its way: ``created``, ``requested`` or ``present``.

        ``on_disk``: ``ChunkIO.on_disk(key)``, as ``_bring_in_all`` asked it for all its keys.
        """
        if key in self._active or key in self._pending:
            return "present"
        if key in self._evicting:  # left and came back before its cells were taken out
            self._activate(key, dirty=self._evicting.pop(key))
            return "present"
        if self._io is not None and on_disk:
            if self._is_stale_on_disk(key, ctx):
                self._io.set_aside(key, "stale")
                self._create_empty(key)  # a fresh chunk replaces the stale file
                return "created"
            self._io.request_load(key, priority)
            self._pending.add(key)
            return "requested"
        self._create_empty(key)
        return "created"

    def _create_empty(self, key: ChunkKey) -> None:
        """Make ``key`` active as a new, empty chunk (none of its cells is in the grid)."""
        self._create_empties([key])

    def _create_empties(self, keys: list[ChunkKey]) -> int:
        """``_create_empty`` for each of ``keys`` (none of them known), in order; their count."""
        self._active.update(dict.fromkeys(keys, False))
        self._cell_free.update(keys)
        self._set_in_table_many(keys, _TABLE_CLEAN)
        return len(keys)

    def _is_stale_on_disk(self, key: ChunkKey, ctx: PolicyContext) -> bool:
        """The temporal policy's "too old", judged on the file on disk.

        A chunk with a snapshot still on its way to disk is never stale: its file's stamp
        stays old until the write lands.
        """
        if self._io is None or self._store is None or not self._store.contains(key):
            return False
        return self._io.snapshot(key) is None and self._policy.is_stale(key, ctx)

    def _evict(self, keys: list[ChunkKey]) -> int:
        """Deactivate ``keys`` at once; their cells leave memory in ``_drain_evictions``."""
        for key in keys:
            self._evicting[key] = self._deactivate(key)
        return len(keys)

    def _drain_evictions(self, count: int, budget_s: float = math.inf) -> None:
        """Take up to ``count`` deactivated chunks out of the grid, oldest first.

        Stops early once ``budget_s`` seconds are spent (after at least one chunk), so one
        scan never pays for a whole transition. Dirty ones are handed to the saver. More
        are taken, whatever the count and budget, while the backlog exceeds
        ``_eviction_backlog_bound`` chunks, which bounds the memory of chunks on their way
        out.

        Exception-safe at every step: a chunk's cells are copied and handed to the saver
        first, the chunk is then marked clean, and only then are its cells removed and the
        chunk forgotten. Whatever step an exception interrupts, the chunk is either still
        tracked (and the next call resumes it: at worst the same snapshot is saved twice) or
        gone from memory with its snapshot in the saver.
        """
        backlog_bound = self._eviction_backlog_bound()
        deadline = time.perf_counter() + budget_s
        taken = 0
        while self._evicting and (
            (taken < count and (taken == 0 or time.perf_counter() < deadline))
            or len(self._evicting) > backlog_bound
        ):
            self._evict_oldest()
            taken += 1

    def _evict_oldest(self) -> None:
        """Take the oldest deactivated chunk out of the grid (one step of the drain)."""
        key, dirty = next(iter(self._evicting.items()))
        if key in self._cell_free:  # nothing to save or remove
            self._cell_free.discard(key)
            del self._evicting[key]
            return
        lo, hi = self._coords.chunk_voxel_bounds(key)
        if dirty and self._io is not None:
            blocks = self._map.grid.copy_box(lo, hi)  # cells are worked out by the saver
            self._io.submit_save(key, ChunkCells.from_blocks(blocks, lo, hi))
            self._evicting[key] = False  # saved; only the removal is left
            self._counters.chunks_saved += 1
        self._map.grid.remove_box(lo, hi)
        del self._evicting[key]

    def _compact_slice(self) -> bool:
        """Move one slice of the grid's blocks down over its free rows, if a compaction is due.

        A compaction is due while the free rows (left by evictions: new blocks never take
        them) exceed ``_COMPACT_FREE_SHARE`` of the blocks, and goes on a slice per call;
        a pass that ends with rows freed behind it meanwhile still over the share starts
        the next. Each scan moves at least one slice while one is due, so compactions keep
        up with evictions.

        Returns:
            Whether a compaction is still due (more slices to move).
        """
        grid = self._map.grid
        if self._compacting or grid.free_row_count > _COMPACT_FREE_SHARE * grid.block_count:
            done = grid.compact(_COMPACT_SLICE_BLOCKS)
            over = grid.free_row_count > _COMPACT_FREE_SHARE * grid.block_count
            self._compacting = not done or over
        return self._compacting

    def _idle_step(self) -> IdleStep:
        """One chunk of the transition work a scan left, on the idle thread (docs/threads.md).

        Under the write lock, and only while no mapping call runs or waits: a finished load
        still wanted is merged first (the map needs it), else the oldest deactivated chunk
        is taken out of memory, up to the share of the backlog the last scan left for this
        gap (``_idle_evictions``: the evictions keep their pace, ``ceil(backlog / 8)`` per
        scan, so a chunk the robot comes back to soon is still in memory; only the time they
        are done in moves). Then a slice of a compaction under way (``_compact_slice``).
        The next scan takes whatever the gap left undone.

        Returns:
            ``"worked"`` after one chunk or slice, ``"waiting"`` when only loads in flight are left,
            ``"idle"`` when nothing is left or a mapping call wants the lock.
        """
        with self._writing():
            if self._closed or self._idle is None or self._idle.yield_requested:
                return "idle"
            merged = self._merge_finished_loads(0.0)  # at most one wanted chunk
            if merged:
                self._counters.idle_chunks_merged += merged
                return "worked"
            if self._evicting and self._idle_evictions > 0:
                self._evict_oldest()
                self._idle_evictions -= 1
                self._counters.idle_chunks_evicted += 1
                return "worked"
            if self._compacting:
                self._compact_slice()
                return "worked"
            return "waiting" if self._pending or self._ready else "idle"

    def _eviction_backlog_bound(self) -> int:
        """Most deactivated chunks whose cells may wait in the grid.

        Two faces of the window (two transitions' worth), or the window itself when that is
        larger (a diagonal jump of a 3-D window deactivates several faces at once): chunks
        on their way out never hold more memory than the active ones.
        """
        radius = max(self._policy.radius, 1)
        return max(2 * (2 * radius + 1) ** 2, len(self._wanted))

    def _eviction_share(self, transition: bool) -> int:
        """How many deactivated chunks to take out after this scan.

        The backlog is spread over the next ``_EVICTION_SPREAD_SCANS`` scans, so the work of
        one transition (a face of the window: (2r+1)^2 chunks) is shared out evenly; the
        transition scan itself, which already changed the window, takes none.
        """
        if transition:
            return 0
        return math.ceil(len(self._evicting) / _EVICTION_SPREAD_SCANS)

    def _eviction_budget_s(self) -> float:
        """Time a scan may spend on evictions and load merges: a share of a typical update's.

        The scan's load merges come out of it first. Without the idle thread, a scan whose
        merges used it all takes no eviction (unless the backlog is over its bound), any
        other at least one chunk; with it, the scan takes what the last gap left undone
        (at least one chunk of it). Unlimited in deterministic mode (the count alone
        decides, on any machine speed).
        """
        if self._deterministic:
            return math.inf
        return _EVICTION_SHARE * self._typical_integrate_s()

    def _typical_integrate_s(self) -> float:
        """The median time of the recent updates: what the maintenance budgets scale with.

        Not the last update's own time: a heavy scan must not grant the next one a larger
        share of transition work on top of its own weight.
        """
        recent = self._recent_integrate_s
        return statistics.median(recent) if recent else 0.0

    def _merge_finished_loads(self, budget_s: float | None = None) -> int:
        """Promote finished loads that are still wanted; note failed saves.

        The reference chunk goes first; the rest within about ``budget_s`` (default: a share
        of a typical update's time, at least one chunk), later ones at the next insert.

        Returns:
            The number of chunks promoted.
        """
        if self._io is None:
            return 0
        _, failures = self._io.poll(into=self._ready)  # one step: no result can be lost
        for failure in failures:
            self._counters.failed_saves += 1
            log.error("saving chunk %s failed (kept in memory): %s", failure.key, failure.error)
        if budget_s is None:
            budget_s = _MAINTENANCE_SHARE * self._typical_integrate_s()
        deadline = time.perf_counter() + budget_s
        reference = self._transitions.reference_chunk
        self._ready.sort(key=lambda r: r.key != reference)
        merged = 0
        while self._ready and (merged == 0 or time.perf_counter() < deadline):
            result = self._ready[0]  # forgotten only once merged: an exception retries it
            refresh = result.key in self._refreshing
            if result.key in self._wanted and result.key not in self._active:
                merged += self._promote(result)
            elif refresh:
                self._fold_in(result)
            self._refreshing.discard(result.key)
            self._ready.pop(0)
            self._pending.discard(result.key)
        return merged

    def _request_refreshes(self) -> None:
        """Reload clean resident chunks another robot saved since (a shared database).

        Only queues loads (the store's poller learnt of the saves; asking it costs no I/O),
        so the mapping thread never waits for the network. Dirty chunks are left
        alone: their next save merges with the other robot's version.
        """
        if self._io is None or self._store is None:
            return
        changed = self._store.changed_elsewhere()
        if not changed:
            return
        busy = self._io.pending_saves() | self._io.unsaved_keys()
        for key in changed:
            if (
                self._active.get(key) is False  # resident and clean
                and key not in self._pending
                and key not in self._refreshing
                and key not in busy
            ):
                self._io.request_load(key, _REFRESH_PRIORITY)
                self._refreshing.add(key)

    def _fold_in(self, result: LoadResult) -> None:
        """Take a reloaded chunk's cells if the chunk is still resident and clean.

        The stored chunk holds every cell this robot saved (a merge keeps the union), so
        writing its cells over the clean chunk loses nothing of ours.
        """
        if result.error is not None or result.cells is None:
            return
        if self._active.get(result.key) is not False:  # gone or written to meanwhile
            return
        if result.source != "disk" or self._store is None or not self._store.adopt(result.key):
            return  # saved since the read (or served from our own snapshot): keep ours
        if len(result.cells):
            self._cell_free.discard(result.key)
            self._map.set_blocks(result.cells.blocks())
        self._counters.folded_chunks += 1

    def _retry_failed_loads(self) -> None:
        """Request again the wanted chunks whose read failed, once their pause is over."""
        if not self._retry_at or self._io is None:
            return
        now = time.monotonic()
        for key, when in list(self._retry_at.items()):
            if key not in self._wanted or key in self._active:
                del self._retry_at[key]
            elif when <= now and key not in self._pending:
                del self._retry_at[key]
                self._io.request_load(key, _REFERENCE_PRIORITY)
                self._pending.add(key)

    def _promote(self, result: LoadResult) -> int:
        key = result.key
        if result.error is not None:
            if isinstance(result.error, ChunkFormatError):
                self._counters.corrupt_chunks += 1
                log.warning(
                    "chunk %s is unreadable (%s); moved to %s, starting it empty",
                    key,
                    result.error,
                    result.quarantined_to,
                )
                self._create_empty(key)
                return 1
            # A transient read error: do not activate (an empty chunk would later be saved
            # over the good file); ask again after a pause while it is still wanted.
            log.error(
                "could not read chunk %s (retrying in %.0f s): %s", key, _RETRY_S, result.error
            )
            self._retry_at[key] = time.monotonic() + _RETRY_S
            return 0
        cells = result.cells if result.cells is not None else ChunkCells.empty()
        if result.source == "disk" and self._store is not None:
            self._store.adopt(key)  # a shared store: later saves merge against these cells
        if len(cells):
            self._map.set_blocks(cells.blocks())
        # A chunk served from a pending or failed save may not be on disk yet.
        self._activate(key, dirty=result.source == "memory")
        self._counters.chunks_loaded += 1
        return 1

    def _chunk_filter(self) -> ChunkFilter:
        """The active chunks as the update kernel's lookup table, kept from scan to scan.

        Built with a margin of the policy's radius plus one around the active chunks, so the
        window can move that far before the table must be built again; in between, keys
        that come or go only set or clear their entry (``_activate``, ``_deactivate``), and
        each update's touched marks are cleared by ``_mark_touched_dirty``.
        """
        if self._table is None:
            keys = np.array(list(self._active) or [self.current_chunk], dtype=np.int64)
            keys = keys.reshape(-1, 3)
            margin = self._policy.radius + 1
            lut_lo = keys.min(axis=0) - margin
            shape = keys.max(axis=0) + margin - lut_lo + 1
            active = np.zeros(tuple(int(x) for x in shape), np.uint8)
            if self._active:
                index = keys - lut_lo
                dirty = np.array(list(self._active.values()), dtype=bool)
                entries = np.where(dirty, _TABLE_DIRTY, _TABLE_CLEAN)
                active[index[:, 0], index[:, 1], index[:, 2]] = entries
            self._table = ChunkFilter(
                voxels_per_chunk=self._coords.voxels_per_chunk,
                offset=self._coords.voxel_offset,
                lut_lo=lut_lo,
                active=active,
            )
        return self._table

    def _activate(self, key: ChunkKey, dirty: bool) -> None:
        """Add ``key`` to the active chunks, and to the update's lookup table."""
        self._set_dirty(key, dirty)

    def _deactivate(self, key: ChunkKey) -> bool:
        """Take ``key`` out of the active chunks and the lookup table; returns its dirty flag."""
        dirty = self._active.pop(key)
        self._set_in_table(key, 0)
        return dirty

    def _set_dirty(self, key: ChunkKey, dirty: bool) -> None:
        """Set the dirty flag of the active chunk ``key``, in the lookup table too."""
        self._active[key] = dirty
        self._set_in_table(key, _TABLE_DIRTY if dirty else _TABLE_CLEAN)

    def _set_in_table_many(self, keys: list[ChunkKey], entry: int) -> None:
        """``_set_in_table`` for each of ``keys``, in arrays (a new face of the window)."""
        if self._table is None or not keys:
            return
        lut_lo, active = self._table.lut_lo, self._table.active
        index = np.array(keys, dtype=np.int64) - lut_lo
        inside = np.all((index >= 0) & (index < active.shape), axis=1)
        index = index[inside]
        active[index[:, 0], index[:, 1], index[:, 2]] = entry
        if entry and not inside.all():
            self._table = None  # outside the table: build it again at the next update

    def _set_in_table(self, key: ChunkKey, entry: int) -> None:
        """Keep the lookup table in step with a key that came, left or changed its flag."""
        if self._table is None:
            return
        lut_lo, active = self._table.lut_lo, self._table.active
        i, j, k = key[0] - int(lut_lo[0]), key[1] - int(lut_lo[1]), key[2] - int(lut_lo[2])
        if 0 <= i < active.shape[0] and 0 <= j < active.shape[1] and 0 <= k < active.shape[2]:
            active[i, j, k] = entry
        elif entry:
            self._table = None  # outside the table: build it again at the next update

    # ------------------------------------------------------------------ queries
    # Every query holds the map lock for reading: safe from any thread while one inserts.
    def is_occupied(self, points: ArrayLike) -> NDArray[np.bool_]:
        """(N,) bool for (N, 3) map-frame points; False where the chunk is not in memory.

        "In memory" covers the active chunks and those deactivated but not yet taken out.
        """
        with self._reading():
            return self._map.is_occupied(points)

    def is_free(self, points: ArrayLike) -> NDArray[np.bool_]:
        """(N,) bool for (N, 3) map-frame points; False where the chunk is not in memory.

        "In memory" covers the active chunks and those deactivated but not yet taken out.
        """
        with self._reading():
            return self._map.is_free(points)

    def is_unknown(self, points: ArrayLike) -> NDArray[np.bool_]:
        """(N,) bool for (N, 3) map-frame points; True where the chunk is not in memory."""
        with self._reading():
            return self._map.is_unknown(points)

    def logodds_at(self, voxels: ArrayLike) -> NDArray[np.int32]:
        """(N,) int32 log-odds of (N, 3) voxels; 0 where unknown or not in memory."""
        with self._reading():
            return self._map.logodds_at(voxels)

    def occupied_voxels(self) -> NDArray[np.int32]:
        """(K, 3) int32 occupied voxels of every chunk in memory (each voxel once)."""
        with self._reading():
            return self._map.occupied_voxels()

    def free_voxels(self) -> NDArray[np.int32]:
        """(K, 3) int32 free voxels of every chunk in memory."""
        with self._reading():
            return self._map.free_voxels()

    def cells(self) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """Every cell in memory: (K, 3) int32 voxels and (K,) int32 log-odds."""
        with self._reading():
            return self._map.cells()

    def chunk_cells(self, key: ChunkKey) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        """Cells of one active chunk: (K, 3) int32 voxels and (K,) int32 log-odds."""
        lo, hi = self._coords.chunk_voxel_bounds(key)
        with self._reading():
            return self._map.grid.take_box(lo, hi, remove=False)

    def stats(self, full: bool = False) -> RollingStats:
        """Counts over all chunks; ``full`` also classifies every cell (O(cells))."""
        with self._reading():
            occupancy = self._map.stats()
            if full and occupancy.has_data:
                voxels, values = self._map.cells()
                occupancy = summarize_cells(
                    occupancy, voxels, values, self._map.options.threshold_logodds
                )
            dirty = sum(self._active.values())
            active = len(self._active)
            pending = len(self._pending)
            evicting = len(self._evicting)
            counters = _Counters(**{f: getattr(self._counters, f) for f in _COUNTER_FIELDS})
            state = self._transitions.state.name
            current = self._transitions.reference_chunk
        io = self._io.stats() if self._io is not None else None
        return RollingStats(
            active_chunks=active,
            dirty_chunks=dirty,
            clean_chunks=active - dirty,
            pending_loads=pending,
            evicting_chunks=evicting,
            pending_saves=len(self._io.pending_saves()) if self._io is not None else 0,
            unsaved_chunks=len(self._io.unsaved_keys()) if self._io is not None else 0,
            dropped_points=counters.dropped_points,
            corrupt_chunks=counters.corrupt_chunks,
            failed_saves=counters.failed_saves,
            chunks_saved=counters.chunks_saved,
            chunks_loaded=counters.chunks_loaded,
            transition_state=state,
            current_chunk=current,
            occupancy=occupancy,
            io=io,
            folded_chunks=counters.folded_chunks,
            idle_chunks_evicted=counters.idle_chunks_evicted,
            idle_chunks_merged=counters.idle_chunks_merged,
        )

    def wait_for_loads(self, timeout_s: float | None = None) -> bool:
        """Block until every requested load finished and merge them (tests, offline tools).

        The mapping loop itself never waits: it merges whatever finished at each insert.

        Returns:
            False if the timeout expired first.
        """
        self._check_open()
        with self._mapping_call():
            done = True
            if self._io is not None:
                done = self._io.wait_for_loads(timeout_s=timeout_s)
            with self._writing():
                self._merge_finished_loads(math.inf)
        return done

    def make_resident(
        self,
        lo_m: ArrayLike,
        hi_m: ArrayLike,
        *,
        wait: bool = True,
        timeout_s: float | None = None,
    ) -> list[ChunkKey]:
        """Load every chunk overlapping the box [lo_m, hi_m] and keep it in memory.

        The chunks stay resident, whatever the loading policy says, until
        :meth:`release_resident`. A planner or a tool can so query a saved area without
        driving there (a reopened map otherwise looks empty until the robot moves).

        Args:
            lo_m: (3,) lower corner of the box, map frame, metres.
            hi_m: (3,) upper corner, metres (each component >= ``lo_m``'s).
            wait: Block until the chunks are loaded.
            timeout_s: Give up waiting after this long (None: no limit).

        Returns:
            The chunks made resident, sorted.

        Raises:
            ValueError: a malformed box, or one of more than ``MAX_RESIDENT_CHUNKS`` chunks.
        """
        self._check_open()
        lo = np.asarray(lo_m, dtype=np.float64).reshape(-1)
        hi = np.asarray(hi_m, dtype=np.float64).reshape(-1)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(np.r_[lo, hi])):
            raise ValueError(f"the box corners must be 3 finite numbers, got {lo_m!r}, {hi_m!r}")
        if np.any(hi < lo):
            raise ValueError(f"the box's upper corner {hi.tolist()} is below {lo.tolist()}")
        c_lo = self._coords.chunk_from_point(lo[None])[0].astype(np.int64)
        c_hi = self._coords.chunk_from_point(hi[None])[0].astype(np.int64)
        count = int(np.prod(c_hi - c_lo + 1))
        if count > MAX_RESIDENT_CHUNKS:
            raise ValueError(
                f"the box covers {count} chunks, more than {MAX_RESIDENT_CHUNKS} fit in memory; "
                "ask for a smaller box"
            )
        keys = [
            (int(x), int(y), int(z))
            for x in range(c_lo[0], c_hi[0] + 1)
            for y in range(c_lo[1], c_hi[1] + 1)
            for z in range(c_lo[2], c_hi[2] + 1)
        ]
        with self._mapping_call():
            with self._writing():
                ctx = self._context(self._coords.chunk_center(self.current_chunk))
                self._pinned.update(keys)
                self._wanted.update(keys)
                self._bring_in_all([(key, _REFERENCE_PRIORITY) for key in keys], ctx)
            if wait and self._io is not None:
                self._io.wait_for_loads(timeout_s=timeout_s)
                with self._writing():
                    self._merge_finished_loads(math.inf)
        return sorted(keys)

    def release_resident(self) -> None:
        """Let the loading policy decide again about chunks made resident on request.

        Chunks the policy does not want leave memory (saved if dirty) at the next
        transition, as any other chunk would.
        """
        with self._mapping_call(), self._writing():
            self._pinned.clear()

    def release_memory(self) -> int:
        """Free what memory can be freed without changing any chunk (no chunk turns dirty).

        Takes every deactivated chunk out of the grid (saving the dirty ones) and shrinks
        the grid's arrays to what its blocks use.

        Returns:
            Bytes of array capacity released.
        """
        self._check_open()
        with self._mapping_call(), self._writing():
            before = self._map.grid.reserved_bytes
            self._drain_evictions(len(self._evicting))
            self._map.grid.shrink_to_fit()
            return max(before - self._map.grid.reserved_bytes, 0)

    # -------------------------------------------------------------- persistence
    def flush(self, timeout_s: float | None = None) -> bool:
        """Save every dirty chunk (they stay in memory, now clean) and wait for the saves.

        Returns:
            True if every save succeeded (always True without I/O).
        """
        self._check_open()
        with deferred_sigint(), self._mapping_call():
            with self._writing():
                self._submit_dirty()
            if self._io is None:
                return True
            self._io.retry_failed_saves()
            ok = self._io.flush(timeout_s)
            for _ in range(_FLUSH_ROUNDS):
                # A load served from a snapshot that was still being saved comes in dirty
                # (it may not have been on disk yet): save it too, so none is left dirty.
                with self._writing():
                    self._merge_finished_loads(math.inf)
                    if not any(self._active.values()):
                        break
                    self._submit_dirty()
                ok = self._io.flush(timeout_s) and ok
        return ok

    def _submit_dirty(self) -> dict[ChunkKey, Exception]:
        """Take every deactivated chunk out, hand every dirty one to the saver.

        Each chunk is marked clean only after its snapshot was handed over. A chunk whose
        snapshot cannot be taken or queued stays dirty; the errors come back by key. The
        caller waits for every save, so a save that waits for the disk here does not count
        as one that slowed mapping (``ChunkIO.flushing``).
        """
        io = self._io
        errors: dict[ChunkKey, Exception] = {}
        with io.flushing() if io is not None else nullcontext():
            self._drain_evictions(len(self._evicting))
            if io is None:
                return errors
            for key in sorted(k for k, dirty in self._active.items() if dirty):
                lo, hi = self._coords.chunk_voxel_bounds(key)
                try:
                    io.submit_save(key, ChunkCells(*self._map.grid.take_box(lo, hi, remove=False)))
                except Exception as err:  # reported by close(); the others are still saved
                    log.error("could not queue the save of chunk %s: %s", key, err)
                    errors[key] = err
                    continue
                self._set_dirty(key, False)
                self._counters.chunks_saved += 1
        return errors

    def close(self) -> None:
        """Save every dirty chunk, wait for all saves and stop the workers (idempotent).

        Always ends (``ChunkIO.close`` gives up on a disk that makes no progress), saves
        what it can, and on the main thread holds back Ctrl-C until it is done.

        Raises:
            UnsavedChunksError: (a ``StorageError``) if some chunks could not be written;
                it names them and says why.
        """
        if self._closed:
            return
        forget_at_exit(self)
        with deferred_sigint():
            if self._idle is not None:
                self._idle.stop()  # joined before the final flush; it never starts again
            with self._writing():
                if self._closed:
                    return
                errors: dict[ChunkKey, Exception] = {}
                try:
                    errors = self._submit_dirty()
                finally:
                    self._closed = True
                    if self._io is not None:
                        self._close_io(errors)
            self._raise_idle_error()

    def save_unsaved(self, folder: Path | str) -> frozenset[ChunkKey]:
        """Write the chunks a failed :meth:`close` kept in memory into a local folder store.

        For a database that went away: after ``close()`` raised
        :class:`~rolling_bonxai.errors.UnsavedChunksError`, this writes those chunks to
        ``folder`` (a :class:`~rolling_bonxai.storage.filesystem.FileChunkStore` with this
        map's geometry); ``rolling-bonxai store copy FOLDER URL --replace`` puts them into the
        database once it is back.

        Args:
            folder: A new or compatible chunk store folder.

        Returns:
            The keys written (empty without I/O or when nothing was left unsaved).

        Raises:
            StorageError: If the folder cannot be written.
        """
        if self._io is None:
            return frozenset()
        from rolling_bonxai.storage.filesystem import FileChunkStore

        keys = sorted(self._io.unsaved_keys() | self._io.pending_saves())
        written: list[ChunkKey] = []
        if not keys:
            return frozenset()
        with FileChunkStore(
            folder, resolution=self._coords.resolution, chunk_size=self._coords.chunk_size
        ) as rescue:
            for key in keys:
                snap = self._io.snapshot(key)
                if snap is None:
                    continue
                rescue.write(key, snap.encoded(self._coords.resolution), self._clock_ns())
                written.append(key)
        log.warning("wrote %d unsaved chunks to %s", len(written), folder)
        return frozenset(written)

    def _close_io(self, errors: dict[ChunkKey, Exception]) -> None:
        """Close the I/O; raise one error naming every chunk that is not on disk."""
        assert self._io is not None
        try:
            self._io.close()
        except UnsavedChunksError as err:
            err.add_note(
                "RollingOccupancyMap.save_unsaved(folder) writes them to a local folder; "
                "'rolling-bonxai store copy FOLDER URL --replace' puts them back later"
            )
            if not errors:
                raise
            keys = err.keys | frozenset(errors)
            queued = "; ".join(f"{k}: {e}" for k, e in sorted(errors.items()))
            raise UnsavedChunksError(f"{err}; not even queued: {queued}", keys) from err
        if errors:
            queued = "; ".join(f"{k}: {e}" for k, e in sorted(errors.items()))
            message = f"{len(errors)} chunk(s) could not be queued for saving: {queued}"
            log.error("%s", message)
            raise UnsavedChunksError(message, frozenset(errors))

    def __del__(self) -> None:
        idle = getattr(self, "_idle", None)
        if idle is not None:
            idle.signal_stop()
        dirty = sum(getattr(self, "_active", {}).values())
        if not getattr(self, "_closed", True) and dirty:
            log.warning(
                "RollingOccupancyMap dropped without close(): %d dirty chunks were not saved; "
                "use it as a context manager or call close()",
                dirty,
            )

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this RollingOccupancyMap is closed")
        self._raise_idle_error()

    def _raise_idle_error(self) -> None:
        """Raise, on the calling (mapping) thread, what ended the idle thread, once.

        The map's state is consistent after any prefix of a chunk's step, so the work is
        taken up again by the next scan (and by the idle thread, which starts again).
        """
        error = self._idle.take_error() if self._idle is not None else None
        if error is not None:
            error.add_note(
                "raised by the idle-maintenance thread between two map calls; nothing was "
                "lost, the next call resumes the work (rolling.asyncio.idle_maintenance: "
                "false turns the thread off)"
            )
            raise error


def _search_radius(policy: LoadingPolicy, current: ChunkKey) -> int:
    """Chebyshev radius around ``current`` that covers everything ``policy`` wants.

    The planar policy's z band can lie away from the robot; the search reaches it but is
    capped at ``_MAX_SEARCH_RADIUS`` chunks (a robot far outside its band maps nothing).
    """
    if isinstance(policy, PlanarNeighborhoodPolicy):
        z_lo, z_hi = policy.z_range(current[2])
        reach = max(abs(z_lo - current[2]), abs(z_hi - current[2]))
        return min(max(policy.radius, reach), _MAX_SEARCH_RADIUS)
    return policy.radius
