"""Chunk coordinates: which chunk owns which voxel, and where chunks sit in the world.

Conventions (SPEC A5, A6):

* A point ``p`` (metres, map frame) lies in voxel ``floor(p * (1 / resolution))`` per axis,
  computed in float64 with the reciprocal, exactly as the grid does.
* ``n = chunk_size / resolution`` must be a whole number of voxels. Chunk ``c`` (per axis)
  owns the voxel indices ``[c·n − ⌊n/2⌋, (c+1)·n − ⌊n/2⌋)``; every voxel belongs to exactly
  one chunk and chunk (0, 0, 0) is centred on the world origin (exactly, for even ``n``).
* A point belongs to the chunk that owns its voxel, so ``chunk_from_point`` is by
  construction ``chunk_from_voxel ∘ voxel_from_point``. For even ``n`` chunk ``c`` spans
  ``[c·s − s/2, c·s + s/2)``: ``−s/2`` belongs to chunk 0 and ``+s/2`` to chunk 1.

The neighbour helpers are plain functions over chunk keys (3-tuples of ints).
"""

from __future__ import annotations

import enum
import logging
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from rolling_bonxai.errors import ConfigError
from rolling_bonxai.types import ChunkKey, FloatArray, IntArray, Voxels

__all__ = [
    "ChunkCoordinateSystem",
    "NeighbourType",
    "all_neighbours",
    "as_chunk_key",
    "chebyshev_distance",
    "corner_neighbours",
    "edge_neighbours",
    "face_neighbours",
    "neighbour_type",
    "neighbours_within",
]

log = logging.getLogger(__name__)

_WHOLE_TOLERANCE = 1e-6
_INT32_MIN = -(2**31)
_INT32_MAX = 2**31 - 1

_RESOLUTION_KEY = "occupancy.resolution"
_CHUNK_SIZE_KEY = "rolling.coordinate_system.chunk_size"


class NeighbourType(enum.IntEnum):
    """How a chunk offset relates to the source chunk (C4 ``getNeighbourType``).

    The values of SOURCE..CORNER are the number of axes that change.
    """

    SOURCE = 0
    FACE = 1
    EDGE = 2
    CORNER = 3
    INDETERMINATE = 4


# ---------------------------------------------------------------------------------------------
# Chunk keys and neighbourhoods
# ---------------------------------------------------------------------------------------------


def as_chunk_key(chunk: ArrayLike) -> ChunkKey:
    """Return ``chunk`` as a 3-tuple of Python ints.

    Args:
        chunk: (3,) integer chunk coordinate (tuple, list or integer array).

    Returns:
        The chunk key ``(cx, cy, cz)``.

    Raises:
        ValueError: if ``chunk`` is not three integers.
    """
    if (
        isinstance(chunk, tuple)
        and len(chunk) == 3
        and type(chunk[0]) is int
        and type(chunk[1]) is int
        and type(chunk[2]) is int
    ):
        return chunk  # the common case, without a numpy round trip
    arr = np.asarray(chunk)
    if arr.shape != (3,) or arr.dtype.kind not in "iu":
        raise ValueError(f"a chunk key must be three integers, got {chunk!r}")
    return (int(arr[0]), int(arr[1]), int(arr[2]))


def chebyshev_distance(a: ArrayLike, b: ArrayLike) -> int:
    """Chebyshev (L∞) distance between two chunk keys, in chunks.

    Args:
        a: (3,) integer chunk key.
        b: (3,) integer chunk key.

    Returns:
        ``max(|a − b|)`` over the three axes.
    """
    ka, kb = as_chunk_key(a), as_chunk_key(b)
    return max(abs(ka[0] - kb[0]), abs(ka[1] - kb[1]), abs(ka[2] - kb[2]))


def neighbour_type(delta: ArrayLike) -> NeighbourType:
    """Classify a chunk offset.

    Args:
        delta: (3,) integer offset ``neighbour − source``.

    Returns:
        INDETERMINATE if any component has magnitude > 1, else SOURCE/FACE/EDGE/CORNER by the
        number of non-zero components (0/1/2/3).
    """
    d = as_chunk_key(delta)
    if any(abs(v) > 1 for v in d):
        return NeighbourType.INDETERMINATE
    return NeighbourType(sum(1 for v in d if v != 0))


