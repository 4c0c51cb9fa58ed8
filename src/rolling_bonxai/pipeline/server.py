"""The server core: the node's cloud callback and its outputs, with no transport in it.

For each cloud (SPEC C10.1 with A12/A13) it looks up ``frame_id ← cloud frame`` at the
cloud's stamp (or takes the pose the source gave), transforms the points into the map frame,
and inserts them with the sensor origin at the transform's translation; the rolling map drops
non-finite points and applies the inclusive ``occupancy_min_z``/``occupancy_max_z`` filter.
TF failures are counted and the cloud is skipped. The outputs are plain data
(:mod:`rolling_bonxai.pipeline.outputs`); their rates follow ``stats.publish_rate`` and the
original's 1 s marker period, driven by the caller's clock (wall time live, bag time offline),
so a cloud replayed from a bag and the same cloud received live give the same map and the
same outputs.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.config import RollingParams
from rolling_bonxai.pipeline.outputs import (
    ChunkBox,
    ChunkMarkersOut,
    ChunkStatsOut,
    OccupiedVoxelsOut,
    Output,
    QuickStatsOut,
    RollingStateOut,
)
from rolling_bonxai.pipeline.source import Frame
from rolling_bonxai.rolling_map import RollingOccupancyMap, UpdateStats

if TYPE_CHECKING:
    from rolling_bonxai.adapters.pointcloud2 import PointCloud2
    from rolling_bonxai.adapters.tf import TfBuffer

__all__ = ["CloudResult", "ServerCore", "ServerCounters", "timer_fired", "window_reach_m"]

log = logging.getLogger(__name__)

MARKER_PERIOD_NS: Final = 1_000_000_000
"""The original's visualization timer: chunk markers and transition state every second."""
_MIB: Final = 1024.0 * 1024.0
_TRAJECTORY_LENGTH: Final = 100_000  # sensor positions kept for viewers (bounded memory)

CloudStatus = Literal["mapped", "tf_failed", "bad_cloud"]


@dataclass(slots=True)
class ServerCounters:
    """Running counts of a server (what the replay summary and the node's stats report).

    Attributes:
        clouds: Clouds received.
        clouds_mapped: Clouds inserted into the map.
        points: Points received (rows of every cloud, including those dropped).
        points_nonfinite: Rows dropped for NaN/Inf coordinates.
        points_outside_z: Rows dropped by the occupancy_min_z/occupancy_max_z filter.
        points_dropped: Endpoints outside the in-memory window (their rays still count).
        tf_failures: Clouds skipped because their transform was not available.
        bad_clouds: Clouds that could not be decoded (malformed messages, unreadable scans).
        clouds_dropped_queue: Clouds a live front end dropped because mapping was busy.
        insert_s: Time spent in the map's inserts, seconds.
    """

    clouds: int = 0
    clouds_mapped: int = 0
    points: int = 0
    points_nonfinite: int = 0
    points_outside_z: int = 0
    points_dropped: int = 0
    tf_failures: int = 0
    bad_clouds: int = 0
    clouds_dropped_queue: int = 0
    insert_s: float = 0.0


@dataclass(frozen=True, slots=True)
class CloudResult:
    """What happened to one cloud.

    Attributes:
        status: ``mapped``, ``tf_failed`` or ``bad_cloud``.
        update: The map update (None unless mapped).
        map_from_sensor: (4, 4) pose used (None unless mapped).
        message: Why the cloud was skipped, for logs.
    """

    status: CloudStatus
    update: UpdateStats | None = None
    map_from_sensor: NDArray[np.float64] | None = None
    message: str = ""


@dataclass(slots=True)
class _Timers:
    stats_ns: int | None = None
    markers_ns: int | None = None


