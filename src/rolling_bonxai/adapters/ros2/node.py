"""The live ROS 2 node over Cyclone DDS: PointCloud2 and TF in, the original's topics out.

Threads (mapping never runs on the middleware's thread):

* **Cyclone's listener thread** takes samples and only queues them: clouds go into a
  one-slot mailbox (the newest cloud wins; a replaced cloud is counted in
  ``core.counters.clouds_dropped_queue``), TF messages and clean-memory requests into
  bounded queues.
* **The mapping thread** ingests the queued TF, then decodes and maps the newest cloud with
  :meth:`ServerCore.on_pointcloud2`, and runs clean-memory requests.
* **The output thread** ticks every 20 ms, asks :meth:`ServerCore.outputs_due` (wall
  clock) and publishes what is due with the original's QoS.

A lock keeps the two threads out of the server core at the same time; serialization and
``write`` happen outside it. Malformed clouds (bad layout, undecodable samples) and clouds
without a transform are logged with a rate limit, counted, and the node keeps running.
:meth:`RollingBonxaiNode.close` stops the threads and closes the core, which saves every
dirty chunk.

The clean-memory trigger is offered twice: the ``std_srvs/Trigger`` service
``/rolling_bonxai/clean_memory`` (reachable from bare DDS and rmw_cyclonedds-less clients;
an rclpy/Fast DDS client's request is served, but Fast DDS drops the reply because plain
DDS cannot set ``related_sample_identity``), and the topic
``/rolling_bonxai/clean_memory_request`` (``std_msgs/Empty``), which works from any ROS 2
vendor: ``ros2 topic pub --once /rolling_bonxai/clean_memory_request std_msgs/msg/Empty``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final

import numpy as np

from rolling_bonxai.adapters.ros2 import idl
from rolling_bonxai.adapters.ros2.convert import OUTPUT_TYPES, message_of
from rolling_bonxai.adapters.ros2.wire import (
    COMMAND_QOS,
    DISCOVERY_QOS,
    SENSOR_DATA_QOS,
    TF_QOS,
    TF_STATIC_QOS,
    dds_qos,
    gid_bytes,
    service_topics,
    topic_name,
    user_data,
)
from rolling_bonxai.config import RollingParams
from rolling_bonxai.errors import ConfigError, RollingBonxaiError, RosError
from rolling_bonxai.pipeline.outputs import (
    OUTPUT_TOPICS,
    TOPIC_CLEAN_MEMORY,
    TOPIC_CLEAN_MEMORY_REQUEST,
    TOPIC_QOS,
    OccupiedVoxelsOut,
    Output,
)
from rolling_bonxai.pipeline.server import ServerCore

__all__ = [
    "DEFAULT_NODE_NAME",
    "CloudMailbox",
    "NodeCounters",
    "RateLimitedLog",
    "RollingBonxaiNode",
    "domain_id_from_env",
    "run_node",
]

log = logging.getLogger(__name__)

DEFAULT_NODE_NAME: Final = "rolling_bonxai_server_node"
_TICK_S: Final = 0.02
_TF_QUEUE: Final = 10_000
_COMMAND_QUEUE: Final = 16
_LATENCY_SAMPLES: Final = 100_000
_LOG_PERIOD_S: Final = 5.0


def domain_id_from_env() -> int:
    """``ROS_DOMAIN_ID`` (0 when unset).

    Raises:
        ConfigError: if it is not an integer in 0..232.
    """
    text = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not text:
        return 0
    try:
        value = int(text)
    except ValueError:
        raise ConfigError(f"ROS_DOMAIN_ID={text!r} is not an integer (use 0..232)") from None
    if not 0 <= value <= 232:
        raise ConfigError(f"ROS_DOMAIN_ID={value} is out of range (use 0..232)")
    return value


class RateLimitedLog:
    """Log a warning at most once per ``period_s`` per kind, with the count suppressed."""

    def __init__(self, logger: logging.Logger, period_s: float = _LOG_PERIOD_S) -> None:
        self._log = logger
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, kind: str, message: str) -> bool:
        """Log ``message`` unless ``kind`` was logged less than ``period_s`` ago.

        Returns:
            True when it was logged.
        """
        now = time.monotonic()
        with self._lock:
            last = self._last.get(kind)
            if last is not None and now - last < self._period_s:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return False
            suppressed = self._suppressed.pop(kind, 0)
            self._last[kind] = now
        extra = f" ({suppressed} more like it suppressed)" if suppressed else ""
        self._log.warning("%s%s", message, extra)
        return True


@dataclass(slots=True)
class NodeCounters:
    """What the transport saw (the mapping counts live in ``core.counters``).

    Attributes:
        clouds_received: Cloud samples taken from DDS.
        samples_malformed: Samples that could not be decoded (any topic).
        tf_messages: TF messages ingested.
        tf_dropped: TF messages dropped because the TF queue was full.
        clean_requests: Clean-memory requests served (topic and service).
        published: Messages published per ROS topic.
        latencies_ns: Cloud received → first occupied-voxels publication after it was
            mapped, ns (the latest 100k).
    """

    clouds_received: int = 0
    samples_malformed: int = 0
    tf_messages: int = 0
    tf_dropped: int = 0
    clean_requests: int = 0
    published: dict[str, int] = field(default_factory=dict)
    latencies_ns: deque[int] = field(default_factory=lambda: deque(maxlen=_LATENCY_SAMPLES))


class CloudMailbox:
    """A one-slot queue between the middleware thread and the mapping thread.

    The newest item wins: :meth:`put` replaces an item that was never taken and says so,
    so a slow mapper always maps the latest cloud and drops are counted.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: tuple[Any, int] | None = None

    def put(self, item: tuple[Any, int]) -> bool:
        """Store ``item``; True when it replaced a cloud that was never mapped."""
        with self._cond:
            dropped = self._item is not None
            self._item = item
            self._cond.notify()
        return dropped

    def take(self, timeout_s: float) -> tuple[Any, int] | None:
        """The item, waiting up to ``timeout_s`` seconds for one (None if none came)."""
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout_s)
            item, self._item = self._item, None
        return item

    def wake(self) -> None:
        """Wake a waiting :meth:`take` (it returns None when the slot is empty)."""
        with self._cond:
            self._cond.notify_all()


