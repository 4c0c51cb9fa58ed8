"""One mapping loop for every front end: sources in, the server core, outputs out.

* :mod:`.source`: :class:`Frame`, TF items and the :class:`Source` protocol.
* :mod:`.server`: :class:`ServerCore`, the node's callback and outputs without transport.
* :mod:`.outputs`: the outputs as plain data, with the original's topic names and QoS.
"""

from __future__ import annotations

from rolling_bonxai.pipeline.outputs import (
    ChunkBox,
    ChunkMarkersOut,
    ChunkStatsOut,
    OccupiedVoxelsOut,
    Output,
    QuickStatsOut,
    RollingStateOut,
)
from rolling_bonxai.pipeline.server import CloudResult, ServerCore, ServerCounters
from rolling_bonxai.pipeline.source import BadItem, Frame, Source, SourceItem, TfItem

__all__ = [
    "BadItem",
    "ChunkBox",
    "ChunkMarkersOut",
    "ChunkStatsOut",
    "CloudResult",
    "Frame",
    "OccupiedVoxelsOut",
    "Output",
    "QuickStatsOut",
    "RollingStateOut",
    "ServerCore",
    "ServerCounters",
    "Source",
    "SourceItem",
    "TfItem",
]