class ServerCore:
    """Map clouds and produce the node's outputs.

    Args:
        params: All parameters (``frame_id``, the map, ``stats.*``).
        deterministic: Wait for the wanted chunks before each insert, so offline runs give
            the same map on any machine speed. Live mapping leaves it off (never waits).
        tf: The TF buffer to look poses up in (a new one by default).
    """

    def __init__(
        self,
        params: RollingParams,
        *,
        deterministic: bool = False,
        tf: TfBuffer | None = None,
    ) -> None:
        self._params = params
        self._tf = tf
        self._map = RollingOccupancyMap(params, deterministic=deterministic)
        self._counters = ServerCounters()
        self._timers = _Timers()
        self._trajectory: deque[tuple[float, float, float]] = deque(maxlen=_TRAJECTORY_LENGTH)
        self._last_pose: NDArray[np.float64] | None = None

    # ------------------------------------------------------------------ context
    def __enter__(self) -> ServerCore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Close the map: every dirty chunk is saved (see ``RollingOccupancyMap.close``)."""
        self._map.close()

    # --------------------------------------------------------------- properties
    @property
    def params(self) -> RollingParams:
        """The parameters."""
        return self._params

    @property
    def map(self) -> RollingOccupancyMap:
        """The rolling map (queries are safe from other threads)."""
        return self._map

    @property
    def tf(self) -> TfBuffer:
        """The TF buffer (created on first use: sources with poses never need one)."""
        if self._tf is None:
            from rolling_bonxai.adapters.tf import TfBuffer

            self._tf = TfBuffer()
        return self._tf

    @property
    def counters(self) -> ServerCounters:
        """Running counts (a live object; copy it to keep a snapshot)."""
        return self._counters

    @property
    def frame_id(self) -> str:
        """The map frame every output is in."""
        return self._params.frame_id

    @property
    def last_pose(self) -> NDArray[np.float64] | None:
        """(4, 4) map_from_sensor of the last mapped cloud, or None."""
        return self._last_pose

    def trajectory(self) -> NDArray[np.float64]:
        """(K, 3) float64 sensor positions of the mapped clouds (the latest 100k), metres."""
        positions = self._trajectory.copy()  # one atomic copy: safe from any thread
        if not positions:
            return np.zeros((0, 3), dtype=np.float64)
        return np.asarray(positions, dtype=np.float64)

    # ------------------------------------------------------------------- inputs
    def on_tf_message(self, message: Any, *, static: bool) -> None:
        """Ingest a ``tf2_msgs/TFMessage`` (``/tf`` or ``/tf_static``)."""
        self.tf.ingest_tf_message(message, static=static)

    def on_pointcloud2(self, cloud: PointCloud2, *, index: int = 0) -> CloudResult:
        """Decode a PointCloud2 and map it; a malformed cloud is counted and skipped."""
        from rolling_bonxai.adapters.pointcloud2 import decode_xyz
        from rolling_bonxai.errors import RollingBonxaiError

        try:
            points = decode_xyz(cloud)
        except (RollingBonxaiError, ValueError) as err:
            return self.on_bad_cloud(str(err))
        frame = Frame(points, cloud.frame_id, cloud.stamp_ns, index=index)
        return self.on_frame(frame)

    def on_bad_cloud(self, reason: str) -> CloudResult:
        """Count a cloud that could not be read (the caller logs it)."""
        self._counters.clouds += 1
        self._counters.bad_clouds += 1
        return CloudResult("bad_cloud", message=reason)

    def on_frame(self, frame: Frame) -> CloudResult:
        """Map one cloud: pose lookup, transform, filter, insert.

        Raises:
            ValueError: if ``frame.points`` is not an (N, 3) array (a programming error of
                the source, not bad data).
        """
        points = np.asarray(frame.points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"frame points must be (N, 3), got shape {points.shape}")
        counters = self._counters
        counters.clouds += 1
        counters.points += int(points.shape[0])
        pose = frame.map_from_cloud
        if pose is None:
            pose_or_error = self._lookup(frame.frame_id, frame.stamp_ns)
            if isinstance(pose_or_error, str):
                counters.tf_failures += 1
                return CloudResult("tf_failed", message=pose_or_error)
            pose = pose_or_error
        if not np.all(np.isfinite(pose)):
            counters.tf_failures += 1
            return CloudResult("tf_failed", message=f"non-finite pose for '{frame.frame_id}'")
        origin = pose[:3, 3] if frame.sensor_origin_m is None else frame.sensor_origin_m
        map_points = _transform(points, pose)
        started = time.perf_counter()
        update = self._map.insert_point_cloud(map_points, origin)
        counters.insert_s += time.perf_counter() - started
        counters.clouds_mapped += 1
        counters.points_nonfinite += update.points_nonfinite
        counters.points_outside_z += update.points_outside_z
        counters.points_dropped += update.dropped_points
        self._last_pose = pose
        self._trajectory.append((float(origin[0]), float(origin[1]), float(origin[2])))
        return CloudResult("mapped", update=update, map_from_sensor=pose)

    def _lookup(self, cloud_frame: str, stamp_ns: int) -> NDArray[np.float64] | str:
        """map_from_cloud at ``stamp_ns``, or the reason it is not available."""
        if cloud_frame.lstrip("/") == self.frame_id.lstrip("/"):
            return np.eye(4)
        from rolling_bonxai.adapters.tf import TfError

        try:
            transform = self.tf.lookup_transform(self.frame_id, cloud_frame, stamp_ns)
        except TfError as err:
            return str(err)
        return np.asarray(transform.as_matrix(), dtype=np.float64)

    # ------------------------------------------------------------------ outputs
    def outputs_due(self, now_ns: int) -> list[Output]:
        """The outputs whose timer fired at ``now_ns`` (the first call returns all of them).

        Statistics (and occupied voxels) come every ``1 / stats.publish_rate`` s when
        ``stats.enable_stats``; chunk markers and the transition state every second.
        """
        due: list[Output] = []
        stats = self._params.stats
        if stats.enable_stats:
            period_ns = round(1e9 / stats.publish_rate)
            if timer_fired(self._timers.stats_ns, now_ns, period_ns):
                self._timers.stats_ns = now_ns
                due.extend([self.chunk_stats(now_ns), self.quick_stats(now_ns)])
                if stats.publish_occupied_voxels:
                    due.append(self.occupied_voxels(now_ns))
        if timer_fired(self._timers.markers_ns, now_ns, MARKER_PERIOD_NS):
            self._timers.markers_ns = now_ns
            due.extend([self.chunk_markers(now_ns), self.rolling_state(now_ns)])
        return due

    def all_outputs(self, stamp_ns: int) -> list[Output]:
        """Every output at once (a final snapshot, a late-joining viewer)."""
        outputs: list[Output] = [
            self.chunk_stats(stamp_ns),
            self.quick_stats(stamp_ns),
            self.occupied_voxels(stamp_ns),
            self.chunk_markers(stamp_ns),
            self.rolling_state(stamp_ns),
        ]
        return outputs

    def occupied_voxels(self, stamp_ns: int) -> OccupiedVoxelsOut:
        """Every occupied voxel in memory at its centre, coloured by height."""
        from rolling_bonxai.adapters.pointcloud2 import height_colors

        voxels = self._map.occupied_voxels()
        centres = ((voxels.astype(np.float64) + 0.5) * self._map.resolution).astype(np.float32)
        return OccupiedVoxelsOut(stamp_ns, self.frame_id, centres, height_colors(centres[:, 2]))

    def chunk_markers(self, stamp_ns: int) -> ChunkMarkersOut:
        """One box per active chunk (dirty green, clean blue) and per pending load (grey)."""
        coords = self._map.coordinate_system
        size = coords.chunk_size
        dirty = set(self._map.dirty_chunks())
        boxes: list[ChunkBox] = []
        for key in self._map.active_chunks():
            status: Literal["dirty", "clean"] = "dirty" if key in dirty else "clean"
            boxes.append(ChunkBox(key, _centre(coords.chunk_center(key)), size, status))
        for key in self._map.pending_chunks():
            boxes.append(ChunkBox(key, _centre(coords.chunk_center(key)), size, "pending"))
        return ChunkMarkersOut(stamp_ns, self.frame_id, tuple(boxes))

    def chunk_stats(self, stamp_ns: int) -> ChunkStatsOut:
        """Active, dirty and clean chunk counts."""
        stats = self._map.stats()
        return ChunkStatsOut(
            stamp_ns, self.frame_id, stats.active_chunks, stats.dirty_chunks, stats.clean_chunks
        )

    def quick_stats(self, stamp_ns: int) -> QuickStatsOut:
        """The original's quick statistics (memory in MiB, cell and insertion counts)."""
        occupancy = self._map.stats().occupancy
        total = occupancy.total_memory_bytes / _MIB
        grid = occupancy.grid_memory_bytes / _MIB
        return QuickStatsOut(
            stamp_ns=stamp_ns,
            frame_id=self.frame_id,
            total_memory_mib=total,
            grid_memory_mib=grid,
            buffer_memory_mib=max(total - grid, 0.0),
            total_active_cells=occupancy.total_active_cells,
            total_insertions=occupancy.total_insertions,
            hit_points_added=occupancy.hit_points_added,
            miss_points_added=occupancy.miss_points_added,
            has_data=occupancy.has_data,
        )

    def rolling_state(self, stamp_ns: int) -> RollingStateOut:
        """The transition manager's state name."""
        return RollingStateOut(stamp_ns, self.frame_id, self._map.transition_state.name)

    # ------------------------------------------------------------------ actions
    def clean_memory(self) -> tuple[bool, str]:
        """The clean-memory trigger: free spare memory without marking any chunk dirty.

        Returns:
            (success, message) as the ``std_srvs/Trigger`` response carries them.
        """
        freed = self._map.release_memory()
        message = f"RollingBonxai memory cleanup completed: {freed / _MIB:.1f} MiB released"
        log.info(message)
        return True, message


