"""Merging two robots' evidence for one chunk: ``current + (mine - base)``, clamped.

Pure numpy, no I/O. A robot loaded a chunk at some version (its *base*), added evidence
(*mine*), and finds that another robot saved the chunk meanwhile (*current*). What the robot
added is, per cell, ``mine - base`` in fixed-point log-odds; the merge adds that to the
current value and clamps to the sensor model's range, so neither robot's evidence is
overwritten. A cell absent from a chunk has log-odds 0 (unknown).

What it cannot promise: the result equals replaying every scan in one order only while no
cell reached a clamp. A robot whose cell sat at the upper clamp and saw more hits recorded
nothing for those hits (its delta is smaller than its evidence), and ``clamp(a + b)`` differs
from clamping after each hit when the hits and misses of the two robots interleave. See
``docs/postgres.md`` for the measured effect.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["merge_evidence"]

_Cells = tuple[NDArray[np.int32], NDArray[np.int32]]


def merge_evidence(base: _Cells, mine: _Cells, current: _Cells, clamp: tuple[int, int]) -> _Cells:
    """``clamp(current + (mine - base))`` per cell, over the union of the three cell sets.

    Args:
        base: (voxels (K, 3) int32, logodds (K,) int32): the chunk as this robot loaded it.
        mine: The same for the chunk as this robot holds it now.
        current: The same for the chunk as it is stored now (another robot's save).
        clamp: (min, max) fixed-point log-odds (scale 1e6).

    Returns:
        (voxels (M, 3) int32, logodds (M,) int32) sorted by voxel: every cell held by
        ``mine`` or ``current`` (a cell only in ``base`` was dropped by both).

    Raises:
        ValueError: If ``clamp`` is not ordered.
    """
    lo, hi = int(clamp[0]), int(clamp[1])
    if lo > hi:
        raise ValueError(f"clamp must be (min, max) with min <= max, got {clamp!r}")
    parts = (base, mine, current)
    allvox = np.concatenate([np.asarray(p[0], dtype=np.int32).reshape(-1, 3) for p in parts])
    union, inverse = np.unique(allvox, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    values = np.zeros((3, union.shape[0]), dtype=np.int64)
    held = np.zeros(union.shape[0], dtype=bool)
    start = 0
    for row, part in enumerate(parts):
        n = int(np.asarray(part[1]).shape[0])
        idx = inverse[start : start + n]
        values[row, idx] = np.asarray(part[1], dtype=np.int64)
        if row > 0:
            held[idx] = True
        start += n
    merged = np.clip(values[2] + (values[1] - values[0]), lo, hi)
    voxels = np.ascontiguousarray(union[held], dtype=np.int32)
    return voxels, merged[held].astype(np.int32)
