"""The ``rolling-bonxai`` command line: demo, replay, inspect, export and dump-params.

Each command builds its settings, calls the library (:mod:`rolling_bonxai.demo`) and returns
an exit code; heavy imports happen inside the commands so ``--help`` is instant. Exit codes:

* 0 success; 1 a check failed (revisit mismatch, corrupt chunks found by ``inspect``) or a
  file could not be written;
* 2 bad parameters, a bad parameter file or a storage problem (one line saying what to do),
  and command-line usage errors;
* 130 / 143 stopped by SIGINT (Ctrl-C) / SIGTERM after saving every chunk.

Stopping: the first SIGINT or SIGTERM asks the run to stop at the next scan boundary (the map
is then closed, which saves every dirty chunk); a second one raises ``KeyboardInterrupt`` at
once (the map is still closed on the way out, which saves what it holds).
"""

from __future__ import annotations

import json
import logging
import math
import signal
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer

_RunResult = TypeVar("_RunResult")

if TYPE_CHECKING:
    from rich.console import Console
    from rich.progress import Progress, TaskID

    from rolling_bonxai.config import RollingParams
    from rolling_bonxai.pipeline.run import RunSummary, ScanReport
    from rolling_bonxai.storage.copy import CopyReport

__all__ = ["app", "main"]

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2