def neighbours_within(chunk: ArrayLike, radius: int) -> list[ChunkKey]:
    """Every chunk within Chebyshev distance ``radius`` of ``chunk``, the centre excluded.

    The order is the original's: dx outermost, then dy, dz innermost, each from −r to r.

    Args:
        chunk: (3,) integer centre chunk key.
        radius: Chebyshev radius in chunks, ≥ 0.

    Returns:
        ``(2r+1)³ − 1`` chunk keys.

    Raises:
        ValueError: if ``radius`` is negative or not an int.
    """
    if isinstance(radius, bool) or not isinstance(radius, int | np.integer) or radius < 0:
        raise ValueError(f"radius must be a non-negative int, got {radius!r}")
    cx, cy, cz = as_chunk_key(chunk)
    r = int(radius)
    span = range(-r, r + 1)
    return [
        (cx + dx, cy + dy, cz + dz)
        for dx in span
        for dy in span
        for dz in span
        if dx != 0 or dy != 0 or dz != 0
    ]


def _neighbours_of_type(chunk: ArrayLike, kind: NeighbourType) -> list[ChunkKey]:
    cx, cy, cz = as_chunk_key(chunk)
    return [
        (cx + dx, cy + dy, cz + dz)
        for dx in (-1, 0, 1)
        for dy in (-1, 0, 1)
        for dz in (-1, 0, 1)
        if (dx != 0) + (dy != 0) + (dz != 0) == kind
    ]


def face_neighbours(chunk: ArrayLike) -> list[ChunkKey]:
    """The 6 face neighbours of ``chunk``, in the order +x, −x, +y, −y, +z, −z.

    Args:
        chunk: (3,) integer chunk key.

    Returns:
        Six chunk keys.
    """
    cx, cy, cz = as_chunk_key(chunk)
    return [
        (cx + 1, cy, cz),
        (cx - 1, cy, cz),
        (cx, cy + 1, cz),
        (cx, cy - 1, cz),
        (cx, cy, cz + 1),
        (cx, cy, cz - 1),
    ]


def edge_neighbours(chunk: ArrayLike) -> list[ChunkKey]:
    """The 12 edge neighbours of ``chunk`` (two axes change), in dx, dy, dz loop order.

    Args:
        chunk: (3,) integer chunk key.

    Returns:
        Twelve chunk keys.
    """
    return _neighbours_of_type(chunk, NeighbourType.EDGE)


def corner_neighbours(chunk: ArrayLike) -> list[ChunkKey]:
    """The 8 corner neighbours of ``chunk`` (all axes change), in dx, dy, dz loop order.

    Args:
        chunk: (3,) integer chunk key.

    Returns:
        Eight chunk keys.
    """
    return _neighbours_of_type(chunk, NeighbourType.CORNER)


def all_neighbours(chunk: ArrayLike) -> list[ChunkKey]:
    """The 26 neighbours of ``chunk`` (``neighbours_within(chunk, 1)``).

    Args:
        chunk: (3,) integer chunk key.

    Returns:
        Twenty-six chunk keys.
    """
    return neighbours_within(chunk, 1)


# ---------------------------------------------------------------------------------------------
# Argument checks (once, at the API edge)
# ---------------------------------------------------------------------------------------------


def _as_points(points: ArrayLike) -> tuple[FloatArray, bool]:
    """Return ``points`` as an (N, 3) float64 array and whether a single (3,) point was given."""
    arr = np.asarray(points, dtype=np.float64)
    single = arr.shape == (3,)
    if single:
        arr = arr.reshape(1, 3)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (3,) or (N, 3), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("points must be finite (no NaN or inf)")
    return arr, single


def _as_voxels(voxels: ArrayLike) -> tuple[IntArray, bool]:
    """Return ``voxels`` as an (N, 3) int64 array and whether a single (3,) voxel was given."""
    arr = np.asarray(voxels)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"voxel indices must be integers, got dtype {arr.dtype}")
    single = arr.shape == (3,)
    if single:
        arr = arr.reshape(1, 3)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"voxels must have shape (3,) or (N, 3), got {arr.shape}")
    if arr.size and (arr.min() < _INT32_MIN or arr.max() > _INT32_MAX):
        raise ValueError("voxel indices must lie in the int32 range")
    return arr.astype(np.int64, copy=False), single


