"""The compiled endpoint computation gives the numpy steps' voxels, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rolling_bonxai.grid import _kernels as k
from rolling_bonxai.grid.scan import scan_endpoints


def reference(
    cloud: np.ndarray, sensor: np.ndarray, max_range: float, inv_resolution: float
) -> tuple[np.ndarray, int, int]:
    """The numpy steps ``scan_endpoints`` took before the kernel (the oracle)."""
    finite = np.isfinite(cloud).all(axis=1)
    nonfinite = int(cloud.shape[0] - np.count_nonzero(finite))
    cloud = cloud[finite]
    delta = cloud - sensor
    squared = delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1] + delta[:, 2] * delta[:, 2]
    is_miss = squared >= max_range * max_range
    hits = cloud[~is_miss]
    misses = sensor + (delta[is_miss] / np.sqrt(squared[is_miss])[:, None]) * max_range
    scaled = np.floor(np.concatenate([hits, misses]) * inv_resolution)
    return scaled.astype(np.int32), int(hits.shape[0]), nonfinite


def cloud_of(rng: np.random.Generator, n: int, sensor: np.ndarray, max_range: float) -> np.ndarray:
    """Points near and far, some exactly at the range, some with NaN or infinite coordinates."""
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    distances = rng.uniform(0.0, 2.0 * max_range, (n, 1))
    distances[rng.random(n) < 0.05] = max_range  # on the range: a miss
    cloud: np.ndarray = sensor + directions * distances
    bad = rng.random(n) < 0.05
    cloud[bad, rng.integers(0, 3, int(bad.sum()))] = rng.choice([np.nan, np.inf, -np.inf])
    return cloud


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(0, 3000),
    resolution=st.sampled_from([0.02, 0.05, 0.1, 0.37, 1.0]),
    max_range=st.floats(0.5, 60.0),
)
def test_the_kernel_gives_the_numpy_steps_voxels(
    seed: int, n: int, resolution: float, max_range: float
) -> None:
    rng = np.random.default_rng(seed)
    sensor = rng.uniform(-500.0, 500.0, 3)
    cloud = cloud_of(rng, n, sensor, max_range)
    for compiled in (True, False):
        kernel = k.scan_endpoint_voxels if compiled else k.scan_endpoint_voxels.py_func
        got, hits, nonfinite, fits = kernel(cloud, sensor, max_range, 1.0 / resolution)
        want, want_hits, want_nonfinite = reference(cloud, sensor, max_range, 1.0 / resolution)
        assert fits and (hits, nonfinite) == (want_hits, want_nonfinite)
        assert np.array_equal(got, want), compiled


def test_scan_endpoints_keeps_its_fields_and_refuses_indices_past_int32() -> None:
    cloud = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [100.0, 0.0, 0.0]])
    scan = scan_endpoints(cloud, (0.0, 0.0, 0.0), 10.0, 10.0)
    assert (scan.n_hits, scan.n_misses, scan.n_nonfinite) == (1, 1, 1)
    assert scan.endpoints.tolist() == [[10, 20, 30], [100, 0, 0]]  # the miss is cut to 10 m
    assert scan.endpoints.dtype == np.int32 and scan.origin.tolist() == [0, 0, 0]
    far = np.array([[2.0e8, 0.0, 0.0]])
    with pytest.raises(ValueError, match="outside the int32 voxel range"):
        scan_endpoints(far, (2.0e8 - 1.0, 0.0, 0.0), 10.0, 100.0)
