"""Fixed-point log-odds (scale 1e6) computed exactly as the original does (SPEC A2, C §2.1).

The original computes in single precision: ``r = p / (1 - p)`` in float32, ``l = logf(r)``
in float32, then truncates ``1e6 * l`` toward zero; ``prob(l)`` is
``1 - 1 / (1 + expf(l * 1e-6f))`` in float32. glibc's ``logf`` and ``expf`` are not
correctly rounded, so no Python formula matches them for every input: we call the C
library's own ``logf``/``expf`` through :mod:`ctypes`. Where no C math library can be found
(not glibc/musl/macOS), a pure fallback (``math.log`` rounded to float32) is used and logged;
it matches glibc for all but a few probabilities in ten thousand.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LOGODDS_SCALE", "OccupancyOptions", "libm_in_use", "logodds", "probability"]

log = logging.getLogger(__name__)

LOGODDS_SCALE = 1_000_000

_Float32Fn = Callable[[float], float]


def _load_libm() -> tuple[_Float32Fn, _Float32Fn] | None:
    """``(logf, expf)`` of the C math library, or ``None`` if it cannot be loaded."""
    name = ctypes.util.find_library("m")
    try:
        libm = ctypes.CDLL(name) if name is not None else ctypes.CDLL(None)
        logf, expf = libm.logf, libm.expf
    except (OSError, AttributeError) as err:
        log.info("C math library not available (%s): using the pure-Python logf/expf", err)
        return None
    for fn in (logf, expf):
        fn.restype = ctypes.c_float
        fn.argtypes = [ctypes.c_float]
    return logf, expf


def _pure_logf(x: float) -> float:
    return float(np.float32(math.log(x)))


def _pure_expf(x: float) -> float:
    return float(np.float32(math.exp(x))) if x < 88.0 else math.inf


_LIBM = _load_libm()
_logf: _Float32Fn = _LIBM[0] if _LIBM is not None else _pure_logf
_expf: _Float32Fn = _LIBM[1] if _LIBM is not None else _pure_expf


def libm_in_use() -> bool:
    """Whether log-odds go through the C library's ``logf``/``expf`` (bit-exact with C++)."""
    return _LIBM is not None


def logodds(p: float) -> int:
    """Fixed-point log-odds of probability ``p`` in (0, 1), bit-exact with the C++ original.

    Args:
        p: Probability, strictly inside (0, 1); rounded to float32 first, as C++ does.

    Returns:
        ``int(1e6 * logf(p / (1 - p)))`` computed in float32, truncated toward zero.

    Raises:
        ValueError: If ``p`` is not strictly between 0 and 1.
    """
    if not (0.0 < p < 1.0):
        raise ValueError(f"probability must be strictly between 0 and 1, got {p!r}")
    p32 = np.float32(p)
    ratio = np.float32(p32 / (np.float32(1.0) - p32))
    value = _logf(float(ratio))
    return int(LOGODDS_SCALE * value)


def probability(l: int) -> float:  # noqa: E741 - the spec's name for a log-odds value
    """Probability of fixed-point log-odds ``l`` (float32 arithmetic and ``expf``, as C++)."""
    x = np.float32(np.float32(l) * np.float32(1e-6))
    e = np.float32(_expf(float(x)))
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