def _check_positive_finite(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{key}={value!r} must be a number")
    out = float(value)
    if not math.isfinite(out) or out <= 0.0:
        raise ConfigError(f"{key}={value!r} must be a finite number > 0")
    return out


def _fmt(value: float) -> str:
    """Format a metric size without float noise (17 · 0.3 → ``5.1``)."""
    return f"{round(value, 9):g}"


# ---------------------------------------------------------------------------------------------
# The coordinate system
# ---------------------------------------------------------------------------------------------


class ChunkCoordinateSystem:
    """Maps points and voxels to chunks and chunks to their voxel and metric extents.

    Args:
        resolution: voxel edge length in metres, > 0.
        chunk_size: chunk edge length in metres, > 0 and a whole multiple of ``resolution``
            (within 1e-6 voxels).

    Raises:
        ConfigError: if either value is not finite and positive, or ``chunk_size`` is not a
            whole number of voxels (the message names the nearest valid chunk sizes).
    """

    __slots__ = ("_chunk_size", "_inv_resolution", "_n", "_offset", "_resolution")

    def __init__(self, resolution: float, chunk_size: float) -> None:
        res = _check_positive_finite(resolution, _RESOLUTION_KEY)
        size = _check_positive_finite(chunk_size, _CHUNK_SIZE_KEY)
        voxels = size / res
        n = round(voxels)
        if n < 1 or abs(voxels - n) > _WHOLE_TOLERANCE:
            below, above = math.floor(voxels), math.ceil(voxels)
            sizes = [_fmt(k * res) for k in (below, above) if k >= 1]
            raise ConfigError(
                f"{_CHUNK_SIZE_KEY}={chunk_size!r} is not a whole number of voxels at resolution "
                f"{resolution!r} ({voxels:.2f} voxels); nearest valid sizes: {', '.join(sizes)}"
            )
        self._resolution = res
        self._chunk_size = size
        self._inv_resolution = 1.0 / res
        self._n = int(n)
        self._offset = self._n // 2

    # -- properties ---------------------------------------------------------------------------

    @property
    def resolution(self) -> float:
        """Voxel edge length in metres."""
        return self._resolution

    @property
    def chunk_size(self) -> float:
        """Chunk edge length in metres, as configured."""
        return self._chunk_size

    @property
    def voxels_per_chunk(self) -> int:
        """Voxels per chunk edge, ``n = chunk_size / resolution``."""
        return self._n

    @property
    def voxel_offset(self) -> int:
        """``⌊n/2⌋``: chunk ``c`` starts at voxel ``c·n − ⌊n/2⌋``."""
        return self._offset

    def __repr__(self) -> str:
        return (
            f"ChunkCoordinateSystem(resolution={self._resolution!r}, "
            f"chunk_size={self._chunk_size!r})"
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ChunkCoordinateSystem):
            return NotImplemented
        return (self._resolution, self._n) == (other._resolution, other._n)

    def __hash__(self) -> int:
        return hash((self._resolution, self._n))

    # -- conversions --------------------------------------------------------------------------

    def voxel_from_point(self, points: ArrayLike) -> Voxels:
        """Voxel indices of metric points: ``floor(p · (1/resolution))`` in float64.

        Args:
            points: (N, 3) or (3,) float points in metres, map frame.

        Returns:
            (N, 3) or (3,) int32 voxel indices.

        Raises:
            ValueError: if the shape is wrong, a value is not finite, or a voxel index falls
                outside the int32 range.
        """
        p, single = _as_points(points)
        v = np.floor(p * self._inv_resolution)
        if v.size and (v.min() < _INT32_MIN or v.max() > _INT32_MAX):
            raise ValueError("points lie outside the int32 voxel range of this resolution")
        out = v.astype(np.int32)
        return out[0] if single else out

    def chunk_from_voxel(self, voxels: ArrayLike) -> Voxels:
        """Chunk keys owning voxels: ``(v + ⌊n/2⌋) // n`` (floor division, in int64).

        Args:
            voxels: (N, 3) or (3,) integer voxel indices (within the int32 range).

        Returns:
            (N, 3) or (3,) int32 chunk coordinates.

        Raises:
            ValueError: if the shape or dtype is wrong or an index is outside int32.
        """
        v, single = _as_voxels(voxels)
        out = np.floor_divide(v + self._offset, self._n).astype(np.int32)
        return out[0] if single else out

    def chunk_from_point(self, points: ArrayLike) -> Voxels:
        """Chunk keys owning metric points; ``chunk_from_voxel(voxel_from_point(points))``.

        Args:
            points: (N, 3) or (3,) float points in metres, map frame.

        Returns:
            (N, 3) or (3,) int32 chunk coordinates.

        Raises:
            ValueError: as ``voxel_from_point``.
        """
        return self.chunk_from_voxel(self.voxel_from_point(points))

    def chunk_key_from_point(self, point: ArrayLike) -> ChunkKey:
        """The chunk key owning one point, as a tuple of ints.

        Args:
            point: (3,) float point in metres, map frame.

        Returns:
            ``(cx, cy, cz)``.

        Raises:
            ValueError: if ``point`` is not one finite 3-vector in the int32 voxel range.
        """
        if np.shape(point) != (3,):
            raise ValueError(f"point must have shape (3,), got {np.shape(point)}")
        # The rule of chunk_from_point on three Python floats: the same float64 products
        # and floors, without numpy's per-call cost (the transition manager asks per scan).
        x, y, z = (float(c) for c in np.asarray(point, dtype=np.float64))
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise ValueError("points must be finite (no NaN or inf)")
        inv, n, offset = self._inv_resolution, self._n, self._offset
        vx, vy, vz = math.floor(x * inv), math.floor(y * inv), math.floor(z * inv)
        if min(vx, vy, vz) < _INT32_MIN or max(vx, vy, vz) > _INT32_MAX:
            raise ValueError("points lie outside the int32 voxel range of this resolution")
        return ((vx + offset) // n, (vy + offset) // n, (vz + offset) // n)

    # -- extents ------------------------------------------------------------------------------

    def chunk_voxel_bounds(self, chunk: ArrayLike) -> tuple[IntArray, IntArray]:
        """Half-open voxel index range ``[lo, hi)`` owned by a chunk.

        Args:
            chunk: (3,) integer chunk key.

        Returns:
            ``(lo, hi)``, each a (3,) int64 array; ``hi − lo == n`` on every axis.
        """
        c = np.asarray(as_chunk_key(chunk), dtype=np.int64)
        lo = c * self._n - self._offset
        return lo, lo + self._n

    def chunk_metric_bounds(self, chunk: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Half-open metric box ``[lo, hi)`` of a chunk: its voxel bounds × resolution.

        For even ``n`` this is ``[c·s − s/2, c·s + s/2)``.

        Args:
            chunk: (3,) integer chunk key.

        Returns:
            ``(lo, hi)``, each a (3,) float64 array in metres, map frame.
        """
        lo, hi = self.chunk_voxel_bounds(chunk)
        res = self._resolution
        return lo.astype(np.float64) * res, hi.astype(np.float64) * res

    def chunk_center(self, chunk: ArrayLike) -> FloatArray:
        """Centre of a chunk's metric box.

        Args:
            chunk: (3,) integer chunk key.

        Returns:
            (3,) float64 point in metres, map frame (``c·s`` for even ``n``).
        """
        lo, hi = self.chunk_metric_bounds(chunk)
        out: FloatArray = 0.5 * (lo + hi)
        return out

    def is_point_in_chunk(self, point: ArrayLike, chunk: ArrayLike) -> bool:
        """Whether ``chunk`` owns ``point`` (the same rule as ``chunk_from_point``).

        Args:
            point: (3,) float point in metres, map frame.
            chunk: (3,) integer chunk key.

        Returns:
            True iff ``chunk_from_point(point) == chunk``.
        """
        return self.chunk_key_from_point(point) == as_chunk_key(chunk)

    def distance_to_boundary(
        self, point: ArrayLike, chunk: ArrayLike, axis: int | None = None
    ) -> float:
        """Distance from a point inside a chunk to the nearest face of its metric box.

        Args:
            point: (3,) float point in metres, map frame.
            chunk: (3,) integer chunk key.
            axis: 0, 1 or 2 to measure along one axis only; None for the minimum over all.

        Returns:
            Metres (≥ 0), or −1.0 if ``chunk`` does not own ``point``.

        Raises:
            ValueError: if ``axis`` is not None, 0, 1 or 2, or ``point`` is invalid.
        """
        if axis is not None and (isinstance(axis, bool) or axis not in (0, 1, 2)):
            raise ValueError(f"axis must be None, 0, 1 or 2, got {axis!r}")
        if not self.is_point_in_chunk(point, chunk):
            return -1.0
        p = [float(c) for c in np.asarray(point, dtype=np.float64)]
        res, n, offset = self._resolution, self._n, self._offset
        d = []
        for c, key in zip(p, as_chunk_key(chunk), strict=True):
            lo = float(key * n - offset) * res  # chunk_metric_bounds, on Python floats
            hi = float(key * n - offset + n) * res
            d.append(min(abs(c - lo), abs(hi - c)))
        return d[axis] if axis is not None else min(d)

    # -- neighbour helpers, also reachable from an instance -----------------------------------

    face_neighbours = staticmethod(face_neighbours)
    edge_neighbours = staticmethod(edge_neighbours)
    corner_neighbours = staticmethod(corner_neighbours)
    all_neighbours = staticmethod(all_neighbours)
    neighbours_within = staticmethod(neighbours_within)
    chebyshev_distance = staticmethod(chebyshev_distance)
    neighbour_type = staticmethod(neighbour_type)
