"""The one mapping loop: a source's items through the server core, outputs to sinks.

Every front end runs this loop: the simulated drive, PCD folders, bags (and the live node
runs the same server core per cloud). It never prints or exits: progress goes to callbacks, a
stop request comes in through ``should_stop`` (polled between items, so a stop never lands
inside a map update) and the figures come back as a :class:`RunSummary`.
"""

from __future__ import annotations

import logging
import os
import resource
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from rolling_bonxai.errors import RollingBonxaiError
from rolling_bonxai.pipeline.outputs import Output
from rolling_bonxai.pipeline.server import CloudResult, ServerCore
from rolling_bonxai.pipeline.source import BadItem, Frame, Source, TfItem
from rolling_bonxai.types import ChunkKey

__all__ = [
    "BadCloudError",
    "Notify",
    "OnScan",
    "OutputSink",
    "RunSummary",
    "ScanReport",
    "ShouldStop",
    "current_rss_bytes",
    "never_stop",
    "no_notes",
    "peak_rss_bytes",
    "run_mapping",
]

log = logging.getLogger(__name__)

Notify = Callable[[str], None]
OnScan = Callable[["ScanReport"], None]
OnCloud = Callable[[Frame, CloudResult], None]
ShouldStop = Callable[[], bool]


class BadCloudError(RollingBonxaiError):
    """A cloud could not be read and ``skip_bad`` was off."""


class OutputSink(Protocol):
    """Receives the server's outputs (a bag recorder, a viewer)."""

    def write_outputs(self, core: ServerCore, outputs: list[Output], now_ns: int) -> None:
        """Take the outputs that fell due at ``now_ns`` (the core is there to pull more)."""
        ...

    def finish(self, core: ServerCore, now_ns: int) -> None:
        """The run is over (the map is still open): write a final snapshot if wanted."""
        ...


def no_notes(_: str) -> None:
    """The default ``notify``: drop the message."""


def never_stop() -> bool:
    """The default ``should_stop``: never."""
    return False


