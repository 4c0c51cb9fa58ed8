import ctypes
import ctypes.util
import math

import numpy as np
import pytest

from rolling_bonxai.grid import OccupancyOptions, logodds, probability
from rolling_bonxai.grid.logodds import libm_in_use

# C §2.1 reference values, measured on the C++ original.
REFERENCE = {
    0.4: -405465,
    0.7: 847297,
    0.12: -1992430,
    0.97: 3476099,
    0.5: 0,
    0.3: -847297,
    0.8: 1386294,
    0.1: -2197224,
    0.9: 2197224,
    0.99: 4595120,
    0.01: -4595119,
    0.6: 405465,
    0.2: -1386294,
}


@pytest.mark.parametrize(("p", "expected"), sorted(REFERENCE.items()))
def test_logodds_matches_the_original(p: float, expected: int) -> None:
    assert logodds(p) == expected


def test_probability_matches_the_original() -> None:
    assert probability(0) == 0.5
    assert probability(28) == pytest.approx(0.500007, abs=1e-6)
    assert probability(logodds(0.7)) == pytest.approx(0.7, abs=1e-6)


@pytest.mark.parametrize("p", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_logodds_rejects_probabilities_outside_the_open_interval(p: float) -> None:
    with pytest.raises(ValueError, match="strictly between 0 and 1"):
        logodds(p)


def test_options_convert_once_to_the_original_defaults() -> None:
    options = OccupancyOptions()
    assert options.hit_logodds == 847297
    assert options.miss_logodds == -405465
    assert options.clamp_min_logodds == -1992430
    assert options.clamp_max_logodds == 3476099
    assert options.threshold_logodds == 0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"hit": 0.4}, "hit must be > 0.5"),
        ({"miss": 0.6}, "miss must be < 0.5"),
        ({"clamp_min": 0.6}, "clamp_min < threshold < clamp_max"),
        ({"hit": 1.0}, r"hit must be in \(0, 1\)"),
    ],
)
def test_options_reject_nonsense(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        OccupancyOptions(**kwargs)


# --- bit-exact with glibc (issue 7 item 7) -----------------------------------------------------

_LIBM = ctypes.CDLL(ctypes.util.find_library("m"))
_C_LOGF = _LIBM.logf
_C_LOGF.restype = ctypes.c_float
_C_LOGF.argtypes = [ctypes.c_float]
_C_EXPF = _LIBM.expf
_C_EXPF.restype = ctypes.c_float
_C_EXPF.argtypes = [ctypes.c_float]


def _c_logodds(p: float) -> int:
    """The C++ ``logods`` written out with the C library's ``logf`` called directly."""
    p32 = np.float32(p)
    ratio = np.float32(p32 / (np.float32(1.0) - p32))
    return int(1e6 * float(_C_LOGF(float(ratio))))


def _c_probability(l: int) -> float:  # noqa: E741
    x = np.float32(np.float32(l) * np.float32(1e-6))
    e = np.float32(_C_EXPF(float(x)))
    return float(np.float32(1.0) - np.float32(1.0) / (np.float32(1.0) + e))


def _random_probabilities() -> list[float]:
    rng = np.random.default_rng(20260707)
    return [float(p) for p in rng.uniform(1e-6, 1.0 - 1e-6, 10_000)]


def test_the_c_library_is_in_use_here() -> None:
    assert libm_in_use()


@pytest.mark.parametrize("p", sorted(REFERENCE))
def test_logodds_equal_logf_for_the_reference_probabilities(p: float) -> None:
    assert logodds(p) == _c_logodds(p) == REFERENCE[p]


def test_logodds_equal_logf_for_10k_random_probabilities() -> None:
    probabilities = _random_probabilities()
    mismatches = [p for p in probabilities if logodds(p) != _c_logodds(p)]
    assert mismatches == []


def test_the_random_sample_holds_probabilities_where_a_python_log_differs() -> None:
    """The sample is a real test: rounding ``math.log`` to float32 gets some of them wrong."""

    def python_logodds(p: float) -> int:
        p32 = np.float32(p)
        ratio = np.float32(p32 / (np.float32(1.0) - p32))
        return int(1e6 * float(np.float32(math.log(float(ratio)))))

    differing = [p for p in _random_probabilities() if python_logodds(p) != _c_logodds(p)]
    assert differing
    assert all(logodds(p) == _c_logodds(p) for p in differing)


def test_probability_equals_expf() -> None:
    rng = np.random.default_rng(7)
    values = [int(v) for v in rng.integers(-5_000_000, 5_000_000, 10_000)]
    values += [0, 28, -405465, 847297, 3476099, 2**31 - 1, -(2**31)]
    assert [probability(v) for v in values] == [_c_probability(v) for v in values]
