"""Small state machines of the live view: its time budget and the sensor path it draws.

Pure bookkeeping (no clocks read, no Foxglove): the view passes times and positions in.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["Bucket", "SensorPath"]


class SensorPath:
    """The sensor's path for the viewer, bounded in size.

    Points lie at least ``spacing_m`` apart; past ``2 * max_points`` every other point is
    dropped, so the whole drive stays drawn at a coarser spacing.
    """

    def __init__(self, max_points: int, spacing_m: float) -> None:
        self._max = max(2, max_points)
        self._spacing_sq = spacing_m * spacing_m
        self._points: list[tuple[float, float, float]] = []
        self.changed = False

    @property
    def size(self) -> int:
        return len(self._points)

    def add(self, x: float, y: float, z: float) -> None:
        if self._points:
            px, py, pz = self._points[-1]
            if (x - px) ** 2 + (y - py) ** 2 + (z - pz) ** 2 < self._spacing_sq:
                return
        self._points.append((x, y, z))
        if len(self._points) > 2 * self._max:
            last = self._points[-1]
            self._points = self._points[::2]
            if self._points[-1] != last:
                self._points.append(last)
        self.changed = True

    def positions(self) -> NDArray[np.float64]:
        """(K, 3) float64 positions, map frame, metres."""
        return np.asarray(self._points, dtype=np.float64).reshape(-1, 3)


class Bucket:
    """Time budget of the view: ``share`` s earned per second of mapping, spent publishing.

    Holds at most enough for two clouds (or 0.1 s), so a long run does not buy a burst.
    """

    def __init__(self, share: float | None) -> None:
        self.share = share
        self.tokens_s = 0.0
        self.cloud_cost_s = 0.0
        self._at_s: float | None = None

    def earn(self, mapping_s: float) -> None:
        """Earn from the mapping time since the last call (``mapping_s``: running total)."""
        if self.share is not None and self._at_s is not None:
            cap = max(2.0 * self.cloud_cost_s, 0.1)
            earned = self.share * max(mapping_s - self._at_s, 0.0)
            self.tokens_s = min(self.tokens_s + earned, cap)
        self._at_s = mapping_s

    def spend(self, seconds: float) -> None:
        self.tokens_s -= seconds

    def affords_cloud(self) -> bool:
        return self.share is None or self.tokens_s >= self.cloud_cost_s
