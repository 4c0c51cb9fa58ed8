"""The server's outputs as plain data: what the node publishes, with no transport in it.

Each front end (the live ROS 2 node, the bag recorder, the Foxglove viewer) turns these
values into its own messages. Topic names and QoS are the original's (SPEC A13, C10.1).
Points are voxel **centres** in the map frame (``frame_id``), metres; stamps are int ns
since the Unix epoch (or bag time for offline runs).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Final, Literal, TypeAlias

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.types import ChunkKey

__all__ = [
    "CHUNK_COLORS",
    "OUTPUT_TOPICS",
    "TOPIC_CHUNK_MARKERS",
    "TOPIC_CHUNK_STATS",
    "TOPIC_CLEAN_MEMORY",
    "TOPIC_CLEAN_MEMORY_REQUEST",
    "TOPIC_OCCUPIED_VOXELS",
    "TOPIC_QOS",
    "TOPIC_QUICK_STATS",
    "TOPIC_TRANSITION_STATE",
    "ChunkBox",
    "ChunkMarkersOut",
    "ChunkStatsOut",
    "ChunkStatus",
    "Durability",
    "OccupiedVoxelsOut",
    "Output",
    "OutputQos",
    "QuickStatsOut",
    "Reliability",
    "RollingStateOut",
    "topic_of",
]

TOPIC_OCCUPIED_VOXELS: Final = "/rolling_bonxai/occupied_voxels"
TOPIC_CHUNK_STATS: Final = "/rolling_bonxai/chunk_stats"
TOPIC_QUICK_STATS: Final = "/rolling_bonxai/quick_occupancy_stats"
TOPIC_CHUNK_MARKERS: Final = "/rolling_bonxai/chunk_markers"
TOPIC_TRANSITION_STATE: Final = "/rolling_bonxai/transition_state"
TOPIC_CLEAN_MEMORY: Final = "/rolling_bonxai/clean_memory"
"""The std_srvs/Trigger service of the original."""
TOPIC_CLEAN_MEMORY_REQUEST: Final = "/rolling_bonxai/clean_memory_request"
"""Topic equivalent of the service (std_msgs/Empty in, works across DDS vendors)."""


class Reliability(Enum):
    """DDS reliability of a topic."""

    RELIABLE = "reliable"
    BEST_EFFORT = "best_effort"


class Durability(Enum):
    """DDS durability of a topic (transient local = latched)."""

    VOLATILE = "volatile"
    TRANSIENT_LOCAL = "transient_local"


@dataclass(frozen=True, slots=True)
class OutputQos:
    """QoS an output topic is offered with (keep-last ``depth``)."""

    reliability: Reliability
    durability: Durability
    depth: int


TOPIC_QOS: Final[dict[str, OutputQos]] = {
    TOPIC_OCCUPIED_VOXELS: OutputQos(Reliability.RELIABLE, Durability.TRANSIENT_LOCAL, 1),
    TOPIC_CHUNK_STATS: OutputQos(Reliability.RELIABLE, Durability.VOLATILE, 10),
    TOPIC_QUICK_STATS: OutputQos(Reliability.RELIABLE, Durability.VOLATILE, 10),
    TOPIC_CHUNK_MARKERS: OutputQos(Reliability.RELIABLE, Durability.VOLATILE, 1),
    TOPIC_TRANSITION_STATE: OutputQos(Reliability.RELIABLE, Durability.VOLATILE, 10),
}
"""The original's QoS per output topic (C10.1)."""

ChunkStatus: TypeAlias = Literal["dirty", "clean", "pending"]

CHUNK_COLORS: Final[dict[str, tuple[float, float, float, float]]] = {
    "dirty": (0.0, 1.0, 0.0, 0.15),
    "clean": (0.0, 0.0, 1.0, 0.15),
    "pending": (0.5, 0.5, 0.5, 0.15),
}
"""RGBA of a chunk box by status (the original's marker colours)."""


@dataclass(frozen=True, slots=True)
class ChunkBox:
    """One chunk drawn as a cube.

    Attributes:
        key: Chunk coordinate.
        center_m: Centre of the chunk in the map frame, metres.
        size_m: Edge length, metres.
        status: ``dirty`` / ``clean`` (in memory) or ``pending`` (load in flight).
    """

    key: ChunkKey
    center_m: tuple[float, float, float]
    size_m: float
    status: ChunkStatus

    @property
    def rgba(self) -> tuple[float, float, float, float]:
        """Colour of the box (:data:`CHUNK_COLORS`)."""
        return CHUNK_COLORS[self.status]


@dataclass(frozen=True, slots=True)
class OccupiedVoxelsOut:
    """``/rolling_bonxai/occupied_voxels``: every occupied voxel in memory.

    Attributes:
        stamp_ns: Header stamp, ns.
        frame_id: Map frame.
        points_m: (N, 3) float32 voxel centres, map frame, metres.
        rgb: (N, 3) uint8 colour by height.
    """

    stamp_ns: int
    frame_id: str
    points_m: NDArray[np.float32]
    rgb: NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class ChunkMarkersOut:
    """``/rolling_bonxai/chunk_markers``: DELETEALL, then one cube per box (ids 0..n-1)."""

    stamp_ns: int
    frame_id: str
    boxes: tuple[ChunkBox, ...]


@dataclass(frozen=True, slots=True)
class ChunkStatsOut:
    """``rolling_bonxai_msgs/ChunkStats``."""

    stamp_ns: int
    frame_id: str
    active_chunk_count: int
    dirty_chunk_count: int
    clean_chunk_count: int


@dataclass(frozen=True, slots=True)
class QuickStatsOut:
    """``rolling_bonxai_msgs/QuickOccupancyStats`` (memory in MiB = 1024² bytes)."""

    stamp_ns: int
    frame_id: str
    total_memory_mib: float
    grid_memory_mib: float
    buffer_memory_mib: float
    total_active_cells: int
    total_insertions: int
    hit_points_added: int
    miss_points_added: int
    has_data: bool


@dataclass(frozen=True, slots=True)
class RollingStateOut:
    """``rolling_bonxai_msgs/RollingState``: the transition state's name."""

    stamp_ns: int
    frame_id: str
    state: str


Output: TypeAlias = (
    OccupiedVoxelsOut | ChunkMarkersOut | ChunkStatsOut | QuickStatsOut | RollingStateOut
)
"""Any output of the server core."""

OUTPUT_TOPICS: Final[dict[type, str]] = {
    OccupiedVoxelsOut: TOPIC_OCCUPIED_VOXELS,
    ChunkMarkersOut: TOPIC_CHUNK_MARKERS,
    ChunkStatsOut: TOPIC_CHUNK_STATS,
    QuickStatsOut: TOPIC_QUICK_STATS,
    RollingStateOut: TOPIC_TRANSITION_STATE,
}
"""The topic each output type is published on."""


def topic_of(output: Output) -> str:
    """The topic ``output`` is published on."""
    return OUTPUT_TOPICS[type(output)]
