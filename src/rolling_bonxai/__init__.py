"""rolling-bonxai: chunked, disk-backed probabilistic 3D occupancy mapping.

Example:
    >>> import numpy as np
    >>> import rolling_bonxai as rb
    >>> m = rb.OccupancyMap(0.1)
    >>> m.insert_point_cloud(np.array([[1.05, 0.05, 0.05]]), (0.05, 0.05, 0.05), 30.0)
    >>> m.is_occupied(np.array([[1.05, 0.05, 0.05]])).tolist()
    [True]
"""

from __future__ import annotations

from rolling_bonxai._numba_cache import configure_numba_cache

configure_numba_cache()

# The public API; everything else is reachable through the subpackages.
from rolling_bonxai.chunk_io import ChunkCells, ChunkIO, IOStats  # noqa: E402
from rolling_bonxai.chunks import (  # noqa: E402
    POLICIES,
    ChunkCoordinateSystem,
    ChunkTimestamp,
    LoadingPolicy,
    NeighborhoodPolicy,
    PlanarNeighborhoodPolicy,
    PolicyContext,
    TemporalNeighborhoodPolicy,
    TransitionManager,
    TransitionState,
    make_policy,
)
from rolling_bonxai.config import RollingParams, dump_params, load_params  # noqa: E402
from rolling_bonxai.errors import (  # noqa: E402
    ChunkFormatError,
    ConfigError,
    RollingBonxaiError,
    StorageError,
    StoreLockedError,
    StoreMismatchError,
    UnsavedChunksError,
)
from rolling_bonxai.grid import (  # noqa: E402
    OccupancyMap,
    OccupancyOptions,
    OccupancyStats,
    logodds,
    probability,
    ray_voxels,
    warmup,
)
from rolling_bonxai.rolling_map import (  # noqa: E402
    RollingOccupancyMap,
    RollingStats,
    UpdateStats,
)
from rolling_bonxai.storage.filesystem import FileChunkStore  # noqa: E402

__all__ = [
    "POLICIES",
    "ChunkCells",
    "ChunkCoordinateSystem",
    "ChunkFormatError",
    "ChunkIO",
    "ChunkTimestamp",
    "ConfigError",
    "FileChunkStore",
    "IOStats",
    "LoadingPolicy",
    "NeighborhoodPolicy",
    "OccupancyMap",
    "OccupancyOptions",
    "OccupancyStats",
    "PlanarNeighborhoodPolicy",
    "PolicyContext",
    "RollingBonxaiError",
    "RollingOccupancyMap",
    "RollingParams",
    "RollingStats",
    "StorageError",
    "StoreLockedError",
    "StoreMismatchError",
    "TemporalNeighborhoodPolicy",
    "TransitionManager",
    "TransitionState",
    "UnsavedChunksError",
    "UpdateStats",
    "dump_params",
    "load_params",
    "logodds",
    "make_policy",
    "probability",
    "ray_voxels",
    "warmup",
]
__version__ = "0.1.0"
