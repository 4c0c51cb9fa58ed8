"""Fixed-point log-odds (scale 1e6) computed exactly as the original does (SPEC A2, C §2.1).

The original computes in single precision: ``r = p / (1 - p)`` in float32, ``l = logf(r)``
in float32, then truncates ``1e6 * l`` toward zero. ``math.log`` on the float32 value,
rounded back to float32, reproduces glibc's ``logf`` (numpy's float32 ``log`` does not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LOGODDS_SCALE", "OccupancyOptions", "logodds", "probability"]

LOGODDS_SCALE = 1_000_000


def logodds(p: float) -> int:
    """Fixed-point log-odds of probability ``p`` in (0, 1), bit-exact with the C++ original."""
    if not (0.0 < p < 1.0):
        raise ValueError(f"probability must be strictly between 0 and 1, got {p!r}")
    p32 = np.float32(p)
    ratio = np.float32(p32 / (np.float32(1.0) - p32))
    value = np.float32(math.log(float(ratio)))
    return int(LOGODDS_SCALE * float(value))


def probability(l: int) -> float:  # noqa: E741 - the spec's name for a log-odds value
    """Probability of fixed-point log-odds ``l`` (float32 arithmetic, as the original)."""
    x = np.float32(np.float32(l) * np.float32(1e-6))
    e = np.float32(math.exp(float(x))) if x < 88.0 else np.float32(np.inf)
    return float(np.float32(1.0) - np.float32(1.0) / (np.float32(1.0) + e))


@dataclass(frozen=True, slots=True)
class OccupancyOptions:
    """Sensor model given as probabilities; converted to fixed-point log-odds once.

    Attributes:
        hit: probability that a cell containing an endpoint is occupied (> 0.5).
        miss: probability for cells a ray passes through (< 0.5).
        clamp_min: lower clamp of a cell's probability.
        clamp_max: upper clamp of a cell's probability.
        threshold: a cell is occupied above, free below, unknown at exactly this value.
    """

    hit: float = 0.7
    miss: float = 0.4
    clamp_min: float = 0.12
    clamp_max: float = 0.97
    threshold: float = 0.5
    hit_logodds: int = field(init=False, repr=False)
    miss_logodds: int = field(init=False, repr=False)
    clamp_min_logodds: int = field(init=False, repr=False)
    clamp_max_logodds: int = field(init=False, repr=False)
    threshold_logodds: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("hit", "miss", "clamp_min", "clamp_max", "threshold"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 < value < 1.0):
                raise ValueError(f"OccupancyOptions.{name} must be in (0, 1), got {value!r}")
        if self.hit <= 0.5:
            raise ValueError(f"OccupancyOptions.hit must be > 0.5, got {self.hit}")
        if self.miss >= 0.5:
            raise ValueError(f"OccupancyOptions.miss must be < 0.5, got {self.miss}")
        if not self.clamp_min < self.threshold < self.clamp_max:
            raise ValueError(
                "OccupancyOptions needs clamp_min < threshold < clamp_max, got "
                f"{self.clamp_min}, {self.threshold}, {self.clamp_max}"
            )
        object.__setattr__(self, "hit_logodds", logodds(self.hit))
        object.__setattr__(self, "miss_logodds", logodds(self.miss))
        object.__setattr__(self, "clamp_min_logodds", logodds(self.clamp_min))
        object.__setattr__(self, "clamp_max_logodds", logodds(self.clamp_max))
        object.__setattr__(self, "threshold_logodds", logodds(self.threshold))
