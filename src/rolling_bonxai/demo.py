"""The logic behind the CLI's mapping runs: the simulated city demo and PCD replay.

Everything here is library code: it never prints, never exits and never installs signal
handlers. Progress and notes go to callbacks, a stop request comes in through
``should_stop`` (checked between scans, so a stop never lands inside a map update), and the
results come back as dataclasses that the CLI renders.

* :func:`run_demo` flies a simulated spinning lidar through :func:`rolling_bonxai.sim.city_world`
  with disk persistence on, writes pictures and ``summary.json``, then reopens the saved map
  and checks that an area mapped early comes back bit-identical (the *revisit check*).
* :func:`run_replay` maps a folder of PCD keyframes with KITTI poses
  (:class:`rolling_bonxai.adapters.ScanDataset`).
* the read-only folder tools (inspect, export) are in :mod:`rolling_bonxai.folder_tools`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import resource
import shutil
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.config import RollingParams
from rolling_bonxai.errors import ChunkFormatError, RollingBonxaiError
from rolling_bonxai.folder_tools import chunk_files
from rolling_bonxai.types import ChunkKey

__all__ = [
    "DEMO_MARKER",
    "DemoConfig",
    "DemoResult",
    "ReplayConfig",
    "RevisitResult",
    "RunSummary",
    "ScanReport",
    "demo_params",
    "prepare_demo_output",
    "run_demo",
    "run_replay",
]

log = logging.getLogger(__name__)

DEMO_MARKER: Final = ".rolling-bonxai-demo"
"""File that marks a folder as a demo output (the demo only ever wipes such folders)."""

_DEMO_FILES: Final = ("summary.json", "map.png", "memory.png", "touched_chunks.txt")
_KEY_RE: Final = re.compile(r"^(-?(?:0|[1-9][0-9]*))_(-?(?:0|[1-9][0-9]*))_(-?(?:0|[1-9][0-9]*))$")
_QUARANTINE_DIR: Final = "_quarantine"
_MAP_BIN_M: Final = 0.5  # cell of the top-down picture, metres

Notify = Callable[[str], None]
OnScan = Callable[["ScanReport"], None]
ShouldStop = Callable[[], bool]


def _ignore(_: str) -> None:
    return None


def _never() -> bool:
    return False


# --------------------------------------------------------------------------------------------
# process memory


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


# --------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True, slots=True)
class ScanReport:
    """Progress after one scan (handed to ``on_scan``).

    Attributes:
        scan: Scans done so far (1-based).
        total_scans: Scans planned.
        distance_m: Distance travelled so far, metres.
        total_distance_m: Distance planned, metres.
        points: Points inserted so far.
        points_per_s: Points per second of insert time so far.
        insert_ms: Duration of this scan's insert, milliseconds.
        active_chunks: Chunks in memory.
        pending_saves: Saves in flight.
    """

    scan: int
    total_scans: int
    distance_m: float
    total_distance_m: float
    points: int
    points_per_s: float
    insert_ms: float
    active_chunks: int
    pending_saves: int


@dataclass(slots=True)
class RevisitResult:
    """Outcome of reloading an early area from disk and comparing it with the first run.

    Attributes:
        chunks: Chunk keys of the area (the start chunk and its horizontal neighbours).
        occupied_expected: Occupied voxels the first run had there.
        occupied_identical: Of those, voxels occupied again after the reload.
        occupied_extra: Voxels occupied after the reload that the first run did not have.
        cells_expected: Cells (any state) the first run had there.
        cells_identical: Cells with the same voxel and the same log-odds after the reload.
        cells_extra: Cells after the reload that the first run did not have.
        wait_s: Time waiting for the loads, seconds.
        passed: Everything identical (and nothing extra).
    """

    chunks: list[ChunkKey]
    occupied_expected: int
    occupied_identical: int
    occupied_extra: int
    cells_expected: int
    cells_identical: int
    cells_extra: int
    wait_s: float
    passed: bool


@dataclass(slots=True)
class RunSummary:
    """Figures of one mapping run (demo or replay); ``summary.json`` holds ``asdict`` of it."""

    scans: int = 0
    distance_m: float = 0.0
    points: int = 0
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


@dataclass(slots=True)
class DemoResult:
    """What :func:`run_demo` produced.

    Attributes:
        summary: The run's figures.
        revisit: The revisit check, or None when skipped (interrupted or disabled).
        pictures: PNG files written.
        notes: One-line remarks (e.g. pictures skipped because matplotlib is missing).
        summary_path: Where ``summary.json`` was written.
    """

    summary: RunSummary
    revisit: RevisitResult | None
    pictures: list[Path]
    notes: list[str]
    summary_path: Path

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (what ``summary.json`` holds)."""
        doc: dict[str, Any] = asdict(self.summary)
        doc["touched_chunks"] = [list(k) for k in self.summary.touched_chunks]
        doc["revisit"] = None if self.revisit is None else asdict(self.revisit)
        if self.revisit is not None:
            doc["revisit"]["chunks"] = [list(k) for k in self.revisit.chunks]
        doc["pictures"] = [str(p) for p in self.pictures]
        doc["notes"] = list(self.notes)
        return doc


