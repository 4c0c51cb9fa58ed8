"""Replay recorded data into a map: PCD + KITTI folders and bags (ROS 1, ROS 2, MCAP).

Library code behind ``rolling-bonxai replay``: it never prints or exits. Every replay runs
the one mapping loop (:func:`rolling_bonxai.pipeline.run.run_mapping`) with the server core
in deterministic mode, so the same data gives the same store, cell for cell, on any
machine. Bags are opened and checked (readable, cloud topic present, TF present) before the
store is touched, so a bad bag never leaves a store behind.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from rolling_bonxai.config import RollingParams
from rolling_bonxai.errors import RollingBonxaiError
from rolling_bonxai.pipeline.run import (
    Notify,
    OnScan,
    OutputSink,
    RunSummary,
    ShouldStop,
    never_stop,
    no_notes,
    run_mapping,
)
from rolling_bonxai.pipeline.server import ServerCore, window_reach_m

__all__ = ["ReplayConfig", "ReplayResult", "is_scan_folder", "run_replay", "startup_warnings"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ReplayConfig:
    """Settings of :func:`run_replay`.

    Attributes:
        paths: One PCD + KITTI folder (``Scans/*.pcd`` and ``<poses>_poses.txt``), or one
            or more bags (ROS 1 ``.bag``, ROS 2 bag folders, ``.mcap`` files).
        params: Map parameters.
        topic: The PointCloud2 topic of the bags (None: ``topic_in``, or the only one).
        start: Skip the first N clouds (resume).
        max_scans: Stop after this many clouds (None: all).
        skip_bad: Count an unreadable cloud and go on instead of stopping.
        out_bag: Record the node's output topics into this ``.mcap`` file.
        poses: Pose file of a PCD folder: ``optimized`` or ``odom``.
        sensor_in_body_m: Sensor origin in a PCD folder's body frame, metres.
    """

    paths: Sequence[Path]
    params: RollingParams
    topic: str | None = None
    start: int = 0
    max_scans: int | None = None
    skip_bad: bool = False
    out_bag: Path | None = None
    poses: Literal["optimized", "odom"] = "optimized"
    sensor_in_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(slots=True)
class ReplayResult:
    """What a replay did: the run's figures plus what was recorded.

    Attributes:
        summary: The mapping figures.
        source: What was read (one line).
        recorded: Messages written to ``out_bag`` per topic (empty without it).
    """

    summary: RunSummary
    source: str
    recorded: dict[str, int]


def is_scan_folder(path: Path) -> bool:
    """True for a folder of PCD keyframes (``Scans/`` inside) rather than a bag."""
    return path.is_dir() and (path / "Scans").is_dir()


def startup_warnings(params: RollingParams) -> list[str]:
    """What a user should know before a run: nothing saved, a window smaller than the range."""
    notes = []
    # With a folder set but I/O off, the map itself warns when it is made (rolling_map).
    if not params.rolling.asyncio.enable_io and not params.rolling.storage.target.strip():
        notes.append(
            "warning: nothing will be saved: rolling.asyncio.enable_io is false, so chunks "
            "leaving the window are forgotten; pass --out DIR to keep the map"
        )
    reach = window_reach_m(params)
    max_range = params.sensor_model.max_range
    if reach < max_range:
        notes.append(
            f"warning: the in-memory window reaches only {reach:g} m from the sensor (radius "
            f"{params.rolling.loading_policy.radius} x "
            f"{params.rolling.coordinate_system.chunk_size:g} m chunks) but max_range is "
            f"{max_range:g} m: endpoints beyond the window are dropped (the share is reported "
            "after the first cloud)"
        )
    return notes


def run_replay(
    config: ReplayConfig,
    *,
    on_scan: OnScan | None = None,
    notify: Notify = no_notes,
    should_stop: ShouldStop = never_stop,
    sinks: Sequence[OutputSink] = (),
) -> ReplayResult:
    """Map every cloud of a folder or of bags, in order, and close the map.

    Args:
        config: What to read and the parameters.
        on_scan: Called after every mapped cloud with the progress so far.
        notify: One-line messages for the user.
        should_stop: Polled between clouds; True stops cleanly (everything is saved).
        sinks: Extra output sinks (a live viewer).

    Returns:
        The figures.

    Raises:
        RollingBonxaiError: bad parameters, an unreadable bag or a missing topic (raised
            before the store is opened), an unreadable cloud without ``skip_bad``, storage
            failures.
        ValueError: a malformed dataset folder.
    """
    from rolling_bonxai.grid import warmup

    paths = [Path(p) for p in config.paths]
    if not paths:
        raise ValueError("replay needs a folder or at least one bag")
    opened = _open_source(config, paths)
    source, closer, distance = opened
    try:
        for note in startup_warnings(config.params):
            notify(note)
        store = config.params.rolling.storage.target
        where = f"chunks are saved to {store}" if config.params.rolling.asyncio.enable_io else ""
        notify(f"replaying {source.describe()}" + (f"; {where}" if where else ""))
        warmup()
        all_sinks = list(sinks)
        recorder_sink = None
        if config.out_bag is not None:
            from rolling_bonxai.adapters.bag_replay import BagOutputSink

            recorder_sink = BagOutputSink(config.out_bag)
            all_sinks.append(recorder_sink)
        try:
            summary, _ = run_mapping(
                source,
                ServerCore(config.params, deterministic=True),
                sinks=all_sinks,
                skip_bad=config.skip_bad,
                total_distance_m=distance,
                on_scan=on_scan,
                notify=notify,
                should_stop=should_stop,
            )
        finally:
            if recorder_sink is not None:
                recorder_sink.close()
    finally:
        closer()
    recorded = recorder_sink.counts if recorder_sink is not None else {}
    return ReplayResult(summary, source.describe(), recorded)


def _open_source(
    config: ReplayConfig, paths: list[Path]
) -> tuple[Any, Callable[[], None], float | None]:
    """The source for ``paths``, a function that closes it, and the path length if known."""
    if len(paths) == 1 and is_scan_folder(paths[0]):
        from rolling_bonxai.adapters.pcd import ScanDataset, ScanFolderSource

        dataset = ScanDataset(
            paths[0], poses=config.poses, frame="body", sensor_in_body_m=config.sensor_in_body_m
        )
        folder = ScanFolderSource(dataset, start=config.start, max_scans=config.max_scans)
        return folder, _nothing, folder.path_length_m()
    from rolling_bonxai.adapters.bag import BagSource
    from rolling_bonxai.adapters.bag_replay import BagCloudSource

    topic = config.topic if config.topic is not None else config.params.topic_in
    bag = BagSource(paths, cloud_topic=topic if config.topic is not None else None)
    try:
        if config.topic is None and bag.cloud_topic != topic:
            log.info("topic_in %s is not in the bags; mapping %s", topic, bag.cloud_topic)
        _check_tf(bag, config.params.frame_id)
        source = BagCloudSource(bag, start=config.start, max_clouds=config.max_scans)
    except BaseException:
        bag.close()
        raise
    return source, bag.close, None


def _nothing() -> None:
    return None


def _check_tf(bag: Any, frame_id: str) -> None:
    """Refuse bags whose clouds cannot be placed in ``frame_id`` (no TF, other frame)."""
    from rolling_bonxai.adapters.bag import TF_STATIC_TOPIC, TF_TOPIC

    topics = bag.topics()
    if TF_TOPIC in topics or TF_STATIC_TOPIC in topics:
        return
    first = next((m for m in bag.messages() if m.topic == bag.cloud_topic), None)
    cloud_frame = getattr(getattr(getattr(first, "message", None), "header", None), "frame_id", "")
    if first is not None and str(cloud_frame).lstrip("/") == frame_id.lstrip("/"):
        return
    raise RollingBonxaiError(
        f"the bags have no /tf or /tf_static, so clouds in frame '{cloud_frame}' cannot be "
        f"placed in '{frame_id}': record TF with the clouds, or set frame_id to the clouds' "
        "frame (--set frame_id=...) if they are already in the map frame"
    )
