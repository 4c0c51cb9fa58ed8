"""The logic behind the CLI's demo: a simulated city drive, pictures and a revisit check.

Everything here is library code: it never prints, never exits and never installs signal
handlers. Progress and notes go to callbacks, a stop request comes in through
``should_stop`` (checked between scans, so a stop never lands inside a map update), and the
results come back as dataclasses that the CLI renders.

* :func:`run_demo` flies a simulated spinning lidar through :func:`rolling_bonxai.sim.city_world`
  with disk persistence on, writes pictures and ``summary.json``, then reopens the saved map
  and checks that an area mapped early comes back bit-identical (the *revisit check*). The
  map goes to ``<out>/chunks``, or to a store the caller names (a folder or a database map,
  which must hold no chunks yet: the demo never deletes anything from a store it is given).
* replay (PCD folders and bags) is in :mod:`rolling_bonxai.replay`; both run the one
  mapping loop of :mod:`rolling_bonxai.pipeline`.
* the read-only folder tools (inspect, export) are in :mod:`rolling_bonxai.folder_tools`.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.config import RollingParams
from rolling_bonxai.errors import MissingExtraError, RollingBonxaiError
from rolling_bonxai.pipeline.run import (
    Notify,
    OnScan,
    OutputSink,
    Recorder,
    RunSummary,
    ScanReport,
    ShouldStop,
    current_rss_bytes,
    never_stop,
    no_notes,
    peak_rss_bytes,
    run_mapping,
)
from rolling_bonxai.pipeline.server import CloudResult, ServerCore
from rolling_bonxai.pipeline.source import Frame
from rolling_bonxai.storage.base import folder_of, is_database_url, open_store, store_overrides
from rolling_bonxai.types import ChunkKey

__all__ = [
    "DEMO_MARKER",
    "DemoConfig",
    "DemoResult",
    "RevisitResult",
    "RunSummary",
    "ScanReport",
    "SimulatedDrive",
    "current_rss_bytes",
    "demo_params",
    "peak_rss_bytes",
    "prepare_demo_output",
    "run_demo",
]

log = logging.getLogger(__name__)

DEMO_MARKER: Final = ".rolling-bonxai-demo"
"""File that marks a folder as a demo output (the demo only ever wipes such folders)."""

_DEMO_FILES: Final = ("summary.json", "map.png", "memory.png", "touched_chunks.txt")

# --------------------------------------------------------------------------------------------
# results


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
        store: The store the check reopened and loaded from (a folder, or a database URL
            without password).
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
    store: str = ""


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
# demo


@dataclass(frozen=True, slots=True)
class DemoConfig:
    """Settings of :func:`run_demo` (the CLI's ``demo`` options).

    Attributes:
        out_dir: Output folder (summary, touched chunks, pictures); the chunk store is
            ``<out_dir>/chunks`` unless ``store`` names another.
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
        store: Chunk store instead of ``<out_dir>/chunks``: a folder, ``file://`` URL or
            ``postgresql://...?map=`` URL. It must hold no chunks yet (the demo refuses
            one that does and never deletes anything in it); None = ``<out_dir>/chunks``.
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
    store: str | None = None

    def __post_init__(self) -> None:
        if self.rows < 1 or self.cols < 1:
            raise ValueError(f"rows and cols must be >= 1, got {self.rows}x{self.cols}")
        if not (math.isfinite(self.step_m) and self.step_m > 0):
            raise ValueError(f"step_m must be > 0, got {self.step_m}")
        if self.distance_m is not None and not self.distance_m > 0:
            raise ValueError(f"distance_m must be > 0, got {self.distance_m}")
        if self.max_scans is not None and self.max_scans < 1:
            raise ValueError(f"max_scans must be >= 1, got {self.max_scans}")
        if self.store is not None and not is_database_url(self.store):
            folder_of(self.store)  # a ValueError for an unknown URL scheme

    @property
    def store_dir(self) -> Path:
        """``<out_dir>/chunks`` (the store when ``store`` is None)."""
        return self.out_dir / "chunks"

    @property
    def store_target(self) -> str:
        """The store the run maps into: ``store``, else ``<out_dir>/chunks``."""
        return self.store if self.store is not None else str(self.store_dir)