# --------------------------------------------------------------------------------------------
# the run loop shared by demo and replay


class _Recorder:
    """Accumulates per-scan figures and the set of chunks the run changed."""

    def __init__(self, touched_file: Path | None) -> None:
        self.started = time.perf_counter()
        self.insert_s: list[float] = []
        self.points = 0
        self.distance_m: list[float] = []
        self.map_memory: list[int] = []
        self.rss: list[int] = []
        self.touched: set[ChunkKey] = set()
        self._touched_file = touched_file.open("w", encoding="ascii") if touched_file else None

    def record(self, rm: Any, n_points: int, insert_s: float, distance_m: float) -> None:
        self.insert_s.append(insert_s)
        self.points += n_points
        self.distance_m.append(distance_m)
        self.map_memory.append(int(rm.stats().occupancy.total_memory_bytes))
        self.rss.append(current_rss_bytes())
        new = [k for k in rm.dirty_chunks() if k not in self.touched]
        if new:
            self.touched.update(new)
            if self._touched_file is not None:
                self._touched_file.writelines(f"{x} {y} {z}\n" for x, y, z in new)
                self._touched_file.flush()

    def report(self, rm: Any, total_scans: int, total_distance_m: float) -> ScanReport:
        stats = rm.stats()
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
        if self._touched_file is not None:
            self._touched_file.close()
            self._touched_file = None

    def summary(self, rm: Any, interrupted: bool) -> RunSummary:
        """Figures after ``rm`` was closed (every save done)."""
        stats = rm.stats()
        io = stats.io
        busy = float(sum(self.insert_s))
        store = rm.store
        out = RunSummary(
            scans=len(self.insert_s),
            distance_m=self.distance_m[-1] if self.distance_m else 0.0,
            points=self.points,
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
            store=str(store.root) if store is not None else "",
            touched_chunks=sorted(self.touched),
        )
        if io is not None:
            out.bytes_written = io.bytes_written
            out.bytes_read = io.bytes_read
            out.quarantined_files = io.quarantined
            out.save_mb_per_s = _mb_per_s(io.bytes_written, io.save_seconds)
            out.load_mb_per_s = _mb_per_s(io.bytes_read, io.load_seconds)
        return out


def _mb_per_s(n_bytes: int, seconds: float) -> float:
    return n_bytes / 1e6 / seconds if seconds > 0 else 0.0


# --------------------------------------------------------------------------------------------
# demo


