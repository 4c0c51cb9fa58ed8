"""Bags as a mapping source, and the node's outputs recorded into a bag (extra ``bag``).

:class:`BagCloudSource` turns :class:`~rolling_bonxai.adapters.bag.BagSource` messages into
the loop's items: ``/tf`` and ``/tf_static`` become TF items, clouds are decoded
(:mod:`.pointcloud2`) into frames in their own frame (the server core looks their pose up at
the header stamp), and a cloud that cannot be decoded becomes a :class:`BadItem`.
:class:`BagOutputSink` writes the outputs that fall due, as the live node publishes them.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rolling_bonxai.adapters.pointcloud2 import decode_xyz, encode_xyzrgb, from_ros_message
from rolling_bonxai.errors import BagReadError, RollingBonxaiError
from rolling_bonxai.pipeline.outputs import (
    ChunkMarkersOut,
    ChunkStatsOut,
    OccupiedVoxelsOut,
    Output,
    QuickStatsOut,
    RollingStateOut,
    topic_of,
)
from rolling_bonxai.pipeline.source import BadItem, Frame, SourceItem, TfItem

if TYPE_CHECKING:
    from rolling_bonxai.adapters.bag import BagSource
    from rolling_bonxai.pipeline.server import ServerCore

__all__ = ["BagCloudSource", "BagOutputSink", "output_message"]

log = logging.getLogger(__name__)


class BagCloudSource:
    """The clouds and TF of a :class:`BagSource`, as mapping-loop items.

    Args:
        bag: The open bags (merged in log-time order).
        start: Skip the first ``start`` clouds (their TF is still read).
        max_clouds: Stop after this many clouds (None: all).
    """

    offline = True

    def __init__(self, bag: BagSource, *, start: int = 0, max_clouds: int | None = None) -> None:
        clouds = bag.cloud_count()
        if not 0 <= start <= clouds:
            raise ValueError(
                f"start {start} is outside the bags, which hold {clouds} clouds on "
                f"{bag.cloud_topic}: give 0 .. {clouds} (to resume a run, the number of "
                "clouds it mapped)"
            )
        self.bag = bag
        self.start = start
        self.max_clouds = max_clouds

    @property
    def total_frames(self) -> int:
        """Clouds this source yields."""
        left = max(self.bag.cloud_count() - self.start, 0)
        return left if self.max_clouds is None else min(left, self.max_clouds)

    def describe(self) -> str:
        """One line: topic, clouds and bags."""
        names = ", ".join(p.name for p in self.bag.paths)
        return f"{self.total_frames} clouds of {self.bag.cloud_topic} from {names}"

    def __iter__(self) -> Iterator[SourceItem]:
        from rolling_bonxai.adapters.bag import TF_STATIC_TOPIC, TF_TIMEOUT_NS, TF_TOPIC

        # Hold each cloud back behind TF logged up to 0.1 s after it, as the live node waits.
        messages = self.bag.messages(self.start, tf_wait_ns=TF_TIMEOUT_NS)
        index = self.start
        end = self.start + self.total_frames
        while index < end:
            try:
                message = next(messages)
            except StopIteration:
                return
            except BagReadError as err:
                if not err.recoverable:
                    raise
                if err.topic == self.bag.cloud_topic:
                    yield BadItem(err.index or index, err.stamp_ns or 0, str(err))
                    index += 1
                else:
                    log.warning("skipped a TF message that cannot be read: %s", err)
                continue
            if message.topic in (TF_TOPIC, TF_STATIC_TOPIC):
                yield TfItem(message.message, static=message.topic == TF_STATIC_TOPIC)
                continue
            yield _frame(message.message, index, message.stamp_ns)
            index += 1


def _frame(message: Any, index: int, log_stamp_ns: int) -> Frame | BadItem:
    """A cloud message as a frame in its own frame, or why it cannot be read."""
    try:
        cloud = from_ros_message(message)
        points = decode_xyz(cloud)
    except (RollingBonxaiError, ValueError, AttributeError, TypeError) as err:
        return BadItem(index, log_stamp_ns, f"malformed PointCloud2: {err}")
    return Frame(points, cloud.frame_id, cloud.stamp_ns, index=index)


def output_message(output: Output) -> Any:
    """The rosbags message the live node publishes for ``output``."""
    from rolling_bonxai.adapters import ros_interfaces as ri

    if isinstance(output, OccupiedVoxelsOut):
        cloud = encode_xyzrgb(
            output.points_m, output.rgb, frame_id=output.frame_id, stamp_ns=output.stamp_ns
        )
        return ri.pointcloud2_msg(cloud)
    if isinstance(output, ChunkMarkersOut):
        cubes = [(i, b.center_m, b.size_m, b.rgba) for i, b in enumerate(output.boxes)]
        return ri.marker_array_msg(output.stamp_ns, output.frame_id, cubes)
    if isinstance(output, ChunkStatsOut):
        return ri.chunk_stats_msg(
            output.stamp_ns,
            output.frame_id,
            output.active_chunk_count,
            output.dirty_chunk_count,
            output.clean_chunk_count,
        )
    if isinstance(output, QuickStatsOut):
        return ri.quick_stats_msg(
            output.stamp_ns,
            output.frame_id,
            total_memory_mib=output.total_memory_mib,
            grid_memory_mib=output.grid_memory_mib,
            buffer_memory_mib=output.buffer_memory_mib,
            total_active_cells=output.total_active_cells,
            total_insertions=output.total_insertions,
            hit_points_added=output.hit_points_added,
            miss_points_added=output.miss_points_added,
            has_data=output.has_data,
        )
    if isinstance(output, RollingStateOut):
        return ri.rolling_state_msg(output.stamp_ns, output.frame_id, output.state)
    raise TypeError(f"not a server output: {type(output).__name__}")


class BagOutputSink:
    """Record the outputs into an MCAP file, on the live node's topics and types.

    Args:
        path: ``OUT.mcap`` (must not exist); written to a temporary name and renamed at
            :meth:`close`, so an interrupted run never leaves a half-written file there.
    """

    def __init__(self, path: Path) -> None:
        from rolling_bonxai.adapters.bag_writer import OutputBagWriter

        self._writer = OutputBagWriter(path)
        self.path = path

    def write_outputs(self, core: ServerCore, outputs: list[Output], now_ns: int) -> None:
        """Write each output at ``now_ns`` (bag time)."""
        for output in outputs:
            self._writer.write(topic_of(output), now_ns, output_message(output))

    def finish(self, core: ServerCore, now_ns: int) -> None:
        """Nothing more: the recording holds what the live node would have published."""

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return dict(self._writer.counts)

    def close(self) -> None:
        """Finish the file."""
        self._writer.close()
