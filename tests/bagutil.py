"""Write small real bags with rosbags' own writers, for tests of anything that reads bags.

A :class:`BagScene` is plain data: clouds in a sensor frame, ``map -> body`` poses and a
static ``body -> sensor`` offset. :func:`write_bag` records it in any of :data:`FORMATS`:

- ``ros1``, ``ros1_lz4``: a ROS 1 ``.bag`` (uncompressed / lz4 chunks);
- ``ros2_sqlite3``, ``ros2_sqlite3_zstd``: a ROS 2 bag folder on sqlite3 (plain / per-message
  zstd);
- ``ros2_mcap``, ``ros2_mcap_zstd``: a ROS 2 bag folder on mcap (plain / whole-file zstd);
- ``mcap``: a bare ``.mcap`` file with zstd-compressed chunks (as ``ros2 bag`` writes it).

Timeline, in log time: one ``/tf_static`` message at the start, then for each cloud ``i`` a
``/tf`` pose at ``stamp_i - period/2`` and at ``stamp_i``, and the cloud (header stamp
``stamp_i``) logged ``latency_ns`` later.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FORMATS = (
    "ros1",
    "ros1_lz4",
    "ros2_sqlite3",
    "ros2_sqlite3_zstd",
    "ros2_mcap",
    "ros2_mcap_zstd",
    "mcap",
)
"""Every bag format :func:`write_bag` writes."""

CLOUD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
_TF2_MSG = "geometry_msgs/TransformStamped[] transforms\n"


@dataclass(frozen=True)
class Pose:
    """``parent_from_child`` at a stamp: translation (m) and unit quaternion (x, y, z, w)."""

    stamp_ns: int
    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation_xyzw: tuple[float, float, float, float]


@dataclass(frozen=True)
class BagScene:
    """What a bag holds, as plain data.

    Attributes:
        clouds: (N, 4) float32 x, y, z, intensity per cloud, in ``sensor_frame``, metres.
        cloud_stamps_ns: Header stamp of each cloud, ns since the epoch.
        cloud_log_ns: Log (receive) time of each cloud, ns.
        poses: Dynamic ``map -> body`` poses (``/tf``), in log-time order; log time = stamp.
        static: The ``body -> sensor`` offset (``/tf_static``), logged at ``start_ns``.
        cloud_topic: Topic of the clouds.
        other_clouds: Extra PointCloud2 topics and how many one-point clouds each gets.
    """

    clouds: list[NDArray[np.float32]]
    cloud_stamps_ns: list[int]
    cloud_log_ns: list[int]
    poses: list[Pose]
    static: Pose
    cloud_topic: str = "/points"
    other_clouds: dict[str, int] = field(default_factory=dict)
    sensor_frame: str = "lidar"

    def timeline(self) -> list[tuple[int, str, int]]:
        """Every message as ``(log_ns, topic, index on that topic)``, in log-time order."""
        events = [(self.static.stamp_ns, "/tf_static", 0)]
        events += [(p.stamp_ns, "/tf", i) for i, p in enumerate(self.poses)]
        events += [(t, self.cloud_topic, i) for i, t in enumerate(self.cloud_log_ns)]
        for topic, count in self.other_clouds.items():
            events += [(self.cloud_log_ns[0] + 1 + i, topic, i) for i in range(count)]
        return sorted(events)


def make_scene(
    n_clouds: int = 6,
    points: int = 40,
    *,
    start_ns: int = 1_700_000_000_000_000_000,
    period_ns: int = 100_000_000,
    latency_ns: int = 5_000_000,
    seed: int = 0,
    cloud_topic: str = "/points",
    other_clouds: dict[str, int] | None = None,
) -> BagScene:
    """A small scene: the body drives along +x and yaws slowly; clouds are random points.

    Args:
        n_clouds: Number of clouds.
        points: Points per cloud.
        start_ns: Log time of the ``/tf_static`` message; the first cloud is one period later.
        period_ns: Time between clouds.
        latency_ns: Log time minus header stamp of each cloud.
        seed: Random seed of the points.
        cloud_topic: Topic of the clouds.
        other_clouds: Extra PointCloud2 topics and their message counts.
    """
    rng = np.random.default_rng(seed)
    clouds, stamps, logs, poses = [], [], [], []
    for i in range(n_clouds):
        xyz = rng.uniform(-4.0, 4.0, size=(points, 3))
        cloud = np.zeros((points, 4), dtype=np.float32)
        cloud[:, :3] = xyz
        cloud[:, 3] = np.arange(points, dtype=np.float32) + i
        stamp = start_ns + (i + 1) * period_ns
        clouds.append(cloud)
        stamps.append(stamp)
        logs.append(stamp + latency_ns)
        for t in (stamp - period_ns // 2, stamp):
            k = (t - start_ns) / period_ns
            yaw = 0.05 * k
            poses.append(
                Pose(
                    t,
                    "map",
                    "body",
                    (0.3 * k, 0.1 * np.sin(k), 0.0),
                    (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))),
                )
            )
    static = Pose(start_ns, "body", "lidar", (0.1, 0.0, 0.2), (0.0, 0.0, 0.0, 1.0))
    return BagScene(clouds, stamps, logs, poses, static, cloud_topic, dict(other_clouds or {}))


class _Builder:
    """Builds ROS messages of one typestore (ROS 1 headers carry ``seq``)."""

    def __init__(self, store: Any) -> None:
        self.store = store
        self.types = store.types
        header_fields = [name for name, _ in store.fielddefs["std_msgs/msg/Header"][1]]
        self.has_seq = "seq" in header_fields

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        stamp = self.types["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        )
        kwargs: dict[str, Any] = {"stamp": stamp, "frame_id": frame_id}
        if self.has_seq:
            kwargs["seq"] = 0
        return self.types["std_msgs/msg/Header"](**kwargs)

    def cloud(self, points: NDArray[np.float32], stamp_ns: int, frame_id: str) -> Any:
        records = np.zeros(points.shape[0], dtype=CLOUD_DTYPE)
        for j, name in enumerate(("x", "y", "z", "intensity")):
            records[name] = points[:, j]
        point_field = self.types["sensor_msgs/msg/PointField"]
        fields = [
            point_field(name=name, offset=4 * j, datatype=7, count=1)
            for j, name in enumerate(("x", "y", "z", "intensity"))
        ]
        return self.types["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp_ns, frame_id),
            height=1,
            width=points.shape[0],
            fields=fields,
            is_bigendian=False,
            point_step=CLOUD_DTYPE.itemsize,
            row_step=CLOUD_DTYPE.itemsize * points.shape[0],
            data=records.view(np.uint8).reshape(-1),
            is_dense=True,
        )

    def tf(self, poses: Sequence[Pose]) -> Any:
        t = self.types
        transforms = [
            t["geometry_msgs/msg/TransformStamped"](
                header=self.header(p.stamp_ns, p.parent),
                child_frame_id=p.child,
                transform=t["geometry_msgs/msg/Transform"](
                    translation=t["geometry_msgs/msg/Vector3"](*map(float, p.translation)),
                    rotation=t["geometry_msgs/msg/Quaternion"](*map(float, p.rotation_xyzw)),
                ),
            )
            for p in poses
        ]
        return t["tf2_msgs/msg/TFMessage"](transforms=transforms)


@dataclass(frozen=True)
class _Options:
    topics: Sequence[str] | None
    bad_clouds: Collection[int]


def _messages(
    scene: BagScene, builder: _Builder, opts: _Options
) -> list[tuple[int, str, str, Any, bool]]:
    """``(log_ns, topic, msgtype, message, bad)`` in log-time order, filtered by topic."""
    out = []
    for log_ns, topic, index in scene.timeline():
        if opts.topics is not None and topic not in opts.topics:
            continue
        bad = topic == scene.cloud_topic and index in opts.bad_clouds
        if topic == "/tf_static":
            msg = builder.tf([scene.static])
            out.append((log_ns, topic, "tf2_msgs/msg/TFMessage", msg, bad))
        elif topic == "/tf":
            msg = builder.tf([scene.poses[index]])
            out.append((log_ns, topic, "tf2_msgs/msg/TFMessage", msg, bad))
        elif topic == scene.cloud_topic:
            msg = builder.cloud(
                scene.clouds[index], scene.cloud_stamps_ns[index], scene.sensor_frame
            )
            out.append((log_ns, topic, "sensor_msgs/msg/PointCloud2", msg, bad))
        else:
            one = np.zeros((1, 4), dtype=np.float32)
            msg = builder.cloud(one, log_ns, scene.sensor_frame)
            out.append((log_ns, topic, "sensor_msgs/msg/PointCloud2", msg, bad))
    return out


def _write_ros1(path: Path, scene: BagScene, opts: _Options, lz4: bool) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(_TF2_MSG, "tf2_msgs/msg/TFMessage"))
    messages = _messages(scene, _Builder(store), opts)
    writer = Writer(path)
    if lz4:
        writer.set_compression(Writer.CompressionFormat.LZ4)
    with writer:
        connections: dict[str, Any] = {}
        for log_ns, topic, msgtype, msg, bad in messages:
            if topic not in connections:
                latching = 1 if topic == "/tf_static" else None
                connections[topic] = writer.add_connection(
                    topic, msgtype, typestore=store, latching=latching
                )
            data = store.serialize_ros1(msg, msgtype)
            writer.write(connections[topic], log_ns, data[: len(data) // 2] if bad else data)


def _write_ros2(
    path: Path,
    scene: BagScene,
    opts: _Options,
    storage: str,
    compression: str | None,
) -> None:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    messages = _messages(scene, _Builder(store), opts)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    writer = Writer(path, version=9, storage_plugin=plugin)
    if compression is not None:
        writer.set_compression(CompressionMode[compression], CompressionFormat.ZSTD)
    with writer:
        connections: dict[str, Any] = {}
        for log_ns, topic, msgtype, msg, bad in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            data = store.serialize_cdr(msg, msgtype)
            writer.write(connections[topic], log_ns, data[: len(data) // 2] if bad else data)


def write_bag(
    path: Path,
    scene: BagScene,
    fmt: str,
    *,
    topics: Sequence[str] | None = None,
    bad_clouds: Collection[int] = (),
) -> Path:
    """Record ``scene`` at ``path`` in format ``fmt``.

    Args:
        path: Where to write; ``.bag`` / ``.mcap`` is appended for the file formats when
            missing. Must not exist.
        scene: What to record.
        fmt: One of :data:`FORMATS`.
        topics: Record only these topics (default: all).
        bad_clouds: Indices of clouds written cut to half their bytes (they fail to
            deserialize; the bag itself stays readable).

    Returns:
        The path to open: the ``.bag`` file, the bag folder, or the ``.mcap`` file.
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown bag format {fmt!r}; use one of {FORMATS}")
    opts = _Options(topics, frozenset(bad_clouds))
    if fmt.startswith("ros1"):
        target = path if path.suffix == ".bag" else path.with_name(path.name + ".bag")
        _write_ros1(target, scene, opts, lz4=fmt == "ros1_lz4")
        return target
    if fmt == "mcap":
        target = path if path.suffix == ".mcap" else path.with_name(path.name + ".mcap")
        with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
            folder = Path(tmp) / "bag"
            _write_ros2(folder, scene, opts, "mcap", "STORAGE")
            shutil.move(folder / "bag.mcap", target)
        return target
    storage = "mcap" if "mcap" in fmt else "sqlite3"
    compression = None
    if fmt.endswith("_zstd"):
        compression = "FILE" if storage == "mcap" else "MESSAGE"
    _write_ros2(path, scene, opts, storage, compression)
    return path


def truncate(path: Path, keep: float = 0.5) -> Path:
    """Cut the storage file of a bag to ``keep`` of its size (a crashed recorder).

    Args:
        path: A ``.bag`` / ``.mcap`` file or a ROS 2 bag folder (its storage file is cut).
        keep: Fraction of the bytes to keep.

    Returns:
        The file that was cut.
    """
    if path.is_dir():
        files = [p for p in path.iterdir() if p.name != "metadata.yaml"]
        (target,) = files
    else:
        target = path
    data = target.read_bytes()
    target.write_bytes(data[: int(len(data) * keep)])
    return target