@dataclass(frozen=True, slots=True)
class DemoConfig:
    """Settings of :func:`run_demo` (the CLI's ``demo`` options).

    Attributes:
        out_dir: Output folder; the chunk store is ``<out_dir>/chunks``.
        resolution_m: Voxel edge, metres.
        chunk_size_m: Chunk edge, metres (a whole number of voxels).
        radius: Neighbourhood radius, chunks (Chebyshev).
        rows: Lidar beams (vertical).
        cols: Lidar azimuth steps per revolution.
        max_range_m: Lidar and mapping range, metres.
        step_m: Distance between scans, metres.
        lap_m: Minimum lap length of the city loop, metres (100 m overlap is added).
        distance_m: Stop after this many metres (None: the whole path).
        max_scans: Stop after this many scans (None: no limit).
        seed: City generator seed.
        load_threads: Chunk load workers.
        save_threads: Chunk save workers.
        pictures: Write ``map.png`` and ``memory.png``.
        revisit_check: Reload the map and compare the start area.
    """

    out_dir: Path = Path("rolling_bonxai_demo")
    resolution_m: float = 0.2
    chunk_size_m: float = 8.0
    radius: int = 2
    rows: int = 16
    cols: int = 512
    max_range_m: float = 30.0
    step_m: float = 1.5
    lap_m: float = 1000.0
    distance_m: float | None = None
    max_scans: int | None = None
    seed: int = 0
    load_threads: int = 2
    save_threads: int = 2
    pictures: bool = True
    revisit_check: bool = True

    def __post_init__(self) -> None:
        if self.rows < 1 or self.cols < 1:
            raise ValueError(f"rows and cols must be >= 1, got {self.rows}x{self.cols}")
        if not (math.isfinite(self.step_m) and self.step_m > 0):
            raise ValueError(f"step_m must be > 0, got {self.step_m}")
        if self.distance_m is not None and not self.distance_m > 0:
            raise ValueError(f"distance_m must be > 0, got {self.distance_m}")
        if self.max_scans is not None and self.max_scans < 1:
            raise ValueError(f"max_scans must be >= 1, got {self.max_scans}")

    @property
    def store_dir(self) -> Path:
        """``<out_dir>/chunks``."""
        return self.out_dir / "chunks"


def demo_params(config: DemoConfig) -> RollingParams:
    """The map parameters of a demo run (disk persistence on, into ``config.store_dir``).

    Raises:
        ConfigError: if the resolution / chunk size / radius are invalid.
    """
    return RollingParams().with_overrides(
        **{
            "occupancy.resolution": config.resolution_m,
            "sensor_model.max_range": config.max_range_m,
            "rolling.coordinate_system.chunk_size": config.chunk_size_m,
            "rolling.loading_policy.name": "neighbourhood",
            "rolling.loading_policy.neighborhood.radius": config.radius,
            "rolling.storage.full_save_folder_path": str(config.store_dir),
            "rolling.asyncio.enable_io": True,
            "rolling.asyncio.num_load_threads": config.load_threads,
            "rolling.asyncio.num_save_threads": config.save_threads,
        }
    )


def prepare_demo_output(out_dir: Path) -> list[Path]:
    """Check that ``out_dir`` may be used by the demo; list what a run would remove.

    A folder is usable when it does not exist, is empty, or holds the :data:`DEMO_MARKER`
    file a previous demo wrote.

    Returns:
        The previous demo's files and folders that :func:`run_demo` will delete.

    Raises:
        RollingBonxaiError: if the folder holds something that is not a demo output.
    """
    if out_dir.exists() and not out_dir.is_dir():
        raise RollingBonxaiError(f"{out_dir} is a file, not a folder: choose another --out")
    if not out_dir.exists() or not any(out_dir.iterdir()):
        return []
    if not (out_dir / DEMO_MARKER).is_file():
        raise RollingBonxaiError(
            f"refusing to wipe {out_dir}: it is not empty and does not look like a previous "
            f"demo output (no {DEMO_MARKER} file); choose another --out or remove it yourself"
        )
    names = ("chunks", *_DEMO_FILES)
    return [out_dir / n for n in names if (out_dir / n).exists()]


def _wipe(paths: Iterable[Path]) -> None:
    for path in paths:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()


