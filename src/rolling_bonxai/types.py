"""Array aliases used in signatures across the package.

Shapes are stated in docstrings where the alias is used; frames and units too.
"""

from __future__ import annotations

from typing import TypeAlias

import numpy as np
from numpy.typing import NDArray

__all__ = ["BoolArray", "ChunkKey", "FloatArray", "IntArray", "LogoddsArray", "Points", "Voxels"]

Points: TypeAlias = NDArray[np.float64]
"""(N, 3) float64 metric points, metres."""
FloatArray: TypeAlias = NDArray[np.float64]
Voxels: TypeAlias = NDArray[np.int32]
"""(N, 3) int32 voxel indices."""
IntArray: TypeAlias = NDArray[np.int64]
LogoddsArray: TypeAlias = NDArray[np.int32]
"""(N,) int32 fixed-point log-odds (scale 1e6)."""
BoolArray: TypeAlias = NDArray[np.bool_]
ChunkKey: TypeAlias = tuple[int, int, int]
"""A chunk coordinate (cx, cy, cz)."""
