"""When the robot has really moved to another chunk: a hysteresis state machine (SPEC A7, C5).

The manager keeps a *reference chunk* (the one the map's window is centred on). Crossing
into a neighbouring chunk only moves the reference once the robot is at least
``Z = hysteresis_ratio · chunk_size`` metres past the shared face, so a robot driving along
a boundary does not make the map load and evict chunks on every scan. A jump of more than
one chunk (Chebyshev) moves the reference at once.

States after ``update`` returns:

* STABLE_SOURCE: in the reference chunk, at least ``Z`` from each of its faces.
* HYSTERESIS_SOURCE: in the reference chunk, closer than ``Z`` to a face.
* HYSTERESIS_NEXT: in a neighbour of the reference chunk, less than ``Z`` past the face.
* STABLE_NEXT: never current after ``update`` returns: it is the *previous* state after a
  confirmed transition, whose new state is the one the position really has in its new
  chunk (STABLE_SOURCE or HYSTERESIS_SOURCE; the original always said STABLE_SOURCE).

Ratios above 0.5 (``Z > s/2``) are accepted: no point of a chunk is ``Z`` from every face,
so STABLE_SOURCE is never reached and the robot is always HYSTERESIS_SOURCE in its chunk;
confirmations need a penetration of ``Z`` into the neighbour, which for ``Z = s`` (ratio 1.0)
coincides with entering the chunk beyond it, where the jump rule moves the reference. The
reference therefore still follows the robot, only later.
"""

from __future__ import annotations

import enum
import logging
import math

import numpy as np
from numpy.typing import ArrayLike

from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem, chebyshev_distance
from rolling_bonxai.types import ChunkKey, FloatArray

__all__ = ["TransitionManager", "TransitionState"]

log = logging.getLogger(__name__)

_RATIO_MIN = 0.01
_RATIO_MAX = 1.0


class TransitionState(enum.IntEnum):
    """The five states of the original's transition manager, with its values."""

    UNINITIALIZED = 0
    STABLE_SOURCE = 1
    HYSTERESIS_SOURCE = 2
    HYSTERESIS_NEXT = 3
    STABLE_NEXT = 4


