import pytest

from rolling_bonxai.grid import OccupancyOptions, logodds, probability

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
