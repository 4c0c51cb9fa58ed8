"""The rolling logic, pure: positions and stamps in, decisions out.

* :mod:`~rolling_bonxai.chunks.coordinates`: which chunk owns which voxel (SPEC A6).
* :mod:`~rolling_bonxai.chunks.transitions`: when the reference chunk moves (A7).
* :mod:`~rolling_bonxai.chunks.policies`: which chunks to keep in memory (A8).
* :mod:`~rolling_bonxai.chunks.window`: what enters and leaves a cube window as it moves.
* :mod:`~rolling_bonxai.chunks.timestamp`: what a chunk's ``.timestamp`` file holds.
"""

from __future__ import annotations

from rolling_bonxai.chunks.coordinates import (
    ChunkCoordinateSystem,
    NeighbourType,
    all_neighbours,
    as_chunk_key,
    chebyshev_distance,
    corner_neighbours,
    edge_neighbours,
    face_neighbours,
    neighbour_type,
    neighbours_within,
)
from rolling_bonxai.chunks.policies import (
    POLICIES,
    LoadingPolicy,
    NeighborhoodPolicy,
    PlanarNeighborhoodPolicy,
    PolicyContext,
    TemporalNeighborhoodPolicy,
    make_policy,
    neighbourhood_window,
    prepare_window,
    wanted_chunks,
)
from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.chunks.transitions import TransitionManager, TransitionState
from rolling_bonxai.chunks.window import CubeWanted, cube_window_change
from rolling_bonxai.types import ChunkKey

__all__ = [
    "POLICIES",
    "ChunkCoordinateSystem",
    "ChunkKey",
    "ChunkTimestamp",
    "CubeWanted",
    "LoadingPolicy",
    "NeighborhoodPolicy",
    "NeighbourType",
    "PlanarNeighborhoodPolicy",
    "PolicyContext",
    "TemporalNeighborhoodPolicy",
    "TransitionManager",
    "TransitionState",
    "all_neighbours",
    "as_chunk_key",
    "chebyshev_distance",
    "corner_neighbours",
    "cube_window_change",
    "edge_neighbours",
    "face_neighbours",
    "make_policy",
    "neighbour_type",
    "neighbourhood_window",
    "neighbours_within",
    "prepare_window",
    "wanted_chunks",
]