class TransitionManager:
    """Decides when the map's reference chunk moves.

    Args:
        hysteresis_ratio: fraction of ``chunk_size`` the robot must penetrate into a
            neighbouring chunk before the transition is confirmed; clamped to [0.01, 1.0].
        coordinate_system: the map's chunk coordinate system.

    Raises:
        ValueError: if ``hysteresis_ratio`` is not a finite number.
    """

    __slots__ = (
        "_cs",
        "_previous_chunk",
        "_previous_state",
        "_ratio",
        "_reference_chunk",
        "_state",
        "_zone_m",
    )

    def __init__(self, hysteresis_ratio: float, coordinate_system: ChunkCoordinateSystem) -> None:
        if isinstance(hysteresis_ratio, bool) or not math.isfinite(hysteresis_ratio):
            raise ValueError(f"hysteresis_ratio must be a finite number, got {hysteresis_ratio!r}")
        ratio = min(max(float(hysteresis_ratio), _RATIO_MIN), _RATIO_MAX)
        if ratio != hysteresis_ratio:
            log.warning("hysteresis_ratio %r clamped to %r", hysteresis_ratio, ratio)
        self._cs = coordinate_system
        self._ratio = ratio
        self._zone_m = coordinate_system.chunk_size * ratio
        self._state = TransitionState.UNINITIALIZED
        self._previous_state = TransitionState.UNINITIALIZED
        self._reference_chunk: ChunkKey = (0, 0, 0)
        self._previous_chunk: ChunkKey = (0, 0, 0)

    # -- read-only view -----------------------------------------------------------------------

    @property
    def state(self) -> TransitionState:
        """State after the latest ``update`` (UNINITIALIZED before the first)."""
        return self._state

    @property
    def previous_state(self) -> TransitionState:
        """State before the latest ``update`` (STABLE_NEXT after a confirmed transition)."""
        return self._previous_state

    @property
    def reference_chunk(self) -> ChunkKey:
        """The chunk the map's window is centred on ((0, 0, 0) before the first update)."""
        return self._reference_chunk

    @property
    def previous_chunk(self) -> ChunkKey:
        """The reference chunk before the latest move of the reference."""
        return self._previous_chunk

    @property
    def hysteresis_ratio(self) -> float:
        """The clamped ratio, in [0.01, 1.0]."""
        return self._ratio

    @property
    def hysteresis_zone_m(self) -> float:
        """``Z = hysteresis_ratio · chunk_size``, metres."""
        return self._zone_m

    @property
    def coordinate_system(self) -> ChunkCoordinateSystem:
        """The chunk coordinate system this manager works in."""
        return self._cs

    def __repr__(self) -> str:
        return (
            f"TransitionManager(state={self._state.name}, reference_chunk={self._reference_chunk},"
            f" hysteresis_zone_m={self._zone_m!r})"
        )

    # -- the state machine --------------------------------------------------------------------

    def update(self, position: ArrayLike) -> bool:
        """Feed the robot's position; say whether a load/evict cycle must run.

        Args:
            position: (3,) float robot position in metres, map frame.

        Returns:
            True on the first call, on a confirmed transition to a neighbouring chunk and on
            a jump of Chebyshev distance > 1; False otherwise.

        Raises:
            ValueError: if ``position`` is not a finite 3-vector inside the int32 voxel range.
        """
        p = np.asarray(position, dtype=np.float64)
        if p.shape != (3,):
            raise ValueError(f"position must have shape (3,), got {p.shape}")
        here = self._cs.chunk_key_from_point(p)

        if self._state is TransitionState.UNINITIALIZED:
            self._reference_chunk = self._previous_chunk = here
            self._previous_state = TransitionState.UNINITIALIZED
            self._state = self._same_chunk_state(p, here)
            log.debug("transition manager starts in %s (%s)", here, self._state.name)
            return True

        ref = self._reference_chunk
        if here == ref:
            self._previous_state = self._state
            self._state = self._same_chunk_state(p, here)
            return False

        if chebyshev_distance(here, ref) > 1:
            self._previous_chunk = ref
            self._reference_chunk = here
            self._previous_state = self._state
            self._state = self._same_chunk_state(p, here)
            log.debug("jump %s -> %s", ref, here)
            return True

        if self._penetration_m(p, ref, here) < self._zone_m:
            self._previous_state = self._state
            self._state = TransitionState.HYSTERESIS_NEXT
            return False

        self._previous_chunk = ref
        self._reference_chunk = here
        self._previous_state = TransitionState.STABLE_NEXT
        self._state = self._same_chunk_state(p, here)
        log.debug("transition %s -> %s confirmed", ref, here)
        return True

    def _same_chunk_state(self, p: FloatArray, chunk: ChunkKey) -> TransitionState:
        """STABLE_SOURCE if ``p`` is at least Z from every face of ``chunk``, else HYSTERESIS."""
        # ``chunk`` always owns ``p`` here (the caller derived it from ``p``), so the distance
        # is never the −1 "outside" marker that crashed the original (D4).
        d = self._cs.distance_to_boundary(p, chunk)
        if d >= self._zone_m:
            return TransitionState.STABLE_SOURCE
        return TransitionState.HYSTERESIS_SOURCE

    def _penetration_m(self, p: FloatArray, ref: ChunkKey, here: ChunkKey) -> float:
        """How far ``p`` lies past the faces of ``ref`` towards neighbour ``here``, metres.

        The minimum over the axes that change, each measured from the reference chunk's real
        metric face on that side (correct for odd ``n`` too).
        """
        lo, hi = self._cs.chunk_metric_bounds(ref)
        pen = math.inf
        for axis in range(3):
            delta = here[axis] - ref[axis]
            if delta == 0:
                continue
            face = hi[axis] if delta > 0 else lo[axis]
            pen = min(pen, abs(float(p[axis]) - float(face)))
        return pen