def peak_rss_bytes() -> int:
    """Peak resident set size of this process, bytes (``getrusage``'s ``ru_maxrss``)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak) if sys.platform == "darwin" else int(peak) * 1024


def current_rss_bytes() -> int:
    """Current resident set size, bytes (``/proc/self/statm``; the peak where unavailable)."""
    try:
        with Path("/proc/self/statm").open("rb") as f:
            fields = f.read().split()
        return int(fields[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return peak_rss_bytes()


@dataclass(frozen=True, slots=True)
class ScanReport:
    """Progress after one cloud (handed to ``on_scan``).

    Attributes:
        scan: Clouds mapped so far (1-based).
        total_scans: Clouds the source will yield (None when unknown).
        distance_m: Distance the sensor travelled so far, metres.
        total_distance_m: Distance planned, metres (None when unknown).
        points: Points inserted so far.
        points_per_s: Points per second of insert time so far.
        insert_ms: Duration of this cloud's insert, milliseconds.
        active_chunks: Chunks in memory.
        pending_saves: Saves in flight.
    """

    scan: int
    total_scans: int | None
    distance_m: float
    total_distance_m: float | None
    points: int
    points_per_s: float
    insert_ms: float
    active_chunks: int
    pending_saves: int


@dataclass(slots=True)
class RunSummary:
    """Figures of one mapping run; ``summary.json`` holds ``asdict`` of it.

    ``scans`` counts clouds mapped; ``clouds`` counts every cloud read (mapped, TF failures
    and unreadable ones); the ``points_*`` fields split the points read by what became of them.
    ``disk_waits`` counts the saves that waited for the disk because the chunks waiting for it
    were over ``rolling.asyncio.save_backlog_limit_mib``, ``disk_wait_s`` the seconds they
    waited.
    """

    scans: int = 0
    clouds: int = 0
    distance_m: float = 0.0
    points: int = 0
    points_nonfinite: int = 0
    points_outside_z: int = 0
    tf_failures: int = 0
    bad_clouds: int = 0
    wall_s: float = 0.0
    insert_s: float = 0.0
    points_per_s: float = 0.0
    mean_insert_ms: float = 0.0
    worst_insert_ms: float = 0.0
    chunks_saved: int = 0
    chunks_loaded: int = 0
    chunks_on_disk: int = 0
    bytes_written: int = 0
    bytes_read: int = 0
    save_mb_per_s: float = 0.0
    load_mb_per_s: float = 0.0
    disk_waits: int = 0
    disk_wait_s: float = 0.0
    peak_rss_bytes: int = 0
    map_memory_bytes: int = 0
    peak_map_memory_bytes: int = 0
    dropped_points: int = 0
    corrupt_chunks: int = 0
    quarantined_files: int = 0
    failed_saves: int = 0
    interrupted: bool = False
    store: str = ""
    touched_chunks: list[ChunkKey] = field(default_factory=list)


class Recorder:
    """Per-cloud figures of a run and the set of chunks it changed."""

    def __init__(self, touched_file: Path | None = None) -> None:
        self.started = time.perf_counter()
        self.insert_s: list[float] = []
        self.points = 0
        self.distance_m: list[float] = []
        self.map_memory: list[int] = []
        self.rss: list[int] = []
        self.touched: set[ChunkKey] = set()
        self._last_origin: np.ndarray | None = None
        self._travelled = 0.0
        self._touched_file = touched_file.open("w", encoding="ascii") if touched_file else None

    def record(self, core: ServerCore, result: CloudResult) -> None:
        """Account for one mapped cloud."""
        update = result.update
        pose = result.map_from_sensor
        if update is None or pose is None:
            return
        origin = pose[:3, 3]
        if self._last_origin is not None:
            self._travelled += float(np.linalg.norm(origin - self._last_origin))
        self._last_origin = origin.copy()
        rm = core.map
        self.insert_s.append(update.duration_s)
        self.points += update.points_in
        self.distance_m.append(self._travelled)
        self.map_memory.append(int(rm.stats().occupancy.total_memory_bytes))
        self.rss.append(current_rss_bytes())
        new = [k for k in rm.dirty_chunks() if k not in self.touched]
        if new:
            self.touched.update(new)
            if self._touched_file is not None:
                self._touched_file.writelines(f"{x} {y} {z}\n" for x, y, z in new)
                self._touched_file.flush()

    def report(
        self, core: ServerCore, total_scans: int | None, total_distance_m: float | None
    ) -> ScanReport:
        """Progress so far."""
        stats = core.map.stats()
        busy = sum(self.insert_s)
        return ScanReport(
            scan=len(self.insert_s),
            total_scans=total_scans,
            distance_m=self.distance_m[-1] if self.distance_m else 0.0,
            total_distance_m=total_distance_m,
            points=self.points,
            points_per_s=self.points / busy if busy > 0 else 0.0,
            insert_ms=self.insert_s[-1] * 1e3 if self.insert_s else 0.0,
            active_chunks=stats.active_chunks,
            pending_saves=stats.pending_saves,
        )

    def close(self) -> None:
        """Close the touched-chunks file."""
        if self._touched_file is not None:
            self._touched_file.close()
            self._touched_file = None

    def summary(self, core: ServerCore, interrupted: bool) -> RunSummary:
        """Figures after the core was closed (every save done)."""
        rm = core.map
        stats = rm.stats()
        io = stats.io
        counters = core.counters
        busy = float(sum(self.insert_s))
        store = rm.store
        out = RunSummary(
            scans=len(self.insert_s),
            clouds=counters.clouds,
            distance_m=self.distance_m[-1] if self.distance_m else 0.0,
            points=counters.points,
            points_nonfinite=counters.points_nonfinite,
            points_outside_z=counters.points_outside_z,
            tf_failures=counters.tf_failures,
            bad_clouds=counters.bad_clouds,
            wall_s=time.perf_counter() - self.started,
            insert_s=busy,
            points_per_s=self.points / busy if busy > 0 else 0.0,
            mean_insert_ms=1e3 * busy / len(self.insert_s) if self.insert_s else 0.0,
            worst_insert_ms=1e3 * max(self.insert_s) if self.insert_s else 0.0,
            chunks_saved=stats.chunks_saved,
            chunks_loaded=stats.chunks_loaded,
            chunks_on_disk=len(store.keys()) if store is not None else 0,
            peak_rss_bytes=peak_rss_bytes(),
            map_memory_bytes=self.map_memory[-1] if self.map_memory else 0,
            peak_map_memory_bytes=max(self.map_memory, default=0),
            dropped_points=stats.dropped_points,
            corrupt_chunks=stats.corrupt_chunks,
            failed_saves=stats.failed_saves,
            interrupted=interrupted,
            store=store.location if store is not None else "",
            touched_chunks=sorted(self.touched),
        )
        if io is not None:
            out.bytes_written = io.bytes_written
            out.bytes_read = io.bytes_read
            out.quarantined_files = io.quarantined
            out.save_mb_per_s = _mb_per_s(io.bytes_written, io.save_seconds)
            out.load_mb_per_s = _mb_per_s(io.bytes_read, io.load_seconds)
            out.disk_waits = io.save_waits
            out.disk_wait_s = io.save_wait_seconds
        return out


def _mb_per_s(n_bytes: int, seconds: float) -> float:
    return n_bytes / 1e6 / seconds if seconds > 0 else 0.0


def run_mapping(
    source: Source,
    core: ServerCore,
    *,
    recorder: Recorder | None = None,
    sinks: Iterable[OutputSink] = (),
    skip_bad: bool = False,
    total_distance_m: float | None = None,
    on_scan: OnScan | None = None,
    on_cloud: OnCloud | None = None,
    notify: Notify = no_notes,
    should_stop: ShouldStop = never_stop,
) -> tuple[RunSummary, Recorder]:
    """Feed every item of ``source`` to ``core``, then close the core (saving every chunk).

    Args:
        source: Frames and TF items in time order.
        core: The server core (its map is closed at the end, also on errors).
        recorder: Collects per-cloud figures (a new one by default).
        sinks: Receive the outputs that fall due at each cloud's stamp.
        skip_bad: Count an unreadable cloud and go on, instead of stopping with an error.
        total_distance_m: Planned distance for the progress report, metres (if known).
        on_scan: Called after every mapped cloud with the progress so far.
        on_cloud: Called after every cloud with its result (mapped or not).
        notify: One-line messages for the user (TF failures, the window warning).
        should_stop: Polled between items; True stops cleanly (everything is saved).

    Returns:
        The run's figures and the recorder (for pictures).

    Raises:
        BadCloudError: an unreadable cloud without ``skip_bad`` (the map is still closed).
    """
    recorder = recorder if recorder is not None else Recorder()
    sink_list = list(sinks)
    interrupted = False
    warned_window = False
    tf_warned = 0
    last_stamp_ns = 0
    try:
        with core:
            for item in source:
                if should_stop():
                    interrupted = True
                    break
                if isinstance(item, TfItem):
                    core.on_tf_message(item.message, static=item.static)
                    continue
                if isinstance(item, BadItem):
                    if not skip_bad:
                        raise BadCloudError(
                            f"cloud {item.index} (stamp {item.stamp_ns} ns) is unreadable: "
                            f"{item.reason}; pass --skip-bad to count it and go on"
                        )
                    core.on_bad_cloud(item.reason)
                    notify(f"skipped unreadable cloud {item.index}: {item.reason}")
                    continue
                result = core.on_frame(item)
                if result.status == "tf_failed" and tf_warned < 5:
                    tf_warned += 1
                    notify(f"cloud {item.index}: no transform, skipped ({result.message})")
                if result.status == "mapped":
                    recorder.record(core, result)
                    if not warned_window:
                        warned_window = True
                        _warn_window(core, result, notify)
                        _warn_height_band(core, result, notify)
                    if on_scan is not None:
                        on_scan(recorder.report(core, source.total_frames, total_distance_m))
                if on_cloud is not None:
                    on_cloud(item, result)
                last_stamp_ns = item.stamp_ns
                if sink_list:
                    due = core.outputs_due(item.stamp_ns)
                    for sink in sink_list:
                        sink.write_outputs(core, due, item.stamp_ns)
            for sink in sink_list:
                sink.finish(core, last_stamp_ns)
            if interrupted:
                notify(f"stopping after {len(recorder.insert_s)} scans: saving every chunk")
    finally:
        recorder.close()
    return recorder.summary(core, interrupted), recorder


_MOSTLY_OUTSIDE_Z = 0.5  # share of a first cloud outside the height band worth a warning


def _warn_height_band(core: ServerCore, result: CloudResult, notify: Notify) -> None:
    """Say so when most of the first cloud lies outside the height band (map frame).

    A band written for the sensor's frame, or with its bounds the wrong way round in
    sign, leaves an empty map and nothing but a count in the summary to show for it.
    """
    update = result.update
    if update is None or update.points_in == 0:
        return
    share = update.points_outside_z / update.points_in
    if share < _MOSTLY_OUTSIDE_Z:
        return
    occupancy = core.params.occupancy
    notify(
        f"warning: {share:.0%} of the first cloud's points lie outside the height band "
        f"occupancy.occupancy_min_z .. occupancy_max_z ({occupancy.occupancy_min_z:g} .. "
        f"{occupancy.occupancy_max_z:g} m, map frame {core.params.frame_id}) and are "
        "ignored: check the band"
    )


def _warn_window(core: ServerCore, result: CloudResult, notify: Notify) -> None:
    """Say so when the first cloud reaches beyond the in-memory window."""
    update = result.update
    if update is None or update.dropped_points == 0 or update.points_in == 0:
        return
    params = core.params
    rolling = params.rolling
    share = update.dropped_points / update.points_in
    notify(
        f"warning: {share:.0%} of the first cloud's points end outside the in-memory window "
        f"(radius {rolling.loading_policy.radius} x {rolling.coordinate_system.chunk_size:g} m "
        f"chunks, max_range {params.sensor_model.max_range:g} m) and are dropped (their rays "
        "still carve free space); raise rolling.loading_policy.*.radius or chunk_size to keep them"
    )