def run_demo(
    config: DemoConfig,
    *,
    on_scan: OnScan | None = None,
    notify: Notify = _ignore,
    should_stop: ShouldStop = _never,
) -> DemoResult:
    """Fly a simulated lidar through a city with persistence on, then check a revisit.

    Args:
        config: What to simulate and where to write.
        on_scan: Called after every scan with the progress so far.
        notify: Receives one-line messages meant for the user (wiping, phases, notes).
        should_stop: Polled between scans; when it returns True the run stops cleanly (the
            map is closed, so every dirty chunk is saved) and the result is marked
            ``interrupted`` (no pictures, no revisit check).

    Returns:
        The figures, the revisit check and the files written.

    Raises:
        RollingBonxaiError: a refused output folder, bad parameters, storage failures.
    """
    from rolling_bonxai import sim
    from rolling_bonxai.grid import warmup
    from rolling_bonxai.rolling_map import RollingOccupancyMap

    params = demo_params(config)
    stale = prepare_demo_output(config.out_dir)
    if stale:
        names = ", ".join(p.name for p in stale)
        notify(f"removing the previous demo output in {config.out_dir}: {names}")
        _wipe(stale)
    config.out_dir.mkdir(parents=True, exist_ok=True)
    (config.out_dir / DEMO_MARKER).write_text("rolling-bonxai demo output\n", encoding="ascii")

    notify("compiling kernels (cached after the first run) and building the city")
    warmup()
    sim.warmup()
    world = sim.city_world(seed=config.seed)
    path = sim.city_path(world, length_m=config.lap_m, step_m=config.step_m)
    poses, distances = path.world_from_sensor, path.distance_m
    n_scans = len(distances)
    if config.distance_m is not None:
        n_scans = max(1, int(np.searchsorted(distances, config.distance_m, side="right")))
    if config.max_scans is not None:
        n_scans = min(n_scans, config.max_scans)
    poses, distances = poses[:n_scans], distances[:n_scans]
    notify(
        f"flying {float(distances[-1]):.0f} m ({n_scans} scans of {config.rows}x{config.cols} "
        f"beams, {config.max_range_m:g} m range) through a {world.primitive_count}-object city; "
        f"chunks are saved to {config.store_dir}"
    )

    recorder = _Recorder(config.out_dir / "touched_chunks.txt")
    snapshots: dict[ChunkKey, tuple[NDArray[np.int32], NDArray[np.int32]]] = {}
    interrupted = False
    try:
        with RollingOccupancyMap(params) as rm:
            start_key = _key(rm.coordinate_system.chunk_from_point(poses[0][:3, 3]))
            region = [(start_key[0] + dx, start_key[1] + dy, start_key[2])
                      for dx in (-1, 0, 1) for dy in (-1, 0, 1)]  # fmt: skip
            for i in range(n_scans):
                if should_stop():
                    interrupted = True
                    break
                pose = poses[i]
                points = sim.spinning_lidar(
                    world, pose, rows=config.rows, cols=config.cols, max_range_m=config.max_range_m
                )
                update = rm.insert_point_cloud(points, pose[:3, 3])
                recorder.record(rm, points.shape[0], update.duration_s, float(distances[i]))
                _snapshot_region(rm, region, snapshots)
                if on_scan is not None:
                    on_scan(recorder.report(rm, n_scans, float(distances[-1])))
            if interrupted:
                notify("stopping: saving every chunk in memory")
    finally:
        recorder.close()
    summary = recorder.summary(rm, interrupted)
    result = DemoResult(summary, None, [], [], config.out_dir / "summary.json")
    if not interrupted:
        positions = poses[: summary.scans, :3, 3]
        if config.pictures:
            _draw_pictures(config, params, positions, recorder, result, notify)
        if config.revisit_check and not should_stop():
            notify("revisit check: reopening the saved map and driving back to the start")
            result.revisit = _revisit(params, positions, region, snapshots, should_stop)
        if should_stop():
            summary.interrupted = True
    _write_json(result.summary_path, result.to_json())
    return result


def _key(chunk: NDArray[Any]) -> ChunkKey:
    flat = np.asarray(chunk).reshape(-1)
    return (int(flat[0]), int(flat[1]), int(flat[2]))


def _snapshot_region(
    rm: Any,
    region: list[ChunkKey],
    snapshots: dict[ChunkKey, tuple[NDArray[np.int32], NDArray[np.int32]]],
) -> None:
    """Remember the cells of each changed region chunk (the last one is what gets saved)."""
    dirty = set(rm.dirty_chunks())
    for key in region:
        if key in dirty:
            snapshots[key] = rm.chunk_cells(key)


def _sorted_cells(
    voxels: NDArray[np.int32], logodds: NDArray[np.int32]
) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    order = np.lexsort((voxels[:, 2], voxels[:, 1], voxels[:, 0]))
    return voxels[order], logodds[order]


