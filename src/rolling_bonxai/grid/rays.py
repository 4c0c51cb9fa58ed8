"""The original's integer ray walk (C §2.6), exposed for tests and tools."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rolling_bonxai.grid import _kernels as k

__all__ = ["ray_voxels"]


def ray_voxels(a: ArrayLike, b: ArrayLike) -> NDArray[np.int32]:
    """Voxels visited walking from voxel ``a`` to voxel ``b``: ``a`` included, ``b`` excluded.

    Args:
        a: (3,) int start voxel.
        b: (3,) int end voxel.

    Returns:
        (K, 3) int32 voxels, K = max(|b - a|) (0 when a == b).
    """
    start = np.asarray(a, dtype=np.int64).reshape(3)
    end = np.asarray(b, dtype=np.int64).reshape(3)
    out = np.zeros((int(np.abs(end - start).max()), 3), dtype=np.int32)
    k.ray_walk(start, end, out)
    return out