def demo_params(config: DemoConfig) -> RollingParams:
    """The map parameters of a demo run (disk persistence on, into ``config.store_target``).

    Raises:
        ConfigError: if the resolution / chunk size / radius are invalid, or the store URL
            holds a password.
    """
    return RollingParams().with_overrides(
        **{
            "occupancy.resolution": config.resolution_m,
            "sensor_model.max_range": config.max_range_m,
            "rolling.coordinate_system.chunk_size": config.chunk_size_m,
            "rolling.loading_policy.name": "neighbourhood",
            "rolling.loading_policy.neighborhood.radius": config.radius,
            "rolling.asyncio.num_load_threads": config.load_threads,
            "rolling.asyncio.num_save_threads": config.save_threads,
            **store_overrides(config.store_target),  # I/O on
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


def _check_given_store(config: DemoConfig, params: RollingParams, stale: list[Path]) -> str:
    """Open the store named by ``config.store`` once: reachable, same geometry, no chunks.

    A folder store that is the previous demo's ``<out>/chunks`` (about to be wiped with the
    rest of the previous output, as without ``store``) is not opened here.

    Returns:
        The store's location for messages (a database URL without password).

    Raises:
        RollingBonxaiError: if the store holds chunks, cannot be reached or has another
            geometry.
    """
    target = config.store_target
    if not is_database_url(target) and any(
        folder_of(target).resolve() == p.resolve() for p in stale
    ):
        return str(folder_of(target))
    store = open_store(
        target,
        resolution=params.occupancy.resolution,
        chunk_size=params.rolling.coordinate_system.chunk_size,
    )
    try:
        held = len(store.keys())
        location = store.location
    finally:
        store.close()
    if held:
        what = "?map= name" if is_database_url(target) else "folder"
        raise RollingBonxaiError(
            f"refusing to map into {location}: it already holds {held} chunk(s), and the demo "
            f"never deletes anything from a store given with --store; use another {what} "
            "(or empty it yourself)"
        )
    return location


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
    notify: Notify = no_notes,
    should_stop: ShouldStop = never_stop,
    sinks: Sequence[OutputSink] = (),
) -> DemoResult:
    """Fly a simulated lidar through a city with persistence on, then check a revisit.

    Args:
        config: What to simulate and where to write.
        on_scan: Called after every scan with the progress so far.
        notify: Receives one-line messages meant for the user (wiping, phases, notes).
        should_stop: Polled between scans; when it returns True the run stops cleanly (the
            map is closed, so every dirty chunk is saved) and the result is marked
            ``interrupted`` (no pictures, no revisit check).
        sinks: Receive the server's outputs during the drive (a live viewer).

    Returns:
        The figures, the revisit check and the files written.

    Raises:
        RollingBonxaiError: a refused output folder, bad parameters, storage failures.
    """
    from rolling_bonxai import sim
    from rolling_bonxai.grid import warmup

    params = demo_params(config)
    stale = prepare_demo_output(config.out_dir)
    location = str(config.store_dir)
    if config.store is not None:
        location = _check_given_store(config, params, stale)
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
        f"chunks are saved to {location}"
    )

    source = SimulatedDrive(world, poses, config)
    region = _start_region(params, poses[0])
    snapshots: dict[ChunkKey, tuple[NDArray[np.int32], NDArray[np.int32]]] = {}
    core = ServerCore(params, deterministic=True)

    def snapshot(frame: Frame, result: CloudResult) -> None:
        _snapshot_region(core.map, region, snapshots)

    summary, recorder = run_mapping(
        source,
        core,
        recorder=Recorder(config.out_dir / "touched_chunks.txt"),
        total_distance_m=float(distances[-1]),
        on_scan=on_scan,
        on_cloud=snapshot,
        sinks=sinks,
        notify=notify,
        should_stop=should_stop,
    )
    result = DemoResult(summary, None, [], [], config.out_dir / "summary.json")
    if not summary.interrupted:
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


class SimulatedDrive:
    """The demo's spinning lidar along the city path, as a mapping source.

    Clouds are in the sensor frame with their pose attached, 10 Hz stamps from zero.
    """

    offline = True

    def __init__(self, world: Any, poses: NDArray[np.float64], config: DemoConfig) -> None:
        self._world = world
        self._poses = poses
        self._config = config

    @property
    def total_frames(self) -> int:
        """Scans of the drive."""
        return int(self._poses.shape[0])

    def describe(self) -> str:
        """One line: the simulated sensor."""
        return f"simulated {self._config.rows}x{self._config.cols} lidar, {self.total_frames} scans"

    def __iter__(self) -> Iterator[Frame]:
        from rolling_bonxai import sim

        config = self._config
        for index, pose in enumerate(self._poses):
            world_points = sim.spinning_lidar(
                self._world,
                pose,
                rows=config.rows,
                cols=config.cols,
                max_range_m=config.max_range_m,
            )
            sensor_points = (world_points - pose[:3, 3]) @ pose[:3, :3]
            yield Frame(sensor_points, "sensor", index * 100_000_000, pose, index=index)


def _start_region(params: RollingParams, start_pose: NDArray[np.float64]) -> list[ChunkKey]:
    """The start chunk and its horizontal neighbours (what the revisit check compares)."""
    from rolling_bonxai.chunks import ChunkCoordinateSystem

    coords = ChunkCoordinateSystem(
        params.occupancy.resolution, params.rolling.coordinate_system.chunk_size
    )
    x, y, z = _key(coords.chunk_from_point(start_pose[:3, 3]))
    return [(x + dx, y + dy, z) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]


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
        store = rm.store.location if rm.store is not None else ""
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
        store=store,
    )


def _draw_pictures(
    config: DemoConfig,
    params: RollingParams,
    positions: NDArray[np.float64],
    recorder: Recorder,
    result: DemoResult,
    notify: Notify,
) -> None:
    from rolling_bonxai import plots
    from rolling_bonxai.export.pictures import draw_run_plots, draw_store_map
    from rolling_bonxai.rolling_map import occupancy_options

    try:
        plots.require_matplotlib()
    except MissingExtraError as err:
        result.notes.append(f"pictures skipped: {err}")
        notify(f"pictures skipped: {err}")
        return
    from rolling_bonxai.storage.copy import CopyReport, store_as_folder

    def copied(report: CopyReport) -> None:
        notify(f"read {report.chunks} chunks of {report.source} into a temporary folder")

    notify("drawing the saved map (reading every chunk back from the store)")
    map_png = config.out_dir / "map.png"
    with store_as_folder(config.store_target, on_copied=copied) as folder:
        drawn = draw_store_map(
            folder,
            map_png,
            trajectory=positions,
            chunk_size_m=config.chunk_size_m,
            threshold_logodds=occupancy_options(params).threshold_logodds,
        )
    result.notes.extend(drawn.notes)
    memory_png = config.out_dir / "memory.png"
    draw_run_plots(
        np.asarray(recorder.distance_m),
        np.asarray(recorder.insert_s),
        np.asarray(recorder.map_memory),
        np.asarray(recorder.rss),
        memory_png,
    )
    result.pictures.extend([map_png, memory_png])


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)