def _revisit(
    params: RollingParams,
    positions: NDArray[np.float64],
    region: list[ChunkKey],
    snapshots: dict[ChunkKey, tuple[NDArray[np.int32], NDArray[np.int32]]],
    should_stop: ShouldStop,
    timeout_s: float = 60.0,
) -> RevisitResult:
    """Reopen the store, move from the last pose back to the start, compare the region."""
    from rolling_bonxai.rolling_map import RollingOccupancyMap, occupancy_options

    threshold = occupancy_options(params).threshold_logodds
    empty = np.zeros((0, 3), dtype=np.float64)
    started = time.perf_counter()
    with RollingOccupancyMap(params) as rm:
        rm.insert_point_cloud(empty, positions[-1])  # where the first run stopped
        rm.insert_point_cloud(empty, positions[0])  # a jump: the window moves at once
        while time.perf_counter() - started < timeout_s and not should_stop():
            active = set(rm.active_chunks())
            if all(k in active for k in region):
                break
            time.sleep(0.01)
            rm.insert_point_cloud(empty, positions[0])
        wait_s = time.perf_counter() - started
        reloaded = {k: rm.chunk_cells(k) for k in region if k in set(rm.active_chunks())}
    occ_expected = occ_same = occ_extra = cells_expected = cells_same = cells_extra = 0
    for key in region:
        zero = (np.zeros((0, 3), np.int32), np.zeros(0, np.int32))
        ev, el = _sorted_cells(*snapshots.get(key, zero))
        got = reloaded.get(key)
        if got is None:
            cells_expected += ev.shape[0]
            occ_expected += int(np.count_nonzero(el > threshold))
            continue
        gv, gl = _sorted_cells(*got)
        exp_occ = {tuple(v) for v in ev[el > threshold].tolist()}
        got_occ = {tuple(v) for v in gv[gl > threshold].tolist()}
        occ_expected += len(exp_occ)
        occ_same += len(exp_occ & got_occ)
        occ_extra += len(got_occ - exp_occ)
        cells_expected += ev.shape[0]
        if ev.shape == gv.shape and np.array_equal(ev, gv):
            cells_same += int(np.count_nonzero(el == gl))
        else:
            exp_cells = dict(zip(map(tuple, ev.tolist()), el.tolist(), strict=True))
            got_cells = dict(zip(map(tuple, gv.tolist()), gl.tolist(), strict=True))
            cells_same += sum(1 for v, lo in exp_cells.items() if got_cells.get(v) == lo)
            cells_extra += len(got_cells.keys() - exp_cells.keys())
    passed = (
        occ_same == occ_expected
        and occ_extra == 0
        and cells_same == cells_expected
        and cells_extra == 0
        and len(reloaded) == len(region)
    )
    return RevisitResult(
        chunks=list(region),
        occupied_expected=occ_expected,
        occupied_identical=occ_same,
        occupied_extra=occ_extra,
        cells_expected=cells_expected,
        cells_identical=cells_same,
        cells_extra=cells_extra,
        wait_s=wait_s,
        passed=passed,
    )


def _draw_pictures(
    config: DemoConfig,
    params: RollingParams,
    positions: NDArray[np.float64],
    recorder: _Recorder,
    result: DemoResult,
    notify: Notify,
) -> None:
    from rolling_bonxai import plots
    from rolling_bonxai.rolling_map import occupancy_options

    try:
        plots.require_matplotlib()
    except plots.MissingExtraError as err:
        result.notes.append(f"pictures skipped: {err}")
        notify(f"pictures skipped: {err}")
        return
    notify("drawing the saved map (reading every chunk file back)")
    threshold = occupancy_options(params).threshold_logodds
    heat, extent, unreadable = _top_down_histogram(config.store_dir, threshold)
    if unreadable:
        result.notes.append(f"{unreadable} chunk files could not be read for the picture")
    map_png = config.out_dir / "map.png"
    plots.plot_saved_map(
        heat,
        extent,
        positions[:, :2],
        config.chunk_size_m,
        map_png,
        title=f"saved map: occupied voxels per {_MAP_BIN_M:g} m column",
    )
    memory_png = config.out_dir / "memory.png"
    plots.plot_memory(
        np.asarray(recorder.distance_m),
        np.asarray(recorder.map_memory),
        np.asarray(recorder.rss),
        memory_png,
    )
    result.pictures.extend([map_png, memory_png])


