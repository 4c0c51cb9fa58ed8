"""Record the node's output topics into an MCAP file that ROS 2 tools and Foxglove read.

:class:`OutputBagWriter` writes through rosbags' ROS 2 bag writer with mcap storage, so the
file carries what ``ros2 bag record`` writes: a ``ros2msg`` schema per message type (the
``rolling_bonxai_msgs`` types included, from ``ros_interfaces.MSG_DEFINITIONS``), the
``offered_qos_profiles`` of each topic in its channel metadata (SPEC C10.1 QoS), and the
``rosbag2`` metadata record.

A path ending in ``.mcap`` becomes a bare MCAP file (``ros2 bag info/play FILE.mcap`` and
Foxglove open it); any other path becomes a ROS 2 bag folder holding ``metadata.yaml`` and
the ``.mcap``. Until :meth:`OutputBagWriter.close` the recording lives in a hidden
``.NAME.partial-*`` folder beside the target, so the target is either absent or complete.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any

from rolling_bonxai.adapters.ros_interfaces import (
    OUTPUT_TOPICS,
    QosSpec,
    import_rosbags,
    typestore,
)
from rolling_bonxai.errors import BagError

__all__ = ["OutputBagWriter"]

log = logging.getLogger(__name__)

_OTHER_TOPIC_QOS = QosSpec(depth=10)


class OutputBagWriter:
    """Write the node's output messages to an MCAP recording.

    Every topic of ``ros_interfaces.OUTPUT_TOPICS`` is declared when the writer opens (with
    its type and offered QoS), so the recording lists them even if some get no message.
    Other topics are accepted too: their type is the message's own, their QoS reliable,
    volatile, depth 10.

    Args:
        path: ``OUT.mcap`` for a bare MCAP file, or a folder name for a ROS 2 bag folder.
            Must not exist.
        compress: zstd-compress the MCAP chunks (Foxglove and ``ros2 bag`` read both).

    Attributes:
        path: The target file or folder.
        bare: True when ``path`` is a bare ``.mcap`` file.
        counts: Messages written so far, per topic.

    Raises:
        BagError: ``path`` exists already.
        MissingExtraError: rosbags is missing (install ``rolling-bonxai[bag]``).
    """

    def __init__(self, path: Path, *, compress: bool = False) -> None:
        rosbag2 = import_rosbags("rosbags.rosbag2")
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path} exists already; choose a new path or remove it")
        self.bare = self.path.suffix == ".mcap"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(
            tempfile.mkdtemp(prefix=f".{self.path.name}.partial-", dir=self.path.parent)
        )
        self._folder = self._tmp / (self.path.stem if self.bare else self.path.name)
        self._store = typestore()
        self._writer = rosbag2.Writer(
            self._folder, version=9, storage_plugin=rosbag2.StoragePlugin.MCAP
        )
        if compress:
            self._writer.set_compression(
                rosbag2.CompressionMode.STORAGE, rosbag2.CompressionFormat.ZSTD
            )
        self._connections: dict[str, tuple[Any, str]] = {}
        self.counts: dict[str, int] = {}
        self._closed = False
        try:
            self._writer.open()
            for topic in OUTPUT_TOPICS.values():
                self._add(topic.name, topic.msgtype, topic.qos)
        except BaseException:
            self._writer.abort()
            shutil.rmtree(self._tmp, ignore_errors=True)
            raise

    def _add(self, topic: str, msgtype: str, qos: QosSpec) -> None:
        connection = self._writer.add_connection(
            topic, msgtype, typestore=self._store, offered_qos_profiles=[qos.to_rosbags()]
        )
        self._connections[topic] = (connection, msgtype)
        self.counts[topic] = 0

    def write(self, topic: str, stamp_ns: int, message: Any) -> None:
        """Append one message.

        Args:
            topic: Absolute topic name, e.g. ``/rolling_bonxai/chunk_stats``.
            stamp_ns: Log time, ns since the epoch (usually the header stamp).
            message: A rosbags message object of the topic's type (see the builders in
                ``ros_interfaces``).

        Raises:
            ValueError: the message's type is not the topic's, or the writer is closed.
        """
        if self._closed:
            raise ValueError(f"{self.path}: the writer is closed")
        msgtype = getattr(message, "__msgtype__", None)
        if not isinstance(msgtype, str):
            raise ValueError(f"{topic}: expected a rosbags message object, got {type(message)}")
        if topic not in self._connections:
            self._add(topic, msgtype, _OTHER_TOPIC_QOS)
        connection, expected = self._connections[topic]
        if msgtype != expected:
            raise ValueError(f"{topic} carries {expected}, got a {msgtype}")
        data = self._store.serialize_cdr(message, msgtype)
        self._writer.write(connection, int(stamp_ns), data)
        self.counts[topic] += 1

    def close(self) -> None:
        """Finish the file and move it to ``path`` (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.close()
            if self.bare:
                (mcap,) = self._folder.glob("*.mcap")
                mcap.replace(self.path)
            else:
                self._folder.replace(self.path)
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)
        log.info("recorded %d messages to %s", sum(self.counts.values()), self.path)

    def __enter__(self) -> OutputBagWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