app = typer.Typer(
    name="rolling-bonxai",
    help="Rolling, chunked, disk-backed 3D occupancy mapping (a Python port of Rolling-Bonxai).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
    rich_markup_mode=None,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _stderr() -> Console:
    from rich.console import Console

    return Console(stderr=True, soft_wrap=True, markup=False, highlight=False)


def _stdout() -> Console:
    from rich.console import Console

    return Console(soft_wrap=True, markup=False, highlight=False)


@app.callback()
def _root(
    verbose: Annotated[
        int,
        typer.Option("--verbose", "-v", count=True, help="More log output (-v info, -vv debug)."),
    ] = 0,
) -> None:
    """Rolling, chunked, disk-backed 3D occupancy mapping (a Python port of Rolling-Bonxai)."""
    from rich.logging import RichHandler

    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    handler = RichHandler(console=_stderr(), show_path=False, rich_tracebacks=False)
    logging.basicConfig(level=level, format="%(name)s: %(message)s", handlers=[handler], force=True)


# --------------------------------------------------------------------------------------------
# errors and signals


def _fail(message: str, code: int = EXIT_USAGE) -> typer.Exit:
    from rich.text import Text

    _stderr().print(Text.assemble(("error: ", "bold red"), message))
    return typer.Exit(code)


@contextmanager
def _mapped_errors() -> Iterator[None]:
    """Turn the library's errors into one-line messages and exit codes."""
    from rolling_bonxai.errors import RollingBonxaiError

    try:
        yield
    except RollingBonxaiError as err:
        raise _fail(str(err), EXIT_USAGE) from None
    except ValueError as err:
        raise _fail(str(err), EXIT_USAGE) from None
    except OSError as err:
        where = f" {err.filename}" if err.filename else ""
        raise _fail(f"cannot access{where}: {err.strerror or err}", EXIT_FAILED) from None


def _copied_note(report: CopyReport) -> None:
    """Tell that a database map was read into a temporary folder (``store_as_folder``)."""
    _stderr().print(
        f"read {report.chunks} chunks of {report.source} into a temporary folder",
        highlight=False,
    )


@contextmanager
def _store_as_folder(store: str) -> Iterator[Path]:
    """The folder of a folder store; a database map is copied into a temporary folder first."""
    from rolling_bonxai.storage.copy import store_as_folder

    with store_as_folder(store, on_copied=_copied_note) as folder:
        yield folder


class _StopSignals:
    """SIGINT/SIGTERM handlers that only set flags, checked by the run between scans.

    The first signal requests a clean stop (finish the scan, close the map: every dirty
    chunk is saved). A second one requests "stop now": skip whatever work is left (the
    revisit check, pictures) and still close and save. No signal ever raises inside library
    code, and closing always ends (it gives up on a disk that makes no progress, naming
    the chunks it could not save), so no handler needs to break out of it.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self.count = 0
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopSignals:
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        # After a stop the command only reports and exits: a late signal must not turn the
        # exit code 130/143 into a KeyboardInterrupt, so signals are ignored from here on.
        for signum, handler in self._previous.items():
            signal.signal(signum, signal.SIG_IGN if self.signum is not None else handler)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        del frame
        self.count += 1
        if self.signum is None:
            self.signum = signum

    @property
    def now(self) -> bool:
        """Whether a second signal asked to stop at once (still closing and saving)."""
        return self.count >= 2

    def requested(self) -> bool:
        """Whether a stop was requested."""
        return self.signum is not None

    @property
    def exit_code(self) -> int:
        """128 + signal number (130 for SIGINT, 143 for SIGTERM)."""
        return 128 + (self.signum if self.signum is not None else int(signal.SIGINT))


# --------------------------------------------------------------------------------------------
# progress and summary rendering


class _ProgressBar:
    """A rich progress bar fed by ``ScanReport`` callbacks (disabled with ``--quiet``).

    It appears with the first report, so an error before the first scan (a bad ``--start``,
    an unreadable bag) is not drawn under an empty bar.
    """

    def __init__(self, console: Console, enabled: bool) -> None:
        self._console = console
        self._enabled = enabled
        self._bar: tuple[Progress, TaskID] | None = None

    def __enter__(self) -> _ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar[0].__exit__(None, None, None)

    def _start(self) -> tuple[Progress, TaskID]:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        progress = Progress(
            TextColumn("[bold]scans"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[distance]}"),
            TextColumn("{task.fields[rate]}"),
            TextColumn("{task.fields[chunks]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self._console,
        )
        progress.__enter__()
        return progress, progress.add_task("scans", total=None, distance="", rate="", chunks="")

    def update(self, report: ScanReport) -> None:
        if not self._enabled:
            return
        if self._bar is None:
            self._bar = self._start()
        progress, task = self._bar
        progress.update(
            task,
            completed=report.scan,
            total=report.total_scans,
            distance=f"{report.distance_m:,.0f}/{report.total_distance_m:,.0f} m",
            rate=f"{report.points_per_s / 1e3:,.0f} kpts/s",
            chunks=f"{report.active_chunks} chunks active",
        )


def _mb(n_bytes: int) -> str:
    return f"{n_bytes / 1e6:,.1f} MB"


def _summary_rows(s: RunSummary) -> list[tuple[str, str]]:
    return [
        ("scans mapped / clouds read", f"{s.scans:,} / {s.clouds:,}"),
        ("clouds without a transform / unreadable", f"{s.tf_failures:,} / {s.bad_clouds:,}"),
        ("distance", f"{s.distance_m:,.1f} m"),
        ("points", f"{s.points:,}"),
        ("non-finite / outside z band", f"{s.points_nonfinite:,} / {s.points_outside_z:,}"),
        ("points/s (insert)", f"{s.points_per_s:,.0f}"),
        ("insert time mean / worst", f"{s.mean_insert_ms:.1f} / {s.worst_insert_ms:.1f} ms"),
        ("mapping wall time", f"{s.wall_s:,.1f} s"),
        ("chunks saved / loaded", f"{s.chunks_saved:,} / {s.chunks_loaded:,}"),
        (
            "chunks on disk / changed by the run",
            f"{s.chunks_on_disk:,} / {len(s.touched_chunks):,}",
        ),
        ("written / read", f"{_mb(s.bytes_written)} / {_mb(s.bytes_read)}"),
        ("save / load throughput", f"{s.save_mb_per_s:,.1f} / {s.load_mb_per_s:,.1f} MB/s"),
        ("saves that waited for the disk", f"{s.disk_waits:,} ({s.disk_wait_s:,.1f} s)"),
        ("peak RSS", _mb(s.peak_rss_bytes)),
        ("map memory (last / peak)", f"{_mb(s.map_memory_bytes)} / {_mb(s.peak_map_memory_bytes)}"),
        ("dropped points (outside the window)", f"{s.dropped_points:,}"),
        ("corrupt chunk files", f"{s.corrupt_chunks:,} ({s.quarantined_files} quarantined)"),
        ("failed saves", f"{s.failed_saves:,}"),
    ]


def _print_summary(console: Console, title: str, summary: RunSummary) -> None:
    from rich.table import Table

    table = Table(title=title, show_header=False, title_justify="left")
    table.add_column("figure", style="bold")
    table.add_column("value", justify="right")
    for name, value in _summary_rows(summary):
        table.add_row(name, value)
    console.print(table)


def _interrupted_message(console: Console, summary: RunSummary, code: int) -> None:
    name = "SIGTERM" if code == 128 + int(signal.SIGTERM) else "SIGINT"
    console.print(
        f"stopped by {name} after {summary.scans} scans: {summary.chunks_saved} chunk saves, "
        f"{summary.chunks_on_disk} chunks on disk in {summary.store or '(no store)'}",
        highlight=False,
    )


# --------------------------------------------------------------------------------------------
# options shared by the mapping commands

ParamsOption = Annotated[
    Path | None,
    typer.Option(
        help="ROS 2 parameters YAML (the C++ node's own file loads as is; see dump-params); "
        "default: the defaults."
    ),
]
SetOption = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="Override a parameter without writing a YAML: KEY=VALUE with the dotted key of "
        "dump-params, e.g. --set rolling.coordinate_system.chunk_size=4.0 (repeatable; "
        "applied after --params).",
    ),
]
OutOption = Annotated[
    Path | None,
    typer.Option(
        help="Chunk store folder; sets rolling.storage.full_save_folder_path and turns "
        "rolling.asyncio.enable_io on."
    ),
]


StoreOption = Annotated[
    str | None,
    typer.Option(
        "--store",
        metavar="URL",
        help="Chunk store: a folder, file:///path or postgresql://user@host:port/db?map=name "
        "(a map several robots share; needs rolling-bonxai[pg]); turns "
        "rolling.asyncio.enable_io on. The password comes from PGPASSWORD, ~/.pgpass or a "
        "service file.",
    ),
]


def _mapping_params(
    params: Path | None,
    set_values: list[str] | None,
    out: Path | None,
    store: str | None = None,
    **extra: object,
) -> RollingParams:
    """--params, then --set, then --out or --store (and command-specific overrides)."""
    overrides = _parse_set(set_values or [])
    if out is not None and store is not None:
        raise _fail("give --out FOLDER or --store URL, not both")
    if out is not None:
        overrides["rolling.storage.full_save_folder_path"] = str(out)
        overrides["rolling.asyncio.enable_io"] = True
    if store is not None:
        from rolling_bonxai.storage.base import store_overrides

        overrides.update(store_overrides(store))
    overrides.update(extra)
    return _load_params(params, overrides)


# --------------------------------------------------------------------------------------------
# the live viewer

FoxgloveOption = Annotated[
    str | None,
    typer.Option(
        "--foxglove",
        metavar="[HOST:PORT]",
        help="Serve a live Foxglove view (WebSocket, no bridge needed) at HOST:PORT; a bare "
        "--foxglove serves 127.0.0.1:8765 (never all interfaces unless asked). Needs "
        "rolling-bonxai[viz].",
    ),
]
McapOption = Annotated[
    Path | None,
    typer.Option(
        "--mcap",
        help="Record the viewer's channels (map, chunk boxes, pose, stats) to this MCAP file "
        "for Foxglove or Lichtblick. Needs rolling-bonxai[viz].",
    ),
]


@contextmanager
def _viewer(err: Console, foxglove: str | None, mcap: Path | None) -> Iterator[list[Any]]:
    """The live view as a list of mapping-loop sinks (empty without --foxglove / --mcap)."""
    if foxglove is None and mcap is None:
        yield []
        return
    from rolling_bonxai.export import LiveView

    view = LiveView(server=foxglove, mcap_path=mcap)
    if foxglove is not None:
        err.print(f"Foxglove: open a connection to {view.url}", highlight=False)
    try:
        yield [view]
    finally:
        view.close()
        if mcap is not None:
            err.print(f"wrote {mcap}", highlight=False)


# --------------------------------------------------------------------------------------------
# commands


@app.command(short_help="A simulated city drive: map, pictures, revisit check.")
def demo(
    out: Annotated[
        Path,
        typer.Option(
            help="Output folder: summary.json, touched_chunks.txt, pictures and, without "
            "--store, the chunk store <out>/chunks (a previous demo output is wiped first)."
        ),
    ] = Path("rolling_bonxai_demo"),
    store: StoreOption = None,
    resolution: Annotated[float, typer.Option(help="Voxel edge length, metres.", min=0.001)] = 0.2,
    chunk_size: Annotated[
        float, typer.Option(help="Chunk edge length, metres (a whole number of voxels).")
    ] = 8.0,
    radius: Annotated[
        int, typer.Option(help="Neighbourhood radius kept in memory, chunks.", min=0)
    ] = 2,
    rows: Annotated[int, typer.Option(help="Lidar beams (vertical).", min=1)] = 16,
    cols: Annotated[int, typer.Option(help="Lidar azimuth steps per revolution.", min=1)] = 512,
    max_range: Annotated[float, typer.Option(help="Lidar range, metres.", min=0.1)] = 30.0,
    step: Annotated[float, typer.Option(help="Distance between scans, metres.", min=0.01)] = 1.5,
    lap: Annotated[
        float, typer.Option(help="Minimum lap of the city loop, metres (+100 m overlap).")
    ] = 1000.0,
    distance: Annotated[
        float | None, typer.Option(help="Stop after this distance, metres (default: whole path).")
    ] = None,
    scans: Annotated[
        int | None, typer.Option(help="Stop after this many scans (default: whole path).", min=1)
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the simulated city.")] = 0,
    save_threads: Annotated[int, typer.Option(help="Chunk save workers.", min=1)] = 2,
    load_threads: Annotated[int, typer.Option(help="Chunk load workers.", min=1)] = 2,
    pictures: Annotated[
        bool, typer.Option(help="Write map.png and memory.png (needs rolling-bonxai\\[plot]).")
    ] = True,
    revisit_check: Annotated[
        bool, typer.Option(help="Reload the saved map and compare the start area.")
    ] = True,
    foxglove: FoxgloveOption = None,
    mcap: McapOption = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Fly a simulated lidar 1.3 km through a city, saving chunks to disk; then check a revisit.

    Needs no data and no ROS. Writes <out>/chunks (the map), summary.json, touched_chunks.txt,
    map.png and memory.png. Ctrl-C or SIGTERM stops cleanly after saving every chunk (exit
    130 / 143). Exits 1 if the reloaded start area differs from what the run mapped.

    With --store the map goes there instead of <out>/chunks (a folder or a database map,
    which must hold no chunks yet: the demo never deletes anything from it); the revisit
    check reloads the start area from that store, map.png is drawn from it (a database map
    is read into a temporary folder first), and the other files still go to --out.
    """
    from rolling_bonxai.demo import DemoConfig, run_demo

    err, console = _stderr(), _stdout()
    with _mapped_errors():
        config = DemoConfig(
            out_dir=out,
            resolution_m=resolution,
            chunk_size_m=chunk_size,
            radius=radius,
            rows=rows,
            cols=cols,
            max_range_m=max_range,
            step_m=step,
            lap_m=lap,
            distance_m=distance,
            max_scans=scans,
            seed=seed,
            save_threads=save_threads,
            load_threads=load_threads,
            pictures=pictures,
            revisit_check=revisit_check,
            store=store,
        )
        with _StopSignals() as stop, _viewer(err, foxglove, mcap) as sinks:
            result = _run_stoppable(
                err, stop, quiet, lambda **hooks: run_demo(config, sinks=sinks, **hooks)
            )
    summary = result.summary
    if summary.interrupted:
        _interrupted_message(console, summary, stop.exit_code)
        raise typer.Exit(stop.exit_code)
    _print_summary(console, "rolling-bonxai demo", summary)
    for note in result.notes:
        console.print(note, highlight=False)
    for picture in result.pictures:
        console.print(f"wrote {picture}", highlight=False)
    console.print(f"wrote {result.summary_path}", highlight=False)
    revisit = result.revisit
    if revisit is not None:
        console.print(
            f"revisit check: {revisit.occupied_identical} of {revisit.occupied_expected} voxels "
            f"identical ({revisit.cells_identical} of {revisit.cells_expected} cells with equal "
            f"log-odds, {len(revisit.chunks)} chunks reloaded from {revisit.store} in "
            f"{revisit.wait_s:.2f} s)",
            highlight=False,
        )
        if not revisit.passed:
            raise _fail(
                "revisit check failed: the reloaded map differs from what was saved "
                f"({revisit.occupied_extra} extra occupied voxels, "
                f"{revisit.cells_extra} extra cells); see {result.summary_path}",
                EXIT_FAILED,
            )


class PoseFile(StrEnum):
    """Which KITTI pose file of a dataset folder to use."""

    optimized = "optimized"
    odom = "odom"


@app.command(short_help="Map a PCD + KITTI folder or ROS bags into a store.")
def replay(
    paths: Annotated[
        list[Path],
        typer.Argument(
            help="A dataset folder (Scans/*.pcd + <poses>_poses.txt), or one or more bags: "
            "ROS 1 .bag files, ROS 2 bag folders (.db3 or .mcap storage, compressed too) "
            "and bare .mcap files, merged in time order.",
            exists=True,
        ),
    ],
    params: ParamsOption = None,
    set_values: SetOption = None,
    out: OutOption = None,
    store: StoreOption = None,
    topic: Annotated[
        str | None,
        typer.Option(
            help="PointCloud2 topic of the bags (default: topic_in, or the only PointCloud2 "
            "topic there is; a wrong one lists the topics that are there)."
        ),
    ] = None,
    start: Annotated[
        int, typer.Option(help="Skip the first N clouds (resume an interrupted run).", min=0)
    ] = 0,
    scans: Annotated[int | None, typer.Option(help="Map at most N clouds.", min=1)] = None,
    skip_bad: Annotated[
        bool,
        typer.Option(
            "--skip-bad", help="Count an unreadable cloud and go on, instead of stopping."
        ),
    ] = False,
    out_bag: Annotated[
        Path | None,
        typer.Option(
            help="Record the node's output topics (occupied voxels, chunk markers, stats, "
            "transition state) into this new .mcap file, as the live node publishes them."
        ),
    ] = None,
    poses: Annotated[
        PoseFile, typer.Option(help="Pose file of a dataset folder: optimized or odom.")
    ] = PoseFile.optimized,
    sensor_in_body: Annotated[
        tuple[float, float, float],
        typer.Option(help="Sensor origin in a dataset folder's body frame, metres (x y z)."),
    ] = (0.0, 0.0, 0.0),
    max_range: Annotated[
        float | None,
        typer.Option(help="Mapping range, metres (sets sensor_model.max_range)."),
    ] = None,
    foxglove: FoxgloveOption = None,
    mcap: McapOption = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Map recorded data: a folder of PCD scans with KITTI poses, or ROS bags.

    Bags give the clouds (--topic) and their poses from /tf and /tf_static at each cloud's
    stamp. Offline runs wait for chunk loads, so the same data always gives the same map.
    Ctrl-C or SIGTERM stops cleanly after saving every chunk (exit 130 / 143) and says how
    many clouds were mapped; --start resumes.
    """
    from rolling_bonxai.replay import ReplayConfig, run_replay

    err, console = _stderr(), _stdout()
    with _mapped_errors():
        extra = {} if max_range is None else {"sensor_model.max_range": max_range}
        rolling_params = _mapping_params(params, set_values, out, store, **extra)
        config = ReplayConfig(
            paths=paths,
            params=rolling_params,
            topic=topic,
            start=start,
            max_scans=scans,
            skip_bad=skip_bad,
            out_bag=out_bag,
            poses=poses.value,
            sensor_in_body_m=sensor_in_body,
        )
        with _StopSignals() as stop, _viewer(err, foxglove, mcap) as sinks:
            result = _run_stoppable(
                err, stop, quiet, lambda **hooks: run_replay(config, sinks=sinks, **hooks)
            )
    summary = result.summary
    if summary.interrupted:
        _interrupted_message(console, summary, stop.exit_code)
        console.print(f"resume with --start {start + summary.clouds}", highlight=False)
        raise typer.Exit(stop.exit_code)
    _print_summary(console, f"rolling-bonxai replay of {result.source}", summary)
    if result.recorded:
        total = sum(result.recorded.values())
        console.print(f"recorded {total} output messages to {out_bag}", highlight=False)
    if summary.scans == 0 and summary.clouds > 0:
        raise _fail(
            f"no cloud could be mapped ({summary.tf_failures} without a transform, "
            f"{summary.bad_clouds} unreadable); check frame_id and the TF in the bags",
            EXIT_FAILED,
        )


def _parse_set(items: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` overrides; values are read as YAML scalars (``4.0``, ``true``, ``"x"``)."""
    import yaml

    from rolling_bonxai.errors import ConfigError

    overrides: dict[str, object] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. --set frame_id=odom")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError as err:
            raise ConfigError(f"--set {key}: cannot read the value {text!r}: {err}") from None
        if isinstance(value, (dict, list)):
            raise ConfigError(f"--set {key}: give one value, not a YAML {type(value).__name__}")
        overrides[key.strip()] = value
    return overrides


def _load_params(path: Path | None, overrides: dict[str, object]) -> RollingParams:
    from rolling_bonxai.config import RollingParams, load_params

    base = load_params(path) if path is not None else RollingParams()
    return base.with_overrides(**overrides) if overrides else base


def _run_stoppable(
    err: Console, stop: _StopSignals, quiet: bool, run: Callable[..., _RunResult]
) -> _RunResult:
    """Run a mapping job with a progress bar; signals stop it at the next safe point."""
    try:
        with _ProgressBar(err, enabled=not quiet) as bar:
            result = run(
                on_scan=bar.update,
                notify=lambda msg: err.print(msg, highlight=False),
                should_stop=stop.requested,
            )
    except KeyboardInterrupt:  # only if one arrived before our handlers were installed
        err.print("interrupted: what was in memory was saved", highlight=False)
        raise typer.Exit(stop.exit_code) from None
    if stop.now:
        err.print(
            "interrupted twice: stopped at once; what was in memory was saved", highlight=False
        )
    return result


def _threshold_logodds(probability: float) -> int:
    from rolling_bonxai.grid import logodds

    if not 0.0 < probability < 1.0:
        raise ValueError(f"--threshold must lie strictly between 0 and 1, got {probability}")
    return int(logodds(probability))


@app.command(short_help="The live ROS 2 node (Cyclone DDS, no ROS needed).")
def node(
    params: ParamsOption = None,
    set_values: SetOption = None,
    out: OutOption = None,
    store: StoreOption = None,
    domain_id: Annotated[
        int | None,
        typer.Option(
            help="ROS_DOMAIN_ID to join (default: the ROS_DOMAIN_ID variable, else 0).",
            min=0,
            max=232,
        ),
    ] = None,
    foxglove: FoxgloveOption = None,
    mcap: McapOption = None,
) -> None:
    """Run the live ROS 2 mapping node, with no ROS installation (Cyclone DDS).

    Subscribes to topic_in (PointCloud2, SensorDataQoS), /tf and /tf_static; publishes the
    original's five /rolling_bonxai/* topics and serves /rolling_bonxai/clean_memory (also as
    the topic /rolling_bonxai/clean_memory_request). ros2 node list shows it as
    rolling_bonxai_server_node. Ctrl-C or SIGTERM stops it after saving every chunk (exit
    130 / 143). Needs rolling-bonxai[ros].
    """
    import threading
    import time

    from rolling_bonxai.errors import RosError

    err = _stderr()
    with _mapped_errors():
        rolling_params = _mapping_params(params, set_values, out, store)
        try:
            from rolling_bonxai.adapters.ros2.node import run_node
        except ImportError as error:
            raise RosError(
                f"the live node needs cyclonedds ({error}): install rolling-bonxai[ros]"
            ) from None
        from rolling_bonxai.replay import startup_warnings

        for note in startup_warnings(rolling_params):
            err.print(note, highlight=False)
        stop_event = threading.Event()
        with _StopSignals() as stop, _viewer(err, foxglove, mcap) as sinks:

            def watch(running: Any) -> None:
                """Turn a stop request into the node's stop event; drive the live view."""
                while not stop_event.wait(0.1):
                    if stop.requested():
                        stop_event.set()
                    for sink in sinks:
                        sink.write_outputs(running.core, [], time.time_ns())

            def started(running: Any) -> None:
                err.print(
                    f"rolling_bonxai_server_node is running: {rolling_params.topic_in} in, "
                    "/rolling_bonxai/* out; Ctrl-C stops it and saves every chunk",
                    highlight=False,
                )
                threading.Thread(target=watch, args=(running,), daemon=True).start()

            run_node(rolling_params, stop_event, domain_id=domain_id, on_started=started)
    if stop.requested():
        err.print("stopped: every chunk was saved", highlight=False)
        raise typer.Exit(stop.exit_code)


@app.command(short_help="Check a store: chunks, cells, integrity; --png.")
def inspect(
    store: Annotated[
        str,
        typer.Argument(
            help="Chunk store folder (full_save_folder_path), or a postgresql://...?map= URL "
            "(read into a temporary folder first)."
        ),
    ],
    as_json: Annotated[
        bool, typer.Option("--json", help="Print JSON (with per-chunk entries).")
    ] = False,
    per_chunk: Annotated[bool, typer.Option(help="Also list every chunk in the table.")] = False,
    threshold: Annotated[
        float, typer.Option(help="Occupancy threshold as a probability (0.5 = log-odds 0).")
    ] = 0.5,
    png: Annotated[
        Path | None,
        typer.Option(
            help="Also draw the map from above into this PNG: obstacles coloured by height, "
            "the ground in grey, the chunk grid. Needs rolling-bonxai[plot]."
        ),
    ] = None,
) -> None:
    """Check a chunk folder without changing it: chunks, cells, sizes, resolution, integrity.

    Integrity per chunk: "ok" (size and CRC32 match the .timestamp), "no integrity keys"
    (e.g. written by C++ Rolling-Bonxai) or "corrupt". Lists quarantined files. Exits 1 if
    any chunk is corrupt.
    """
    from rich.table import Table

    from rolling_bonxai.folder_tools import inspect_chunks

    console = _stdout()
    with _mapped_errors(), _store_as_folder(store) as folder:
        report = inspect_chunks(folder, _threshold_logodds(threshold))
        if png is not None:
            from rolling_bonxai.export import draw_store_map

            drawn = draw_store_map(folder, png, threshold_logodds=_threshold_logodds(threshold))
            for note in drawn.notes:
                _stderr().print(note, highlight=False)
            _stderr().print(f"wrote {png}", highlight=False)
    doc = report.to_json()
    if as_json:
        sys.stdout.write(json.dumps(doc, indent=2) + "\n")
    else:
        table = Table(title=f"chunk store {store}", show_header=False, title_justify="left")
        table.add_column("figure", style="bold")
        table.add_column("value", justify="right")
        integrity = doc["integrity"]
        res = ", ".join(f"{r:g} m" for r in report.resolutions) or "-"
        for name, value in (
            ("chunks on disk", f"{doc['chunks_on_disk']:,}"),
            ("cells", f"{doc['cells']:,}"),
            ("occupied", f"{doc['occupied']:,}"),
            ("file sizes", _mb(doc["file_bytes"])),
            ("resolution", res),
            ("checksum ok", f"{integrity['ok']:,}"),
            ("no integrity keys", f"{integrity['no_integrity_keys']:,}"),
            ("corrupt", f"{integrity['corrupt']:,}"),
            ("quarantined files", f"{len(report.quarantined):,}"),
        ):
            table.add_row(name, value)
        console.print(table)
        if per_chunk:
            chunks = Table(title="chunks", title_justify="left")
            for column in ("key", "bytes", "cells", "occupied", "resolution", "integrity"):
                chunks.add_column(
                    column, justify="left" if column in ("key", "integrity") else "right"
                )
            for c in report.chunks:
                chunks.add_row(
                    "_".join(map(str, c.key)),
                    f"{c.file_bytes:,}",
                    f"{c.cells:,}",
                    f"{c.occupied:,}",
                    f"{c.resolution_m:g}",
                    c.integrity,
                )
            console.print(chunks)
        for bad in report.corrupt:
            console.print(
                f"corrupt: {'_'.join(map(str, bad.key))}: {bad.integrity}", highlight=False
            )
        for path in report.quarantined:
            console.print(f"quarantined: {path}", highlight=False)
    if report.corrupt:
        raise typer.Exit(EXIT_FAILED)


class ExportFormat(StrEnum):
    """What ``export`` writes."""

    ply = "ply"
    pcd = "pcd"
    bonxai = "bonxai"


def _export_format(out: Path, fmt: ExportFormat | None) -> ExportFormat:
    """The format ``--format`` names, else the one ``out``'s suffix names.

    A PLY written to ``map.pcd`` opens nowhere: a suffix that names another format than
    ``--format`` is refused, and so is an unknown suffix without ``--format``.
    """
    by_suffix = {f".{f.value}": f for f in ExportFormat}.get(out.suffix.lower())
    if fmt is None:
        if by_suffix is None:
            known = ", ".join(f".{f.value}" for f in ExportFormat)
            raise _fail(f"cannot tell the format of {out} from its suffix ({known}): give --format")
        return by_suffix
    if by_suffix is not None and by_suffix is not fmt:
        raise _fail(
            f"--out {out} names a .{by_suffix.value} file but --format is {fmt.value}: "
            "change one of them"
        )
    return fmt


@app.command(short_help="A store as PLY / PCD, or an upstream Bonxai file.")
def export(
    store: Annotated[
        str,
        typer.Argument(
            help="Chunk store folder (full_save_folder_path), or a postgresql://...?map= URL "
            "(read into a temporary folder first)."
        ),
    ],
    out: Annotated[Path, typer.Option(help="File to write.")] = Path("map.ply"),
    fmt: Annotated[
        ExportFormat | None,
        typer.Option(
            "--format",
            help="ply or pcd: voxel centres as a point cloud; bonxai: one upstream Bonxai "
            "ProbabilisticMap grid file (what upstream C++ Bonxai reads). Default: from the "
            "--out suffix (.ply, .pcd or .bonxai).",
            show_default=False,
        ),
    ] = None,
    binary: Annotated[
        bool, typer.Option("--binary/--ascii", help="Binary (little-endian) or ASCII PLY/PCD.")
    ] = True,
    free: Annotated[
        bool,
        typer.Option("--free", help="Also write free voxels (field state: 1 occupied, 0 free)."),
    ] = False,
    probability: Annotated[
        bool, typer.Option("--probability", help="Add a float32 occupancy probability field.")
    ] = False,
    bbox: Annotated[
        str | None,
        typer.Option(help="Only voxels whose centre lies in this box, metres: x0,y0,z0,x1,y1,z1."),
    ] = None,
    threshold: Annotated[
        float, typer.Option(help="Occupancy threshold as a probability (0.5 = log-odds 0).")
    ] = 0.5,
) -> None:
    """Write a saved map for other tools: PLY / PCD point clouds or an upstream Bonxai file.

    The store is read chunk by chunk (memory stays at one chunk whatever its size) and each
    chunk is verified: a corrupt chunk is reported and left out, and the exit code is 1. Open
    PLY/PCD in CloudCompare, MeshLab or Open3D. The output is written to a temporary file
    and renamed, so an interrupted export never leaves a half-written file.
    """
    from rolling_bonxai.export import export_store, export_upstream

    console = _stdout()
    fmt = _export_format(out, fmt)
    with _mapped_errors(), _store_as_folder(store) as folder:
        box = _parse_bbox(bbox) if bbox is not None else None
        if fmt is ExportFormat.bonxai:
            if free or probability or box is not None:
                raise _fail("--free, --probability and --bbox apply to ply and pcd only")
            upstream = export_upstream(folder, out)
            console.print(
                f"wrote {upstream.cells:,} cells to {out} (upstream Bonxai ProbabilisticMap, "
                f"{upstream.resolution:g} m; {upstream.clamped} log-odds clamped to 28 bits)",
                highlight=False,
            )
            bad = list(upstream.bad_chunks)
        else:
            report = export_store(
                folder,
                out,
                fmt="ply" if fmt is ExportFormat.ply else "pcd",
                include_free=free,
                with_probability=probability,
                bbox_m=box,
                threshold_logodds=_threshold_logodds(threshold),
                binary=binary,
            )
            what = "occupied voxel centres" if not free else "voxel centres"
            extra = f" ({report.occupied:,} occupied, {report.free:,} free)" if free else ""
            console.print(
                f"wrote {report.points:,} {what} to {out}{extra}; {report.chunks_read} chunks read",
                highlight=False,
            )
            bad = list(report.bad_chunks)
    for chunk in bad:
        console.print(f"not exported: {chunk.path}: {chunk.reason}", highlight=False)
    if bad:
        raise _fail(f"{len(bad)} chunk files could not be read and were left out", EXIT_FAILED)


def _parse_bbox(text: str) -> tuple[float, float, float, float, float, float]:
    from rolling_bonxai.errors import ConfigError

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 6 or not all(map(math.isfinite, values)):
        raise ConfigError(f"--bbox {text!r}: expected six numbers x0,y0,z0,x1,y1,z1 (metres)")
    x0, y0, z0, x1, y1, z1 = values
    if x1 < x0 or y1 < y0 or z1 < z0:
        raise ConfigError(f"--bbox {text!r}: the second corner must not be below the first")
    return x0, y0, z0, x1, y1, z1


@app.command("import-cpp", short_help="A C++ Rolling-Bonxai folder into a store.")
def import_cpp(
    source: Annotated[Path, typer.Argument(help="C++ Rolling-Bonxai chunk folder (read only).")],
    destination: Annotated[Path, typer.Argument(help="New chunk store folder to write.")],
    params: Annotated[
        Path | None,
        typer.Option(help="Parameters YAML giving the resolution and chunk size of the source."),
    ] = None,
    resolution: Annotated[
        float | None, typer.Option(help="Voxel edge of the source, metres (overrides --params).")
    ] = None,
    chunk_size: Annotated[
        float | None, typer.Option(help="Chunk edge of the source, metres (overrides --params).")
    ] = None,
) -> None:
    """Convert a C++ Rolling-Bonxai folder into a store, every voxel in the chunk that owns it.

    The C++ map stored some voxels in a neighbouring chunk (and some twice); read as they
    are, those would be lost. Duplicates keep the copy with the largest |log-odds|.
    """
    from rolling_bonxai.export import import_cpp_folder

    console = _stdout()
    with _mapped_errors():
        overrides: dict[str, object] = {}
        if resolution is not None:
            overrides["occupancy.resolution"] = resolution
        if chunk_size is not None:
            overrides["rolling.coordinate_system.chunk_size"] = chunk_size
        p = _load_params(params, overrides)
        report = import_cpp_folder(
            source,
            destination,
            resolution=p.occupancy.resolution,
            chunk_size=p.rolling.coordinate_system.chunk_size,
        )
    sys.stdout.write(json.dumps(report.to_json(), indent=2) + "\n")
    console.print(
        f"imported {report.cells_written:,} cells into {destination} "
        f"({report.cells_moved:,} moved to the chunk that owns them)",
        highlight=False,
    )


@app.command("import-bonxai", short_help="An upstream Bonxai file into a store.")
def import_bonxai(
    grid_file: Annotated[Path, typer.Argument(help="Upstream Bonxai ProbabilisticMap file.")],
    destination: Annotated[Path, typer.Argument(help="New chunk store folder to write.")],
    chunk_size: Annotated[
        float, typer.Option(help="Chunk edge, metres (a whole number of voxels).")
    ] = 5.0,
) -> None:
    """Turn an upstream Bonxai ProbabilisticMap file into a chunk store."""
    from rolling_bonxai.export import import_upstream_to_store

    with _mapped_errors():
        report = import_upstream_to_store(grid_file, destination, chunk_size=chunk_size)
    _stdout().print(
        f"imported {report.cells:,} cells into {report.chunks_written} chunks in {destination}",
        highlight=False,
    )


store_app = typer.Typer(help="Move maps between chunk stores (folders and databases).")
app.add_typer(store_app, name="store")


@store_app.command("copy", short_help="Copy a map between a folder and a database.")
def store_copy(
    source: Annotated[
        str, typer.Argument(help="Folder, file:///path or postgresql://...?map= URL (read only).")
    ],
    destination: Annotated[
        str, typer.Argument(help="Folder or postgresql://...?map= URL to write (empty, or new).")
    ],
    replace: Annotated[
        bool,
        typer.Option(
            "--replace",
            help="Allow a destination that holds chunks: the source's chunks replace those of "
            "the same key (no merge).",
        ),
    ] = False,
) -> None:
    """Copy a map between a folder and a database (either way), then verify every chunk.

    The chunk bytes are copied unchanged and read back from the destination to compare.
    The destination gets the source's resolution and chunk size (a destination made with
    another geometry is refused). Exits 1 if a source chunk could not be read.
    """
    from rolling_bonxai.storage.copy import copy_store

    console = _stdout()
    with _mapped_errors():
        report = copy_store(source, destination, replace=replace)
    console.print(
        f"copied {report.chunks:,} chunks ({_mb(report.bytes)}) from {report.source} to "
        f"{report.destination}; {report.verified:,} verified identical",
        highlight=False,
    )
    if report.replaced:
        console.print(f"replaced {len(report.replaced):,} chunks", highlight=False)
    for key, reason in report.unreadable:
        console.print(f"not copied: {key}: {reason}", highlight=False)
    if report.unreadable:
        raise _fail(f"{len(report.unreadable)} chunks could not be read", EXIT_FAILED)


@app.command("dump-params", short_help="The default parameters as a ROS 2 params YAML.")
def dump_params_command(
    out: Annotated[
        Path | None, typer.Option(help="Write to this file instead of standard output.")
    ] = None,
) -> None:
    """Print the default parameters as a ROS 2 parameters YAML file (what --params reads)."""
    from rolling_bonxai.config import dump_params

    text = dump_params()
    if out is None:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
        return
    with _mapped_errors():
        out.write_text(text, encoding="utf-8")
    _stderr().print(f"wrote {out}", highlight=False)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI and return its exit code (the ``rolling-bonxai`` console script).

    Args:
        argv: Arguments without the program name (default: ``sys.argv[1:]``).
    """
    from rolling_bonxai.export.endpoint import with_default_endpoint

    try:
        app(
            args=with_default_endpoint(sys.argv[1:] if argv is None else argv),
            prog_name="rolling-bonxai",
        )
    except SystemExit as exc:
        code = exc.code
        if code is None:
            return EXIT_OK
        return code if isinstance(code, int) else EXIT_FAILED
    return EXIT_OK