def timer_fired(last_ns: int | None, now_ns: int, period_ns: int) -> bool:
    """Whether a timer last fired at ``last_ns`` fires at ``now_ns`` (ns on one clock).

    It fires the first time, once ``period_ns`` has passed, and when the clock went back
    (a bag replayed again, a reset simulation clock).
    """
    return last_ns is None or now_ns - last_ns >= period_ns or now_ns < last_ns


def _centre(centre: Any) -> tuple[float, float, float]:
    flat = np.asarray(centre, dtype=np.float64).reshape(-1)
    return (float(flat[0]), float(flat[1]), float(flat[2]))


def _transform(points: NDArray[Any], pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) float64 ``pose @ p`` for (N, 3) points (NaN rows stay NaN)."""
    rotation = pose[:3, :3]
    translation = pose[:3, 3]
    if np.array_equal(rotation, np.eye(3)) and not np.any(translation):
        return np.asarray(points, dtype=np.float64)
    out: NDArray[np.float64] = np.asarray(points, dtype=np.float64) @ rotation.T
    out += translation
    return out


def window_reach_m(params: RollingParams) -> float:
    """How far the in-memory window surely reaches from the sensor, metres (Chebyshev).

    The sensor may stand anywhere in its reference chunk, so a neighbourhood of ``radius``
    chunks reaches at least ``radius * chunk_size`` in every direction.
    """
    return params.rolling.loading_policy.radius * params.rolling.coordinate_system.chunk_size
