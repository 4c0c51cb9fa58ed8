"""What the mapping loop eats: frames (a cloud and where it was taken) and TF samples.

A :class:`Source` is anything that yields :data:`SourceItem` values in time order: the
simulated drive, a PCD + KITTI folder, a bag, the live node. Sources that know their poses
(the simulation, KITTI folders) put them in the frame; sources that carry TF (bags, the live
node) yield TF messages and leave ``map_from_cloud`` empty, and the server core looks the pose
up at the cloud's stamp.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol, TypeAlias

import numpy as np
from numpy.typing import NDArray

__all__ = ["BadItem", "Frame", "Source", "SourceItem", "TfItem"]


@dataclass(frozen=True, slots=True)
class Frame:
    """One cloud.

    Attributes:
        points: (N, 3) float points in the ``frame_id`` frame, metres (NaN rows allowed:
            they are dropped and counted).
        frame_id: The cloud's frame.
        stamp_ns: Acquisition time, ns (bag/log time or since the Unix epoch).
        map_from_cloud: (4, 4) float64 pose of ``frame_id`` in the map frame when the source
            knows it; None: look it up in the TF buffer at ``stamp_ns``.
        sensor_origin_m: (3,) sensor position in the map frame, metres, when it is not the
            translation of ``map_from_cloud`` (a sensor offset inside a body frame).
        index: Position of the cloud in its source (0-based), for messages and ``--start``.
    """

    points: NDArray[Any]
    frame_id: str
    stamp_ns: int
    map_from_cloud: NDArray[np.float64] | None = None
    sensor_origin_m: NDArray[np.float64] | None = None
    index: int = 0


@dataclass(frozen=True, slots=True)
class TfItem:
    """A TF message (``tf2_msgs/TFMessage``, any duck-typed implementation) to ingest."""

    message: Any
    static: bool


@dataclass(frozen=True, slots=True)
class BadItem:
    """A cloud the source could not read (counted; ``--skip-bad`` goes on past it).

    Attributes:
        index: Position of the cloud in its source.
        stamp_ns: Its stamp, ns (0 if unknown).
        reason: What was wrong, for the user.
    """

    index: int
    stamp_ns: int
    reason: str


SourceItem: TypeAlias = Frame | TfItem | BadItem


class Source(Protocol):
    """A stream of frames and TF samples in time order."""

    def __iter__(self) -> Iterator[SourceItem]:
        """Yield the items in time order."""
        ...

    @property
    def total_frames(self) -> int | None:
        """Number of clouds the source will yield (None when unknown, e.g. live)."""
        ...

    @property
    def offline(self) -> bool:
        """True for recorded data: the run waits for chunk loads (deterministic maps)."""
        ...

    def describe(self) -> str:
        """One line for the user: what is being read."""
        ...
