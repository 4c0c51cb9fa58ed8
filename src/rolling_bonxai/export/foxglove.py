"""A live Foxglove view of the map with no bridge, and the same channels recorded to MCAP.

:class:`LiveView` pulls from a :class:`~rolling_bonxai.pipeline.ServerCore` (it only reads
it) and publishes, with Foxglove's own schemas:

========================================  ==========================  ======================
topic                                     schema                      when
========================================  ==========================  ======================
``/rolling_bonxai/occupied_voxels``       ``foxglove.PointCloud``     map rate, map changed
``/rolling_bonxai/chunk_markers``         ``foxglove.SceneUpdate``    map rate, boxes changed
``/rolling_bonxai/trajectory``            ``foxglove.SceneUpdate``    map rate, path grew
``/tf``                                   ``foxglove.FrameTransforms``  pose rate, pose moved
``/rolling_bonxai/chunk_stats``           JSON                        map rate, changed
``/rolling_bonxai/quick_occupancy_stats`` JSON                        map rate, changed
``/rolling_bonxai/transition_state``      JSON                        map rate, changed
``/rolling_bonxai/server_counters``       JSON                        map rate, changed
========================================  ==========================  ======================

Rates follow the caller's clock (``now_ns``: wall time live, bag time offline). The view as
a whole keeps to a share of the mapping time (``max_share``, a token bucket): every
publication spends the wall time it took, each second spent inserting clouds
(``ServerCounters.insert_s``) earns ``max_share`` seconds, and the point cloud, the one heavy
message, is only built when the bucket holds what the last cloud cost.
A big map is refreshed less often; it never stalls mapping. A viewer that connects late gets
the latest message of each channel when it subscribes (a latch per topic, for the WebSocket
only: the MCAP file gets each message once). The WebSocket and the MCAP file are two
separate Foxglove contexts.

``foxglove-sdk`` is the ``viz`` extra, imported when a :class:`LiveView` is created.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType, TracebackType
from typing import TYPE_CHECKING, Any, Final

from rolling_bonxai.errors import MissingExtraError, ViewerError
from rolling_bonxai.export._view_state import Bucket, SensorPath
from rolling_bonxai.export.endpoint import DEFAULT_ENDPOINT, parse_endpoint
from rolling_bonxai.pipeline.outputs import (
    TOPIC_CHUNK_MARKERS,
    TOPIC_CHUNK_STATS,
    TOPIC_OCCUPIED_VOXELS,
    TOPIC_QUICK_STATS,
    TOPIC_TRANSITION_STATE,
    ChunkStatsOut,
    Output,
    QuickStatsOut,
    RollingStateOut,
)
from rolling_bonxai.pipeline.server import timer_fired

if TYPE_CHECKING:
    from rolling_bonxai.pipeline.server import ServerCore


__all__ = [
    "JSON_TOPICS",
    "TOPIC_SERVER_COUNTERS",
    "TOPIC_TF",
    "TOPIC_TRAJECTORY",
    "VIEW_TOPICS",
    "LiveView",
    "ViewRates",
    "ViewStats",
    "require_foxglove",
]

log = logging.getLogger(__name__)

TOPIC_TRAJECTORY: Final = "/rolling_bonxai/trajectory"
TOPIC_TF: Final = "/tf"
TOPIC_SERVER_COUNTERS: Final = "/rolling_bonxai/server_counters"

JSON_TOPICS: Final[dict[str, str]] = {
    TOPIC_CHUNK_STATS: "rolling_bonxai_msgs/ChunkStats",
    TOPIC_QUICK_STATS: "rolling_bonxai_msgs/QuickOccupancyStats",
    TOPIC_TRANSITION_STATE: "rolling_bonxai_msgs/RollingState",
    TOPIC_SERVER_COUNTERS: "rolling_bonxai/ServerCounters",
}
"""JSON channels and the title of their JSON Schema."""

VIEW_TOPICS: Final[tuple[str, ...]] = (
    TOPIC_OCCUPIED_VOXELS,
    TOPIC_CHUNK_MARKERS,
    TOPIC_TRAJECTORY,
    TOPIC_TF,
    *JSON_TOPICS,
)
"""Every channel a :class:`LiveView` advertises (and records)."""


def require_foxglove() -> ModuleType:
    """Import ``foxglove`` (foxglove-sdk).

    Raises:
        MissingExtraError: if foxglove-sdk is not installed.
    """
    try:
        import foxglove
    except ImportError as err:
        raise MissingExtraError(
            "foxglove-sdk is not installed: install rolling-bonxai[viz] for --foxglove/--mcap"
        ) from err
    return foxglove


@dataclass(frozen=True, slots=True)
class ViewRates:
    """How often a :class:`LiveView` publishes, at most.

    Attributes:
        map_hz: Occupied voxels, chunk boxes, trajectory and statistics, Hz (> 0); each is
            sent only when it changed since the last time.
        pose_hz: Sensor pose (``/tf``), Hz (> 0); sent when the pose moved.
        max_share: Share of the mapping time (inserts) the whole view may take, in (0, 1]:
            the point cloud is held back while the view is over it. None: no budget, the
            cloud follows ``map_hz`` alone (deterministic recordings).
    """

    map_hz: float = 1.0
    pose_hz: float = 10.0
    max_share: float | None = 0.04

    def __post_init__(self) -> None:
        if not (self.map_hz > 0.0 and self.pose_hz > 0.0):
            raise ValueError(f"rates must be > 0 Hz, got map {self.map_hz}, pose {self.pose_hz}")
        if self.max_share is not None and not 0.0 < self.max_share <= 1.0:
            raise ValueError(f"max_share must be in (0, 1] or None, got {self.max_share}")


@dataclass(slots=True)
class ViewStats:
    """What a :class:`LiveView` did (running totals).

    Attributes:
        updates: Calls of :meth:`LiveView.update`.
        messages: Messages logged per topic (each counted once, however many sinks).
        clouds_skipped_budget: Point clouds held back by the time budget.
        resent_on_subscribe: Latched messages re-sent to late subscribers.
        seconds: Wall time spent inside ``update`` / ``publish_all``, seconds.
        cloud_seconds: Of which building and logging point clouds, seconds.
    """

    updates: int = 0
    messages: dict[str, int] | None = None
    clouds_skipped_budget: int = 0
    resent_on_subscribe: int = 0
    seconds: float = 0.0
    cloud_seconds: float = 0.0

    def count(self, topic: str) -> None:
        """Count one message on ``topic``."""
        if self.messages is None:
            self.messages = {}
        self.messages[topic] = self.messages.get(topic, 0) + 1


class _Sink:
    """One Foxglove context with a channel per view topic."""

    def __init__(self, fox: ModuleType, context: Any) -> None:
        from foxglove.channels import FrameTransformsChannel, PointCloudChannel, SceneUpdateChannel

        from rolling_bonxai.export import foxglove_messages as fm

        self.context = context
        self.channels: dict[str, Any] = {
            TOPIC_OCCUPIED_VOXELS: PointCloudChannel(TOPIC_OCCUPIED_VOXELS, context=context),
            TOPIC_CHUNK_MARKERS: SceneUpdateChannel(TOPIC_CHUNK_MARKERS, context=context),
            TOPIC_TRAJECTORY: SceneUpdateChannel(TOPIC_TRAJECTORY, context=context),
            TOPIC_TF: FrameTransformsChannel(TOPIC_TF, context=context),
        }
        schema_types: dict[str, type] = {
            TOPIC_CHUNK_STATS: ChunkStatsOut,
            TOPIC_QUICK_STATS: QuickStatsOut,
            TOPIC_TRANSITION_STATE: RollingStateOut,
        }
        from rolling_bonxai.pipeline.server import ServerCounters

        schema_types[TOPIC_SERVER_COUNTERS] = ServerCounters
        for topic, title in JSON_TOPICS.items():
            schema = fm.json_schema(schema_types[topic], title)
            self.channels[topic] = fox.Channel(
                topic, schema=schema, message_encoding="json", context=context
            )

    def log(self, topic: str, message: Any, log_time_ns: int) -> None:
        self.channels[topic].log(message, log_time=max(int(log_time_ns), 0))

    def close(self) -> None:
        for channel in self.channels.values():
            channel.close()


class _Latch:
    """The latest message per topic, re-sent to a WebSocket client when it subscribes.

    Implements foxglove's ``ServerListener`` protocol (called on the SDK's threads).
    """

    def __init__(self, stats: ViewStats) -> None:
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[Any, int]] = {}
        self._sink: _Sink | None = None
        self._stats = stats

    def attach(self, sink: _Sink) -> None:
        self._sink = sink

    def keep(self, topic: str, message: Any, log_time_ns: int) -> None:
        with self._lock:
            self._latest[topic] = (message, log_time_ns)

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            latest = self._latest.get(str(channel.topic))
        if latest is None or self._sink is None:
            return
        self._sink.log(str(channel.topic), latest[0], latest[1])
        self._stats.resent_on_subscribe += 1

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None


class LiveView:
    """Publish a server core's map to Foxglove live (WebSocket) and/or into an MCAP file.

    Call :meth:`update` after each cloud (it is cheap when nothing is due) and
    :meth:`publish_all` once at the end (a final snapshot); :meth:`close` stops the server and
    finishes the file. Usable as a context manager.

    Args:
        server: ``HOST:PORT`` to serve on (127.0.0.1:8765 by default; port 0 picks a free
            one, see :attr:`port`), or None for no live server.
        mcap_path: MCAP file to record the same channels into (overwritten), or None.
        rates: Publication rates and the view's time budget.
        sensor_frame_id: Name of the sensor frame in ``/tf`` (child of the map frame).
        trajectory_points: The path is thinned to at most this many points per message.
        trajectory_spacing_m: A sensor position is added to the path when it lies at least
            this far from the previous one, metres.

    Raises:
        MissingExtraError: if foxglove-sdk is not installed.
        ValueError: on a bad ``server`` address or neither output asked for.
        ViewerError: if the server cannot listen there or the MCAP file cannot be created.
    """

    def __init__(
        self,
        *,
        server: str | None = DEFAULT_ENDPOINT,
        mcap_path: Path | None = None,
        rates: ViewRates | None = None,
        sensor_frame_id: str = "sensor",
        trajectory_points: int = 2000,
        trajectory_spacing_m: float = 0.1,
    ) -> None:
        if server is None and mcap_path is None:
            raise ValueError("LiveView needs a server address, an MCAP path or both")
        fox = require_foxglove()
        from rolling_bonxai.export import foxglove_messages

        self._fm = foxglove_messages
        self._rates = rates or ViewRates()
        self._sensor_frame_id = sensor_frame_id
        self._trajectory_points = trajectory_points
        self._stats = ViewStats()
        self._latch = _Latch(self._stats)
        self._sinks: list[_Sink] = []
        self._server: Any = None
        self._writer: Any = None
        self._host: str | None = None
        self._closed = False
        # change tracking
        self._map_ns: int | None = None
        self._pose_ns: int | None = None
        self._bucket = Bucket(self._rates.max_share)
        self._mapped_at_cloud: int | None = None
        self._chunk_layout: tuple[tuple[Any, ...], ...] | None = None
        self._path = SensorPath(trajectory_points, trajectory_spacing_m)
        self._mapped_at_path: int | None = None
        self._pose: bytes | None = None
        self._docs: dict[str, dict[str, Any]] = {}
        try:
            if server is not None:
                self._start_server(fox, server)
            if mcap_path is not None:
                self._open_mcap(fox, Path(mcap_path))
        except BaseException:
            self.close()
            raise

    def _start_server(self, fox: ModuleType, address: str) -> None:
        host, port = parse_endpoint(address)
        context = fox.Context()
        sink = _Sink(fox, context)
        try:
            self._server = fox.start_server(
                name="rolling-bonxai",
                host=host,
                port=port,
                server_listener=self._latch,
                context=context,
            )
        except Exception as err:
            sink.close()
            raise ViewerError(
                f"cannot start the Foxglove server on {host}:{port}: {err}; "
                "pick another address with --foxglove HOST:PORT (port 0 = any free port)"
            ) from err
        self._host = host
        self._latch.attach(sink)
        self._sinks.append(sink)
        log.info("Foxglove server listening on ws://%s:%d", host, self.port)

    def _open_mcap(self, fox: ModuleType, path: Path) -> None:
        context = fox.Context()
        sink = _Sink(fox, context)
        try:
            self._writer = fox.open_mcap(path, allow_overwrite=True, context=context)
        except Exception as err:
            sink.close()
            raise ViewerError(
                f"cannot create the MCAP file {path}: {err}; check that its folder exists "
                "and is writable"
            ) from err
        self._sinks.append(sink)
        log.info("recording the view to %s", path)

    # ---------------------------------------------------------------- properties
    @property
    def port(self) -> int | None:
        """The port the server listens on (None without a server)."""
        return None if self._server is None else int(self._server.port)

    @property
    def url(self) -> str | None:
        """``ws://HOST:PORT`` of the server (None without a server)."""
        if self._server is None or self._host is None:
            return None
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"ws://{host}:{self.port}"

    @property
    def stats(self) -> ViewStats:
        """Running totals (a live object)."""
        return self._stats

    # ------------------------------------------------------------------ publish
    def update(self, core: ServerCore, now_ns: int) -> None:
        """Publish what is due at ``now_ns`` and changed since the last time.

        Args:
            core: The server core to read (never modified).
            now_ns: The caller's clock, ns (wall time live, bag time offline); also the
                messages' stamps and MCAP log times.
        """
        if self._closed:
            return
        started = time.perf_counter()
        self._bucket.earn(core.counters.insert_s)
        self._stats.updates += 1
        self._track_path(core)
        if timer_fired(self._pose_ns, now_ns, round(1e9 / self._rates.pose_hz)):
            self._pose_ns = now_ns
            self._publish_pose(core, now_ns, force=False)
        if timer_fired(self._map_ns, now_ns, round(1e9 / self._rates.map_hz)):
            self._map_ns = now_ns
            self._publish_map(core, now_ns, force=False)
        spent = time.perf_counter() - started
        self._bucket.spend(spent)
        self._stats.seconds += spent

    def write_outputs(self, core: ServerCore, outputs: list[Output], now_ns: int) -> None:
        """The mapping loop's sink hook: :meth:`update` (the view pulls what it shows)."""
        self.update(core, now_ns)

    def finish(self, core: ServerCore, now_ns: int) -> None:
        """The mapping loop's end-of-run hook: a final snapshot of every channel."""
        self.publish_all(core, now_ns)

    def publish_all(self, core: ServerCore, now_ns: int) -> None:
        """Publish every channel now, changed or not, ignoring rates and the budget."""
        if self._closed:
            return
        started = time.perf_counter()
        self._track_path(core)
        self._publish_pose(core, now_ns, force=True)
        self._publish_map(core, now_ns, force=True)
        spent = time.perf_counter() - started
        self._bucket.spend(spent)
        self._stats.seconds += spent

    def _log(self, topic: str, message: Any, now_ns: int) -> None:
        for sink in self._sinks:
            sink.log(topic, message, now_ns)
        self._latch.keep(topic, message, now_ns)
        self._stats.count(topic)

    def _track_path(self, core: ServerCore) -> None:
        mapped = core.counters.clouds_mapped
        pose = core.last_pose
        if mapped == self._mapped_at_path or pose is None:
            return
        self._mapped_at_path = mapped
        self._path.add(float(pose[0, 3]), float(pose[1, 3]), float(pose[2, 3]))

    def _publish_pose(self, core: ServerCore, now_ns: int, *, force: bool) -> None:
        pose = core.last_pose
        if pose is None:
            return
        raw = pose.tobytes()
        if not force and raw == self._pose:
            return
        self._pose = raw
        message = self._fm.sensor_transform(pose, core.frame_id, self._sensor_frame_id, now_ns)
        self._log(TOPIC_TF, message, now_ns)

    def _publish_map(self, core: ServerCore, now_ns: int, *, force: bool) -> None:
        self._publish_cloud(core, now_ns, force=force)
        m = core.map
        layout = (tuple(m.active_chunks()), tuple(m.dirty_chunks()), tuple(m.pending_chunks()))
        if force or layout != self._chunk_layout:
            self._chunk_layout = layout
            markers = core.chunk_markers(now_ns)
            self._log(TOPIC_CHUNK_MARKERS, self._fm.chunk_scene(markers), now_ns)
        if self._path.changed or (force and self._path.size):
            scene = self._fm.trajectory_scene(
                self._path.positions(), core.frame_id, now_ns, max_points=self._trajectory_points
            )
            self._path.changed = False
            self._log(TOPIC_TRAJECTORY, scene, now_ns)
        values: dict[str, Any] = {
            TOPIC_CHUNK_STATS: core.chunk_stats(now_ns),
            TOPIC_QUICK_STATS: core.quick_stats(now_ns),
            TOPIC_TRANSITION_STATE: core.rolling_state(now_ns),
        }
        for topic, value in values.items():
            self._publish_json(topic, self._fm.json_document(value), now_ns, force=force)
        counters = self._fm.json_document(core.counters)
        self._publish_json(TOPIC_SERVER_COUNTERS, counters, now_ns, force=force)

    def _publish_json(self, topic: str, doc: dict[str, Any], now_ns: int, *, force: bool) -> None:
        # A stats message always carries the new stamp: compare the rest.
        same = {k: v for k, v in doc.items() if k != "stamp_ns"}
        previous = self._docs.get(topic)
        if not force and previous is not None and previous == same:
            return
        self._docs[topic] = same
        self._log(topic, json.dumps(doc).encode("utf-8"), now_ns)

    def _publish_cloud(self, core: ServerCore, now_ns: int, *, force: bool) -> None:
        mapped = core.counters.clouds_mapped
        if not force and mapped == self._mapped_at_cloud:
            return
        if not force and not self._bucket.affords_cloud():
            self._stats.clouds_skipped_budget += 1
            return
        started = time.perf_counter()
        cloud = core.occupied_voxels(now_ns)
        message = self._fm.point_cloud(cloud.points_m, cloud.rgb, core.frame_id, now_ns)
        self._log(TOPIC_OCCUPIED_VOXELS, message, now_ns)
        self._mapped_at_cloud = mapped
        spent = time.perf_counter() - started
        self._stats.cloud_seconds += spent
        self._bucket.cloud_cost_s = spent

    # -------------------------------------------------------------------- close
    def close(self) -> None:
        """Stop the server and finish the MCAP file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._server is not None:
            self._server.stop()
        if self._writer is not None:
            self._writer.close()
        for sink in self._sinks:
            sink.close()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
