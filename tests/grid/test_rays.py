import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rolling_bonxai.grid import _kernels, ray_voxels
from tests.grid.oracle import ray

# C §2.6 reference rays, measured on the C++ original.
REFERENCE = [
    ((0, 0, 0), (5, 0, 0), [(0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 0), (4, 0, 0)]),
    ((0, 0, 0), (1, 0, 0), [(0, 0, 0)]),
    ((0, 0, 0), (2, 0, 0), [(0, 0, 0), (1, 0, 0)]),
    ((0, 0, 0), (5, 5, 5), [(0, 0, 0), (1, 1, 1), (2, 2, 2), (3, 3, 3), (4, 4, 4)]),
    ((0, 0, 0), (5, 2, 0), [(0, 0, 0), (1, 0, 0), (2, 1, 0), (3, 1, 0), (4, 2, 0)]),
    ((0, 0, 0), (-3, 1, 0), [(0, 0, 0), (-1, 0, 0), (-2, 1, 0)]),
    ((2, 2, 2), (0, 0, 0), [(2, 2, 2), (1, 1, 1)]),
    (
        (0, 0, 0),
        (3, 7, -2),
        [(0, 0, 0), (0, 1, 0), (1, 2, -1), (1, 3, -1), (2, 4, -1), (2, 5, -1), (3, 6, -2)],
    ),
    ((4, 4, 4), (4, 4, 4), []),
]


@pytest.mark.parametrize(("a", "b", "expected"), REFERENCE)
def test_reference_rays(
    a: tuple[int, int, int], b: tuple[int, int, int], expected: list[tuple[int, int, int]]
) -> None:
    got = ray_voxels(a, b)
    assert got.dtype == np.int32
    assert [tuple(int(c) for c in v) for v in got] == expected
    assert ray(a, b) == expected


coords = st.tuples(*[st.integers(-(2**30), 2**30)] * 3)
small = st.tuples(*[st.integers(-40, 40)] * 3)


@given(a=coords, d=small)
def test_walk_matches_the_oracle_anywhere_in_int32(
    a: tuple[int, int, int], d: tuple[int, int, int]
) -> None:
    b = (a[0] + d[0], a[1] + d[1], a[2] + d[2])
    got = [tuple(int(c) for c in v) for v in ray_voxels(a, b)]
    assert got == ray(a, b)
    assert len(got) == max(abs(c) for c in d)
    if got:
        assert got[0] == a
        assert b not in got


def test_kernel_python_function_agrees_with_the_compiled_one() -> None:
    a = np.array([0, 0, 0], dtype=np.int64)
    b = np.array([9, -4, 2], dtype=np.int64)
    compiled = np.zeros((9, 3), dtype=np.int32)
    interpreted = np.zeros((9, 3), dtype=np.int32)
    _kernels.ray_walk(a, b, compiled)
    _kernels.ray_walk.py_func(a, b, interpreted)
    np.testing.assert_array_equal(compiled, interpreted)