class RollingBonxaiNode:
    """A ROS 2 node (as seen by rclpy and ``ros2 node list``) made of one DDS participant.

    Args:
        params: All parameters (``topic_in``, ``frame_id``, the map, ``stats.*``).
        domain_id: DDS domain; None reads ``ROS_DOMAIN_ID`` (default 0).
        node_name: The name announced on ``ros_discovery_info``.
        core: The server core to drive (a new :class:`ServerCore` by default; the node
            closes it).
        clock_ns: Wall clock for output stamps and timers, ns since the epoch.

    Raises:
        RosError: if the DDS participant or an endpoint cannot be created.
    """

    def __init__(
        self,
        params: RollingParams,
        *,
        domain_id: int | None = None,
        node_name: str = DEFAULT_NODE_NAME,
        core: ServerCore | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self._params = params
        self._node_name = node_name
        self._clock_ns = clock_ns
        self._domain_id = domain_id_from_env() if domain_id is None else domain_id
        self._core = core if core is not None else ServerCore(params)
        self._counters = NodeCounters()
        self._rate_log = RateLimitedLog(log)
        self._core_lock = threading.Lock()
        self._mailbox = CloudMailbox()
        self._tf_queue: deque[tuple[Any, bool]] = deque()
        self._commands: deque[str] = deque(maxlen=_COMMAND_QUEUE)
        self._mapped_since_publish: list[int] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closed = False
        try:
            self._create_entities()
        except RollingBonxaiError:
            raise
        except Exception as err:  # cyclonedds raises DDSException and plain Exceptions
            raise RosError(
                f"cannot create the DDS participant/endpoints on domain {self._domain_id}: "
                f"{err} (check CYCLONEDDS_URI and ROS_DOMAIN_ID)"
            ) from err
        log.info(
            "node %s on DDS domain %d: %s -> %s",
            node_name,
            self._domain_id,
            params.topic_in,
            ", ".join(TOPIC_QOS),
        )

    # ------------------------------------------------------------------ DDS setup
    def _create_entities(self) -> None:
        from cyclonedds.core import Listener
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        dp = DomainParticipant(self._domain_id)
        self._participant: Any = dp
        self._topics: list[Any] = []

        def topic(name: str, cls: type) -> Any:
            t = Topic(dp, name, cls)
            self._topics.append(t)
            return t

        def reader(name: str, cls: type, qos: Any, on_data: Callable[[Any], None]) -> Any:
            ros_type = idl.ros_type_name(cls)
            return DataReader(
                dp,
                topic(name, cls),
                qos=dds_qos(qos, userdata=user_data(ros_type)),
                listener=Listener(on_data_available=on_data),
            )

        self._readers: list[Any] = [
            reader(
                topic_name(self._params.topic_in), idl.PointCloud2, SENSOR_DATA_QOS, self._on_cloud
            ),
            reader(topic_name("/tf"), idl.TFMessage, TF_QOS, self._on_tf),
            reader(topic_name("/tf_static"), idl.TFMessage, TF_STATIC_QOS, self._on_tf_static),
            reader(
                topic_name(TOPIC_CLEAN_MEMORY_REQUEST), idl.Empty, COMMAND_QOS, self._on_clean_topic
            ),
        ]
        request_topic, reply_topic = service_topics(TOPIC_CLEAN_MEMORY)
        self._readers.append(
            reader(request_topic, idl.Trigger_Request, COMMAND_QOS, self._on_clean_service)
        )
        self._writers: dict[str, Any] = {}
        for output_type, ros_topic in OUTPUT_TOPICS.items():
            cls = OUTPUT_TYPES[output_type]
            qos = dds_qos(TOPIC_QOS[ros_topic], userdata=user_data(idl.ros_type_name(cls)))
            self._writers[ros_topic] = DataWriter(dp, topic(topic_name(ros_topic), cls), qos=qos)
        self._reply_writer: Any = DataWriter(
            dp, topic(reply_topic, idl.Trigger_Response), qos=dds_qos(COMMAND_QOS)
        )
        self._discovery_writer: Any = DataWriter(
            dp,
            topic("ros_discovery_info", idl.ParticipantEntitiesInfo),
            qos=dds_qos(DISCOVERY_QOS),
        )
        self._discovery_writer.write(self._discovery_message())

    def _discovery_message(self) -> idl.ParticipantEntitiesInfo:
        """``ros_discovery_info``: this participant hosts one node with these endpoints."""
        writers = [*self._writers.values(), self._reply_writer]
        node = idl.NodeEntitiesInfo(
            node_namespace="/",
            node_name=self._node_name,
            reader_gid_seq=[idl.Gid(data=gid_bytes(r.guid)) for r in self._readers],
            writer_gid_seq=[idl.Gid(data=gid_bytes(w.guid)) for w in writers],
        )
        return idl.ParticipantEntitiesInfo(
            gid=idl.Gid(data=gid_bytes(self._participant.guid)), node_entities_info_seq=[node]
        )

    # ------------------------------------------------------- middleware callbacks
    def _take(self, reader: Any, kind: str) -> list[Any]:
        """Valid samples of ``reader`` (undecodable ones are counted and logged)."""
        from cyclonedds.internal import InvalidSample

        try:
            samples = reader.take(N=64)
        except Exception as err:  # a sample whose CDR does not decode
            self._counters.samples_malformed += 1
            self._rate_log.warning(f"take-{kind}", f"dropped an undecodable {kind} sample: {err}")
            return []
        return [s for s in samples if not isinstance(s, InvalidSample)]

    def _on_cloud(self, reader: Any) -> None:
        received_ns = time.monotonic_ns()
        for sample in self._take(reader, "PointCloud2"):
            self._counters.clouds_received += 1
            if self._mailbox.put((sample, received_ns)):
                with self._core_lock:
                    self._core.counters.clouds_dropped_queue += 1
                    dropped = self._core.counters.clouds_dropped_queue
                self._rate_log.warning(
                    "queue",
                    f"mapping is slower than {self._params.topic_in}: dropped a cloud "
                    f"({dropped} so far); the newest cloud is mapped",
                )

    def _queue_tf(self, reader: Any, *, static: bool) -> None:
        for sample in self._take(reader, "TFMessage"):
            if len(self._tf_queue) >= _TF_QUEUE:
                self._counters.tf_dropped += 1
                self._rate_log.warning("tf-queue", "TF queue full: dropped a TF message")
                continue
            self._tf_queue.append((sample, static))
        self._mailbox.wake()

    def _on_tf(self, reader: Any) -> None:
        self._queue_tf(reader, static=False)

    def _on_tf_static(self, reader: Any) -> None:
        self._queue_tf(reader, static=True)

    def _on_clean_topic(self, reader: Any) -> None:
        for _ in self._take(reader, "Empty"):
            self._commands.append("topic")
        self._mailbox.wake()

    def _on_clean_service(self, reader: Any) -> None:
        for _ in self._take(reader, "Trigger_Request"):
            self._commands.append("service")
        self._mailbox.wake()

    # ----------------------------------------------------------------- threads
    def start(self) -> None:
        """Start the mapping and output threads (idempotent)."""
        if self._threads:
            return
        from rolling_bonxai.grid.warmup import warmup

        warmup()
        self._threads = [
            threading.Thread(target=self._mapping_loop, name="rb-mapping", daemon=True),
            threading.Thread(target=self._output_loop, name="rb-outputs", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def _drain_tf(self) -> None:
        while self._tf_queue:
            message, static = self._tf_queue.popleft()
            try:
                self._core.on_tf_message(message, static=static)
            except (RollingBonxaiError, ValueError, AttributeError) as err:
                self._counters.samples_malformed += 1
                self._rate_log.warning("tf", f"ignored a malformed TF message: {err}")
                continue
            self._counters.tf_messages += 1

    def _run_commands(self) -> None:
        while self._commands:
            origin = self._commands.popleft()
            success, message = self._core.clean_memory()
            self._counters.clean_requests += 1
            if origin == "service":
                self._reply_writer.write(idl.Trigger_Response(success=success, message=message))

    def _map_one(self, sample: Any, received_ns: int) -> None:
        from rolling_bonxai.adapters.pointcloud2 import from_ros_message

        try:
            cloud = from_ros_message(sample)
        except (RollingBonxaiError, ValueError) as err:
            result = self._core.on_bad_cloud(str(err))
        else:
            result = self._core.on_pointcloud2(cloud)
        if result.status == "mapped":
            self._mapped_since_publish.append(received_ns)
        elif result.status == "bad_cloud":
            self._rate_log.warning("bad-cloud", f"skipped a malformed cloud: {result.message}")
        else:
            self._rate_log.warning("tf", f"skipped a cloud without transform: {result.message}")

    def _mapping_loop(self) -> None:
        while not self._stop.is_set():
            item = self._mailbox.take(0.1)
            with self._core_lock:
                self._drain_tf()
                self._run_commands()
                if item is not None:
                    self._map_one(*item)

    def _output_loop(self) -> None:
        while not self._stop.wait(_TICK_S):
            with self._core_lock:
                outputs = self._core.outputs_due(self._clock_ns())
                mapped = self._mapped_since_publish
                has_voxels = any(isinstance(o, OccupiedVoxelsOut) for o in outputs)
                if has_voxels:
                    self._mapped_since_publish = []
            self.publish(outputs)
            if has_voxels:
                now = time.monotonic_ns()
                self._counters.latencies_ns.extend(now - r for r in mapped)

    def publish(self, outputs: list[Output]) -> None:
        """Publish server outputs on their topics."""
        for output in outputs:
            ros_topic = OUTPUT_TOPICS[type(output)]
            self._writers[ros_topic].write(message_of(output))
            self._counters.published[ros_topic] = self._counters.published.get(ros_topic, 0) + 1

    # -------------------------------------------------------------- lifecycle
    @property
    def core(self) -> ServerCore:
        """The server core (hold :meth:`locked` while touching it from another thread)."""
        return self._core

    @property
    def counters(self) -> NodeCounters:
        """Transport counts (a live object)."""
        return self._counters

    @property
    def domain_id(self) -> int:
        """The DDS domain."""
        return self._domain_id

    def locked(self) -> threading.Lock:
        """The lock the mapping and output threads hold while they use the core."""
        return self._core_lock

    def latencies_ms(self) -> np.ndarray:
        """(K,) float64 cloud received → occupied voxels published, milliseconds."""
        return np.asarray(self._counters.latencies_ns, dtype=np.float64) / 1e6

    def close(self) -> None:
        """Stop the threads, publish a final snapshot, save every dirty chunk, leave DDS."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._mailbox.wake()
        for thread in self._threads:
            thread.join()
        try:
            with self._core_lock:
                self._drain_tf()
                final = self._core.all_outputs(self._clock_ns())
            self.publish(final)
        finally:
            self._core.close()
            self._readers.clear()
            self._writers.clear()
            self._reply_writer = self._discovery_writer = None
            self._topics.clear()
            self._participant = None
        log.info("node %s stopped; every dirty chunk saved", self._node_name)

    def __enter__(self) -> RollingBonxaiNode:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def run_node(
    params: RollingParams,
    stop_event: threading.Event,
    *,
    domain_id: int | None = None,
    node_name: str = DEFAULT_NODE_NAME,
    on_started: Callable[[RollingBonxaiNode], None] | None = None,
) -> NodeCounters:
    """Run the node until ``stop_event`` is set, then close it (saving every chunk).

    Args:
        params: All parameters.
        stop_event: Set it (e.g. from a SIGINT/SIGTERM handler) to stop.
        domain_id: DDS domain; None reads ``ROS_DOMAIN_ID``.
        node_name: Name shown by ``ros2 node list``.
        on_started: Called with the running node (tests, benchmarks).

    Returns:
        The transport counters at the end (mapping counts: ``node.core.counters``).
    """
    with RollingBonxaiNode(params, domain_id=domain_id, node_name=node_name) as node:
        node.start()
        if on_started is not None:
            on_started(node)
        stop_event.wait()
    return node.counters
