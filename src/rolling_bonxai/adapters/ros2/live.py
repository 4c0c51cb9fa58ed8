"""Transport-neutral core of a live node: queues, the mapping thread, the output thread.

Shared by the Cyclone DDS node (:mod:`.node`) and the rclpy node (:mod:`.rclpy_node`);
nothing here imports a middleware. The transport's callbacks only queue work:

* clouds go into a :class:`CloudMailbox` (one slot: the newest cloud wins; a replaced
  cloud is counted in ``core.counters.clouds_dropped_queue`` and logged with a rate limit);
* TF messages and clean-memory requests go into bounded queues.

The **mapping thread** ingests the queued TF, runs clean-memory requests, then decodes and
maps the newest cloud with :meth:`ServerCore.on_pointcloud2`. The **output thread** ticks
every 20 ms, asks :meth:`ServerCore.outputs_due` (wall clock) and hands what is due to the
transport's ``publish``. A lock keeps the two threads out of the core at the same time;
serialization and sending happen outside it. Malformed clouds and clouds without a
transform are logged with a rate limit and counted; the node keeps running.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.errors import RollingBonxaiError
from rolling_bonxai.pipeline.outputs import OccupiedVoxelsOut, Output
from rolling_bonxai.pipeline.server import ServerCore

__all__ = ["CloudMailbox", "LiveCounters", "LiveServer", "RateLimitedLog"]

log = logging.getLogger(__name__)

_TICK_S: Final = 0.02
_TF_QUEUE: Final = 10_000
_COMMAND_QUEUE: Final = 16
_LATENCY_SAMPLES: Final = 100_000
_LOG_PERIOD_S: Final = 5.0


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

    def empty(self) -> bool:
        """True when no item waits in the slot."""
        with self._cond:
            return self._item is None

    def wake(self) -> None:
        """Wake a waiting :meth:`take` (it returns None when the slot is empty)."""
        with self._cond:
            self._cond.notify_all()


@dataclass(slots=True)
class LiveCounters:
    """What the transport saw (the mapping counts live in ``core.counters``).

    Attributes:
        clouds_received: Cloud samples received.
        samples_malformed: Samples that could not be decoded (any topic).
        tf_messages: TF messages ingested.
        tf_dropped: TF messages dropped because the TF queue was full.
        clean_requests: Clean-memory requests served (topic and service).
        published: Messages published per ROS topic.
        latencies_ns: Cloud received → first occupied-voxels publication after it was
            mapped, ns (the latest 100k).
        map_latencies_ns: Cloud received → inserted into the map, ns (the latest 100k).
    """

    clouds_received: int = 0
    samples_malformed: int = 0
    tf_messages: int = 0
    tf_dropped: int = 0
    clean_requests: int = 0
    published: dict[str, int] = field(default_factory=dict)
    latencies_ns: deque[int] = field(default_factory=lambda: deque(maxlen=_LATENCY_SAMPLES))
    map_latencies_ns: deque[int] = field(default_factory=lambda: deque(maxlen=_LATENCY_SAMPLES))


Reply = Callable[[bool, str], None]
"""Receives a clean-memory result (``success``, ``message``)."""


class LiveServer:
    """Drive a :class:`ServerCore` from a live transport on two threads of its own.

    Args:
        core: The server core (closed by :meth:`close`).
        publish: Sends outputs (called on the output thread, outside the core lock).
        topic_in: Input topic name, for messages.
        clock_ns: Wall clock for output stamps and timers, ns since the epoch.
    """

    def __init__(
        self,
        core: ServerCore,
        publish: Callable[[list[Output]], None],
        *,
        topic_in: str,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self._core = core
        self._publish = publish
        self._topic_in = topic_in
        self._clock_ns = clock_ns
        self.counters = LiveCounters()
        self.rate_log = RateLimitedLog(log)
        self._lock = threading.Lock()
        self._mailbox = CloudMailbox()
        self._tf_queue: deque[tuple[Any, bool]] = deque()
        self._commands: deque[Reply | None] = deque(maxlen=_COMMAND_QUEUE)
        self._mapped_since_publish: list[int] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closed = False

    @property
    def core(self) -> ServerCore:
        """The server core (hold :attr:`lock` while touching it from another thread)."""
        return self._core

    @property
    def lock(self) -> threading.Lock:
        """The lock the mapping and output threads hold while they use the core."""
        return self._lock

    @property
    def cloud_waiting(self) -> bool:
        """True while a received cloud waits for the mapping thread."""
        return not self._mailbox.empty()

    # ------------------------------------------------------- transport callbacks
    def offer_cloud(self, message: Any, received_ns: int | None = None) -> None:
        """Queue a PointCloud2-shaped message (any binding); the newest one wins."""
        received = time.monotonic_ns() if received_ns is None else received_ns
        self.counters.clouds_received += 1
        if self._mailbox.put((message, received)):
            # only this (transport) thread writes the drop count: no lock, so a transport
            # callback never waits for a mapping insert
            counters = self._core.counters
            counters.clouds_dropped_queue += 1
            self.rate_log.warning(
                "queue",
                f"mapping is slower than {self._topic_in}: dropped a cloud "
                f"({counters.clouds_dropped_queue} so far); the newest cloud is mapped",
            )

    def offer_tf(self, message: Any, *, static: bool) -> None:
        """Queue a TFMessage-shaped message for the mapping thread."""
        if len(self._tf_queue) >= _TF_QUEUE:
            self.counters.tf_dropped += 1
            self.rate_log.warning("tf-queue", "TF queue full: dropped a TF message")
            return
        self._tf_queue.append((message, static))
        self._mailbox.wake()

    def request_clean(self, reply: Reply | None = None) -> None:
        """Queue a clean-memory request; ``reply`` gets the result on the mapping thread."""
        self._commands.append(reply)
        self._mailbox.wake()

    def count_malformed(self, kind: str, error: object) -> None:
        """Count (and log, rate-limited) a sample that could not be decoded."""
        self.counters.samples_malformed += 1
        self.rate_log.warning(f"decode-{kind}", f"dropped an undecodable {kind} sample: {error}")

    # ------------------------------------------------------------------ threads
    def start(self) -> None:
        """Compile the kernels, then start the mapping and output threads (idempotent)."""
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
            except (RollingBonxaiError, ValueError, AttributeError, TypeError) as err:
                self.count_malformed("TFMessage", err)
                continue
            self.counters.tf_messages += 1

    def _run_commands(self) -> None:
        while self._commands:
            reply = self._commands.popleft()
            success, message = self._core.clean_memory()
            self.counters.clean_requests += 1
            if reply is not None:
                reply(success, message)

    def _map_one(self, message: Any, received_ns: int) -> None:
        from rolling_bonxai.adapters.pointcloud2 import from_ros_message

        try:
            cloud = from_ros_message(message)
        except (RollingBonxaiError, ValueError, AttributeError, TypeError) as err:
            result = self._core.on_bad_cloud(str(err))
        else:
            result = self._core.on_pointcloud2(cloud)
        if result.status == "mapped":
            self._mapped_since_publish.append(received_ns)
            self.counters.map_latencies_ns.append(time.monotonic_ns() - received_ns)
        elif result.status == "bad_cloud":
            self.rate_log.warning("bad-cloud", f"skipped a malformed cloud: {result.message}")
        else:
            self.rate_log.warning("tf", f"skipped a cloud without transform: {result.message}")

    def _mapping_loop(self) -> None:
        while not self._stop.is_set():
            item = self._mailbox.take(0.1)
            with self._lock:
                self._drain_tf()
                self._run_commands()
                if item is not None:
                    self._map_one(*item)

    def _output_loop(self) -> None:
        while not self._stop.wait(_TICK_S):
            with self._lock:
                outputs = self._core.outputs_due(self._clock_ns())
                mapped = self._mapped_since_publish
                has_voxels = any(isinstance(o, OccupiedVoxelsOut) for o in outputs)
                if has_voxels:
                    self._mapped_since_publish = []
            if outputs:
                self._publish(outputs)
            if has_voxels:
                now = time.monotonic_ns()
                self.counters.latencies_ns.extend(now - r for r in mapped)

    def latencies_ms(self) -> NDArray[np.float64]:
        """(K,) cloud received → occupied voxels published, milliseconds."""
        return np.asarray(self.counters.latencies_ns, dtype=np.float64) / 1e6

    def close(self) -> None:
        """Stop the threads, publish a final snapshot, close the core (saves every chunk)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._mailbox.wake()
        for thread in self._threads:
            thread.join()
        try:
            with self._lock:
                self._drain_tf()
                final = self._core.all_outputs(self._clock_ns())
            self._publish(final)
        finally:
            self._core.close()
