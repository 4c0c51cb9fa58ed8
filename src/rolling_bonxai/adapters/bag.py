"""Read recorded bags (ROS 1, ROS 2, MCAP) as one time-ordered stream of TF and clouds.

:class:`BagSource` opens each path with rosbags' ``AnyReader`` (ROS 1 ``.bag`` files,
ROS 2 bag folders on sqlite3 or mcap storage, compressed or not, and bare ``.mcap`` files)
and merges them by log time. It yields :class:`BagMessage` objects holding the
deserialized rosbags message; turning them into points and poses is the job of
``adapters.pointcloud2`` and ``adapters.tf``.

Order of :meth:`BagSource.messages`: first every ``/tf_static`` message of every bag (static
transforms hold at all times, so a cloud never waits for them), then ``/tf`` and the cloud
topic interleaved in log-time order; on equal log times a TF message comes before a cloud
and an earlier path before a later one. ``tf_wait_ns`` holds each cloud back behind the TF
logged shortly after it (the live node waits up to 0.1 s for TF). The same bags and
arguments always give the same sequence.

Errors: a bag that cannot be opened or read raises :class:`BagReadError` naming the file; a
single message that cannot be deserialized raises :class:`BagReadError` naming its topic,
index and log time, and the iterator stays usable, so a caller may count it and go on::

    it = source.messages()
    while True:
        try:
            msg = next(it)
        except StopIteration:
            break
        except BagReadError as err:
            if not err.recoverable:
                raise
            skipped += 1  # e.g. --skip-bad
            continue
        ...

rosbags is the ``bag`` extra, imported when a source is opened.
"""

from __future__ import annotations

import heapq
import logging
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from rolling_bonxai.adapters.bag_writer import OutputBagWriter
from rolling_bonxai.adapters.ros_interfaces import import_rosbags, typestore
from rolling_bonxai.errors import BagReadError, BagTopicError

__all__ = [
    "POINTCLOUD2",
    "TF_MSGTYPES",
    "TF_STATIC_TOPIC",
    "TF_TIMEOUT_NS",
    "TF_TOPIC",
    "BagMessage",
    "BagReadError",
    "BagSource",
    "BagTopicError",
    "OutputBagWriter",
    "TopicSummary",
]

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
"""The cloud message type, as rosbags names it for ROS 1 and ROS 2 alike."""
TF_MSGTYPES = frozenset({"tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"})
"""Message types accepted on ``/tf`` and ``/tf_static``."""
TF_TOPIC = "/tf"
"""Default topic of the dynamic transforms."""
TF_STATIC_TOPIC = "/tf_static"
"""Default topic of the static transforms."""
TF_TIMEOUT_NS = 100_000_000
"""The original node's TF lookup timeout (0.1 s), a sensible ``tf_wait_ns`` for replays."""

_DAMAGED_HINT = (
    "the file is truncated or damaged (a recorder that was killed?); repair a copy with "
    "`rosbag reindex` (ROS 1), `ros2 bag reindex` (ROS 2 folder) or `mcap recover` (.mcap)"
)


@dataclass(frozen=True, slots=True)
class BagMessage:
    """One message of a bag.

    Attributes:
        topic: Topic name, e.g. ``/tf`` or ``/velodyne_points``.
        msgtype: rosbags type name, e.g. ``sensor_msgs/msg/PointCloud2``.
        stamp_ns: Log (record) time, ns since the epoch; not the header stamp.
        message: The deserialized rosbags message object.
    """

    topic: str
    msgtype: str
    stamp_ns: int
    message: Any


@dataclass(frozen=True, slots=True)
class TopicSummary:
    """A topic across all bags of a source.

    Attributes:
        msgtype: Message type (the first one seen when bags disagree).
        count: Messages on the topic, summed over the bags.
    """

    msgtype: str
    count: int


@dataclass(frozen=True, slots=True)
class _Raw:
    """A message before deserialization."""

    stamp_ns: int
    is_cloud: bool
    bag: int
    topic: str
    msgtype: str
    data: bytes


def _describe(topics: dict[str, int]) -> str:
    by_count = sorted(topics.items(), key=lambda kv: (-kv[1], kv[0]))
    return ", ".join(f"{name} ({count} msgs)" for name, count in by_count)