def _top_down_histogram(
    store_dir: Path, threshold_logodds: int
) -> tuple[NDArray[np.int64], tuple[float, float, float, float], int]:
    """Occupied voxels per x, y column of every saved chunk.

    Returns:
        (H, W) counts (row = y), the (x0, x1, y0, y1) extent in metres, unreadable files.
    """
    from rolling_bonxai.grid.bonxai_format import decode_cells

    xy: list[NDArray[np.int64]] = []
    unreadable = 0
    resolution = 0.0
    for _, chunk_file in chunk_files(store_dir):
        try:
            cells = decode_cells(chunk_file.read_bytes(), source=str(chunk_file))
        except (OSError, ChunkFormatError) as err:
            log.warning("cannot read %s: %s", chunk_file, err)
            unreadable += 1
            continue
        resolution = cells.resolution
        occ = cells.voxels[cells.logodds > threshold_logodds]
        if occ.shape[0]:
            centres = (occ[:, :2].astype(np.float64) + 0.5) * resolution
            xy.append(np.floor(centres / _MAP_BIN_M).astype(np.int64))
    if not xy:
        return np.zeros((1, 1), np.int64), (0.0, 1.0, 0.0, 1.0), unreadable
    bins = np.concatenate(xy)
    lo = bins.min(axis=0)
    hi = bins.max(axis=0) + 1
    shape = (int(hi[1] - lo[1]), int(hi[0] - lo[0]))
    flat = (bins[:, 1] - lo[1]) * shape[1] + (bins[:, 0] - lo[0])
    heat = np.bincount(flat, minlength=shape[0] * shape[1]).reshape(shape)
    extent = (
        float(lo[0] * _MAP_BIN_M),
        float(hi[0] * _MAP_BIN_M),
        float(lo[1] * _MAP_BIN_M),
        float(hi[1] * _MAP_BIN_M),
    )
    return heat, extent, unreadable


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)


# --------------------------------------------------------------------------------------------
# replay


@dataclass(frozen=True, slots=True)
class ReplayConfig:
    """Settings of :func:`run_replay`.

    Attributes:
        folder: Dataset folder with ``Scans/*.pcd`` and ``<poses>_poses.txt``.
        params: Map parameters.
        poses: ``"optimized"`` or ``"odom"`` pose file.
        sensor_in_body_m: Sensor origin in the body frame, metres.
        max_scans: Stop after this many scans (None: all).
        max_range_m: Mapping range, metres (None: ``sensor_model.max_range``).
    """

    folder: Path
    params: RollingParams
    poses: Literal["optimized", "odom"] = "optimized"
    sensor_in_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_scans: int | None = None
    max_range_m: float | None = None


def run_replay(
    config: ReplayConfig,
    *,
    on_scan: OnScan | None = None,
    notify: Notify = _ignore,
    should_stop: ShouldStop = _never,
) -> RunSummary:
    """Map every scan of a PCD keyframe folder (in order) and close the map.

    Args:
        config: Dataset and parameters.
        on_scan: Called after every scan with the progress so far.
        notify: Receives one-line messages meant for the user.
        should_stop: Polled between scans; True stops cleanly (everything is saved).

    Returns:
        The run's figures (distance = path length of the poses).

    Raises:
        RollingBonxaiError: bad parameters or storage failures.
        ValueError: a malformed dataset folder or PCD file.
    """
    from rolling_bonxai.adapters import ScanDataset
    from rolling_bonxai.grid import warmup
    from rolling_bonxai.rolling_map import RollingOccupancyMap

    dataset = ScanDataset(
        config.folder, poses=config.poses, sensor_in_body_m=config.sensor_in_body_m
    )
    n_scans = len(dataset) if config.max_scans is None else min(len(dataset), config.max_scans)
    origins = dataset.poses[:n_scans, :3, 3]
    steps = np.linalg.norm(np.diff(origins, axis=0), axis=1)
    distances = np.concatenate([[0.0], np.cumsum(steps)])
    store = config.params.rolling.storage.full_save_folder_path
    io = config.params.rolling.asyncio.enable_io
    notify(
        f"replaying {n_scans} scans ({float(distances[-1]):.0f} m) from {config.folder}; "
        + (f"chunks are saved to {store}" if io else "no disk I/O (sliding window)")
    )
    warmup()
    recorder = _Recorder(None)
    interrupted = False
    with RollingOccupancyMap(config.params) as rm:
        for i in range(n_scans):
            if should_stop():
                interrupted = True
                break
            scan = dataset[i]
            update = rm.insert_point_cloud(scan.points, scan.origin, config.max_range_m)
            recorder.record(rm, scan.points.shape[0], update.duration_s, float(distances[i]))
            if on_scan is not None:
                on_scan(recorder.report(rm, n_scans, float(distances[-1])))
        if interrupted:
            notify("stopping: saving every chunk in memory")
    recorder.close()
    return recorder.summary(rm, interrupted)
