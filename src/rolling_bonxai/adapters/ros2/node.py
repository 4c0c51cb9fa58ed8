"""The live ROS 2 node over Cyclone DDS: PointCloud2 and TF in, the original's topics out.

One DDS participant that follows the ROS 2 conventions (``rt/`` topics, ``pkg::msg::dds_::T_``
types, type hashes in USER_DATA, ``ros_discovery_info``), so rclpy and the ``ros2`` CLI see
it as the node ``rolling_bonxai_server_node``. An intake thread waits on the readers (a
wait set, so Cyclone's receive thread never runs Python) and only queues the samples;
mapping and publishing run on the threads of :class:`~.live.LiveServer`.

The clean-memory trigger is offered twice: the ``std_srvs/Trigger`` service
``/rolling_bonxai/clean_memory`` (bare DDS clients get the reply; an rclpy/Fast DDS client's
request is served but Fast DDS drops the reply, because plain DDS cannot set
``related_sample_identity``; rmw_cyclonedds clients expect a request header this node
does not parse), and the topic ``/rolling_bonxai/clean_memory_request``
(``std_msgs/Empty``), which works from every vendor:
``ros2 topic pub --once /rolling_bonxai/clean_memory_request std_msgs/msg/Empty``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Final

from rolling_bonxai.adapters.ros2 import idl
from rolling_bonxai.adapters.ros2.convert import OUTPUT_TYPES, message_of
from rolling_bonxai.adapters.ros2.live import LiveCounters, LiveServer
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
    Output,
)
from rolling_bonxai.pipeline.server import ServerCore

__all__ = ["DEFAULT_NODE_NAME", "RollingBonxaiNode", "domain_id_from_env", "run_node"]

log = logging.getLogger(__name__)

DEFAULT_NODE_NAME: Final = "rolling_bonxai_server_node"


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
        self._domain_id = domain_id_from_env() if domain_id is None else domain_id
        self._live = LiveServer(
            core if core is not None else ServerCore(params),
            self.publish,
            topic_in=params.topic_in,
            clock_ns=clock_ns,
        )
        self._closed = False
        self._intake: threading.Thread | None = None
        self._intake_stop = threading.Event()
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
        from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        dp = DomainParticipant(self._domain_id)
        self._participant: Any = dp
        self._topics: list[Any] = []
        self._waitset: Any = WaitSet(dp)
        self._handlers: list[tuple[Any, Callable[[Any], None]]] = []
        self._conditions: list[Any] = []

        def topic(name: str, cls: type) -> Any:
            made = Topic(dp, name, cls)
            self._topics.append(made)
            return made

        def reader(name: str, cls: type, qos: Any, on_data: Callable[[Any], None]) -> Any:
            ros_type = idl.ros_type_name(cls)
            made = DataReader(dp, topic(name, cls), qos=dds_qos(qos, userdata=user_data(ros_type)))
            condition = ReadCondition(made, SampleState.Any | ViewState.Any | InstanceState.Any)
            self._waitset.attach(condition)
            self._handlers.append((made, on_data))
            self._conditions.append(condition)
            return made

        request_topic, reply_topic = service_topics(TOPIC_CLEAN_MEMORY)
        self._readers: list[Any] = [
            reader(
                topic_name(self._params.topic_in), idl.PointCloud2, SENSOR_DATA_QOS, self._on_cloud
            ),
            reader(topic_name("/tf"), idl.TFMessage, TF_QOS, self._on_tf),
            reader(topic_name("/tf_static"), idl.TFMessage, TF_STATIC_QOS, self._on_tf_static),
            reader(
                topic_name(TOPIC_CLEAN_MEMORY_REQUEST), idl.Empty, COMMAND_QOS, self._on_clean_topic
            ),
            reader(request_topic, idl.Trigger_Request, COMMAND_QOS, self._on_clean_service),
        ]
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

    # ----------------------------------------------------------------- intake
    def _intake_loop(self) -> None:
        """Take samples off the readers (this thread, never Cyclone's receive thread).

        A listener would run Python on Cyclone's receive thread, which then waits for the
        GIL while mapping runs and lets the socket buffer overflow (lost fragments, lost
        clouds); a wait set keeps the receive path free of Python.
        """
        from cyclonedds.util import duration

        timeout = duration(milliseconds=100)
        while not self._intake_stop.is_set():
            self._waitset.wait(timeout)
            for reader, handler in self._handlers:
                handler(reader)

    # ------------------------------------------------------- middleware callbacks
    def _take(self, reader: Any, kind: str) -> list[Any]:
        """Valid samples of ``reader`` (undecodable ones are counted and logged)."""
        from cyclonedds.internal import InvalidSample

        try:
            samples = reader.take(N=64)
        except Exception as err:  # a sample whose CDR does not decode
            self._live.count_malformed(kind, err)
            return []
        return [s for s in samples if not isinstance(s, InvalidSample)]

    def _on_cloud(self, reader: Any) -> None:
        received_ns = time.monotonic_ns()
        for sample in self._take(reader, "PointCloud2"):
            self._live.offer_cloud(sample, received_ns)

    def _on_tf(self, reader: Any) -> None:
        for sample in self._take(reader, "TFMessage"):
            self._live.offer_tf(sample, static=False)

    def _on_tf_static(self, reader: Any) -> None:
        for sample in self._take(reader, "TFMessage"):
            self._live.offer_tf(sample, static=True)

    def _on_clean_topic(self, reader: Any) -> None:
        for _ in self._take(reader, "Empty"):
            self._live.request_clean()

    def _on_clean_service(self, reader: Any) -> None:
        for _ in self._take(reader, "Trigger_Request"):
            self._live.request_clean(self._reply)

    def _reply(self, success: bool, message: str) -> None:
        writer = self._reply_writer
        if writer is not None:
            writer.write(idl.Trigger_Response(success=success, message=message))

    # ------------------------------------------------------------------ outputs
    def publish(self, outputs: list[Output]) -> None:
        """Publish server outputs on their topics (any thread)."""
        for output in outputs:
            ros_topic = OUTPUT_TOPICS[type(output)]
            writer = self._writers.get(ros_topic)
            if writer is None:  # closed
                return
            writer.write(message_of(output))
            published = self._live.counters.published
            published[ros_topic] = published.get(ros_topic, 0) + 1

    # -------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Start mapping and publishing (compiles the kernels first), then take samples."""
        self._live.start()
        if self._intake is None:
            self._intake = threading.Thread(target=self._intake_loop, name="rb-dds-intake")
            self._intake.daemon = True
            self._intake.start()

    @property
    def core(self) -> ServerCore:
        """The server core (hold :meth:`locked` while touching it from another thread)."""
        return self._live.core

    @property
    def counters(self) -> LiveCounters:
        """Transport counts (a live object)."""
        return self._live.counters

    @property
    def live(self) -> LiveServer:
        """The mapping and output threads (latencies, counters)."""
        return self._live

    @property
    def domain_id(self) -> int:
        """The DDS domain."""
        return self._domain_id

    def locked(self) -> threading.Lock:
        """The lock the mapping and output threads hold while they use the core."""
        return self._live.lock

    def close(self) -> None:
        """Stop the threads, publish a final snapshot, save every dirty chunk, leave DDS."""
        if self._closed:
            return
        self._closed = True
        self._intake_stop.set()
        if self._intake is not None:
            self._intake.join()
        try:
            self._live.close()
        finally:
            self._handlers.clear()
            self._conditions.clear()
            self._waitset = None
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
) -> LiveCounters:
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