class BagSource:
    """Read one or several bags in time order, through rosbags' AnyReader.

    Formats: ROS 1 .bag, ROS 2 bag folders (.db3 / .mcap storage, compressed too) and bare
    .mcap files.

    Args:
        paths: Bag files or folders; ROS 1 and ROS 2 bags may be mixed. They are merged by
            log time (several bags of one run, or clouds and TF recorded apart).
        cloud_topic: The PointCloud2 topic to map; None takes the only PointCloud2 topic
            there is.
        tf_topic: Topic of the dynamic transforms (tf2_msgs/TFMessage).
        tf_static_topic: Topic of the static transforms.

    Raises:
        ValueError: ``paths`` is empty.
        BagReadError: a path is missing, not a bag, or cannot be opened (truncated,
            damaged); the message names it.
        BagTopicError: ``cloud_topic`` is not a PointCloud2 topic of the bags (or None with
            zero or several of them); the message lists the PointCloud2 topics there.
        MissingExtraError: rosbags is missing (install ``rolling-bonxai[bag]``).
    """

    def __init__(
        self,
        paths: Sequence[Path],
        cloud_topic: str | None,
        *,
        tf_topic: str = TF_TOPIC,
        tf_static_topic: str = TF_STATIC_TOPIC,
    ) -> None:
        if not paths:
            raise ValueError("BagSource needs at least one bag path")
        if tf_topic == tf_static_topic:
            raise ValueError(f"tf_topic and tf_static_topic are both {tf_topic!r}")
        self.paths = [Path(p) for p in paths]
        self.tf_topic = tf_topic
        self.tf_static_topic = tf_static_topic
        self._readers: list[Any] = []
        try:
            for path in self.paths:
                self._readers.append(self._open(path))
            self._topics = self._summarize()
            self.cloud_topic = self._resolve(cloud_topic)
        except BaseException:
            self.close()
            raise
        if tf_topic not in self._topics and tf_static_topic not in self._topics:
            log.warning(
                "%s: no %s or %s messages; clouds cannot be placed",
                self._names(),
                tf_topic,
                tf_static_topic,
            )

    @staticmethod
    def _open(path: Path) -> Any:
        highlevel = import_rosbags("rosbags.highlevel")
        if not path.exists():
            raise BagReadError(f"{path}: no such file or folder")
        if path.is_file() and path.suffix not in (".bag", ".mcap", ".db3"):
            raise BagReadError(
                f"{path}: not a bag; give a ROS 1 .bag file, a ROS 2 bag folder "
                "(with metadata.yaml) or a .mcap file"
            )
        if path.is_dir() and not (path / "metadata.yaml").is_file():
            raise BagReadError(
                f"{path}: not a ROS 2 bag folder (no metadata.yaml); give the bag folder, "
                "its .mcap / .db3 file, or a ROS 1 .bag file"
            )
        try:
            reader = highlevel.AnyReader([path], default_typestore=typestore())
            reader.open()
        except Exception as err:
            raise BagReadError(f"{path}: cannot open: {err} ({_DAMAGED_HINT})") from err
        return reader

    def _names(self) -> str:
        return ", ".join(p.name for p in self.paths)

    def _summarize(self) -> dict[str, TopicSummary]:
        out: dict[str, TopicSummary] = {}
        for reader in self._readers:
            for name, info in reader.topics.items():
                msgtype = info.msgtype or ""
                before = out.get(name)
                if before is None:
                    out[name] = TopicSummary(msgtype, int(info.msgcount))
                else:
                    out[name] = TopicSummary(before.msgtype, before.count + int(info.msgcount))
        return out

    def _resolve(self, cloud_topic: str | None) -> str:
        clouds = {n: s.count for n, s in self._topics.items() if s.msgtype == POINTCLOUD2}
        if cloud_topic is None:
            if len(clouds) == 1:
                return next(iter(clouds))
            if not clouds:
                raise BagTopicError(
                    f"no PointCloud2 topic in {self._names()}; topics there: "
                    f"{_describe({n: s.count for n, s in self._topics.items()}) or 'none'}"
                )
            raise BagTopicError(
                f"several PointCloud2 topics in {self._names()}: {_describe(clouds)}; "
                "choose one (topic_in / --topic)"
            )
        if cloud_topic in clouds:
            return cloud_topic
        there = (
            f"PointCloud2 topics there: {_describe(clouds)}"
            if clouds
            else ("there is no PointCloud2 topic there")
        )
        if cloud_topic in self._topics:
            raise BagTopicError(
                f"topic '{cloud_topic}' in {self._names()} is "
                f"{self._topics[cloud_topic].msgtype}, not PointCloud2; {there}"
            )
        raise BagTopicError(f"no topic '{cloud_topic}' in {self._names()}; {there}")

    def topics(self) -> dict[str, TopicSummary]:
        """Every topic of the bags with its type and message count."""
        return dict(self._topics)

    def cloud_topics(self) -> list[str]:
        """The PointCloud2 topics present, most messages first."""
        clouds = [(s.count, n) for n, s in self._topics.items() if s.msgtype == POINTCLOUD2]
        return [n for _, n in sorted(clouds, key=lambda cn: (-cn[0], cn[1]))]

    def cloud_count(self) -> int:
        """Messages on the cloud topic, over all bags (from the bags' indexes)."""
        return self._topics[self.cloud_topic].count

    def time_range_ns(self) -> tuple[int, int]:
        """``(first, last)`` log time over all bags, ns since the epoch."""
        starts = [r.start_time for r in self._readers if r.message_count]
        ends = [r.end_time for r in self._readers if r.message_count]
        if not starts:
            return (0, 0)
        return (min(starts), max(ends))

    def messages(self, start: int = 0, *, tf_wait_ns: int = 0) -> Iterator[BagMessage]:
        """``/tf_static`` first, then ``/tf`` and the cloud topic in log-time order.

        Args:
            start: Skip the first ``start`` clouds (not even deserialized); every TF message
                before them is still yielded, so a resumed run sees the same transforms.
            tf_wait_ns: Hold each cloud back until every ``/tf`` message logged up to
                ``wait`` ns after it has been yielded: the replay counterpart of the live
                node's TF lookup timeout (:data:`TF_TIMEOUT_NS`, 0.1 s), for bags whose
                transforms are logged a little after the clouds they place. Clouds keep
                their order; 0 keeps plain log-time order.

        Returns:
            An iterator of :class:`BagMessage`. It raises :class:`BagReadError` for a
            message that cannot be deserialized (``recoverable`` is True: call ``next``
            again to go on) and for a bag that cannot be read further (``recoverable`` is
            False: the iterator is finished).
        """
        if start < 0:
            raise ValueError(f"start must be >= 0, got {start}")
        if tf_wait_ns < 0:
            raise ValueError(f"tf_wait_ns must be >= 0, got {tf_wait_ns}")
        return _MessageIterator(self, start, tf_wait_ns)

    def _connections(self, reader: Any, topics: set[str]) -> list[Any]:
        return [
            c
            for c in reader.connections
            if c.topic in topics and (c.topic == self.cloud_topic or c.msgtype in TF_MSGTYPES)
        ]

    def _stream(self, bag: int, topics: set[str]) -> Iterator[_Raw]:
        """Raw messages of one bag on ``topics``; read failures become BagReadError."""
        reader = self._readers[bag]
        connections = self._connections(reader, topics)
        if not connections:
            return
        try:
            for connection, stamp_ns, data in reader.messages(connections=connections):
                topic = connection.topic
                yield _Raw(
                    int(stamp_ns), topic == self.cloud_topic, bag, topic, connection.msgtype, data
                )
        except Exception as err:
            raise BagReadError(
                f"{self.paths[bag]}: reading failed: {err} ({_DAMAGED_HINT})"
            ) from err

    def _merged(self, topics: set[str]) -> Iterator[_Raw]:
        streams = [self._stream(i, topics) for i in range(len(self._readers))]
        return heapq.merge(*streams, key=lambda r: (r.stamp_ns, r.is_cloud, r.bag))

    def _deserialize(self, raw: _Raw) -> Any:
        return self._readers[raw.bag].deserialize(raw.data, raw.msgtype)

    def close(self) -> None:
        """Close every bag (idempotent)."""
        readers, self._readers = self._readers, []
        for reader in readers:
            try:
                reader.close()
            except Exception:  # closing a half-opened reader must not hide the first error
                log.debug("closing a bag reader failed", exc_info=True)

    def __enter__(self) -> BagSource:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class _MessageIterator(Iterator[BagMessage]):
    """The iterator of :meth:`BagSource.messages`; survives a message that fails to decode."""

    def __init__(self, source: BagSource, start: int, tf_wait_ns: int) -> None:
        self._source = source
        self._start = start
        tf_static = source._merged({source.tf_static_topic})
        dynamic = source._merged({source.tf_topic, source.cloud_topic} - {source.tf_static_topic})
        self._raw: Iterator[_Raw] = _chain(tf_static, _hold_clouds(dynamic, tf_wait_ns))
        self._index: dict[str, int] = {}

    def __next__(self) -> BagMessage:
        while True:
            raw = next(self._raw)
            index = self._index.get(raw.topic, 0)
            self._index[raw.topic] = index + 1
            if raw.is_cloud and index < self._start:
                continue
            try:
                message = self._source._deserialize(raw)
            except Exception as err:
                raise BagReadError(
                    f"{self._source.paths[raw.bag]}: message {index} of {raw.topic} "
                    f"(log time {raw.stamp_ns} ns) cannot be deserialized as {raw.msgtype}: "
                    f"{err}",
                    recoverable=True,
                    topic=raw.topic,
                    index=index,
                    stamp_ns=raw.stamp_ns,
                ) from err
            return BagMessage(raw.topic, raw.msgtype, raw.stamp_ns, message)


def _hold_clouds(stream: Iterator[_Raw], wait_ns: int) -> Iterator[_Raw]:
    """Delay each cloud past the TF messages logged at most ``wait_ns`` after it."""
    pending: deque[_Raw] = deque()
    for raw in stream:
        while pending and pending[0].stamp_ns + wait_ns < raw.stamp_ns:
            yield pending.popleft()
        if raw.is_cloud:
            pending.append(raw)
        else:
            yield raw
    yield from pending


def _chain(first: Iterator[_Raw], second: Iterator[_Raw]) -> Iterator[_Raw]:
    yield from first
    yield from second
