"""The chunk filter against a pure-Python model: cells, dropped endpoints and dirty chunks.

A filtered update (the rolling map's) changes cells of active chunks only: an endpoint in
an inactive chunk is dropped (its ray is still cast), a ray skips the voxels of inactive
chunks. A chunk is dirty when the update changed one of its endpoint cells or a ray
passed one of its voxels that is no endpoint of the scan. Checked serially and on two
threads, with chunks on block edges and chunks that cut blocks, for active patterns with
holes, with every chunk active (rays never leave active space) and with the sensor's own
chunk inactive.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rolling_bonxai.grid import OccupancyMap, OccupancyOptions
from rolling_bonxai.grid import scan as scan_module
from rolling_bonxai.grid.scan import ChunkFilter
from tests.grid import oracle

OPTIONS = OccupancyOptions()
RESOLUTION = 0.1
MAX_RANGE = 5.0
CHUNKINGS = [(16, 8), (80, 40), (10, 5), (7, 3)]  # (voxels per chunk, offset)
LUT_LO = np.array([-12, -12, -12], np.int64)
LUT_SPAN = 25  # chunks per axis of the lookup table, from LUT_LO

Voxel = tuple[int, int, int]


def chunk_of(v: Voxel, n: int, offset: int) -> Voxel:
    return ((v[0] + offset) // n, (v[1] + offset) // n, (v[2] + offset) // n)


def active_pattern(kind: str, n: int, offset: int, origin: Voxel, seed: int) -> np.ndarray:
    """(LUT_SPAN,)*3 uint8 table: random holes, all active, or the sensor's chunk off."""
    if kind == "all":
        return np.ones((LUT_SPAN,) * 3, np.uint8)
    rng = np.random.default_rng(seed)
    active = (rng.random((LUT_SPAN,) * 3) < 0.75).astype(np.uint8)
    index = tuple(int(c - lo) for c, lo in zip(chunk_of(origin, n, offset), LUT_LO, strict=True))
    active[index] = 1 if kind == "holes" else 0
    return active


def active_chunks(active: np.ndarray) -> set[Voxel]:
    """The chunk keys a lookup table from ``LUT_LO`` marks active."""
    keys = np.argwhere(active) + LUT_LO
    return {(int(c[0]), int(c[1]), int(c[2])) for c in keys}


def filtered_oracle(
    cells: dict[Voxel, int],
    points: np.ndarray,
    origin: tuple[float, float, float],
    is_active: set[Voxel],
    n: int,
    offset: int,
) -> tuple[int, set[Voxel]]:
    """Apply one filtered scan to ``cells``; returns (dropped endpoints, dirty chunks)."""
    inv = 1.0 / RESOLUTION
    hits: list[Voxel] = []
    misses: list[Voxel] = []
    for p in points.tolist():
        d = [p[i] - origin[i] for i in range(3)]
        n2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        if n2 >= MAX_RANGE * MAX_RANGE:
            norm = math.sqrt(n2)
            misses.append(
                oracle.voxel([origin[i] + d[i] / norm * MAX_RANGE for i in range(3)], inv)
            )
        else:
            hits.append(oracle.voxel(p, inv))
    touched: set[Voxel] = set()
    dirty: set[Voxel] = set()
    dropped = 0
    for index, v in enumerate(hits + misses):
        if chunk_of(v, n, offset) not in is_active:
            dropped += 1
            continue
        if v in touched:
            continue
        touched.add(v)
        old = cells.get(v)
        value = 0 if old is None else old
        if index < len(hits):
            new = min(value + OPTIONS.hit_logodds, OPTIONS.clamp_max_logodds)
        else:
            new = max(value + OPTIONS.miss_logodds, OPTIONS.clamp_min_logodds)
        cells[v] = new
        if old is None or new != old:
            dirty.add(chunk_of(v, n, offset))
    o = oracle.voxel(origin, inv)
    for v in hits + misses:
        for r in oracle.ray(o, v):
            chunk = chunk_of(r, n, offset)
            if chunk not in is_active or r in touched:
                continue
            touched.add(r)
            dirty.add(chunk)
            value = cells.get(r, 0)
            cells[r] = max(value + OPTIONS.miss_logodds, OPTIONS.clamp_min_logodds)
    return dropped, dirty


def cloud(rng: np.random.Generator, origin: np.ndarray, count: int) -> np.ndarray:
    """Points around ``origin``, some beyond the range (misses), some repeated."""
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    points = origin + directions * rng.uniform(0.2, MAX_RANGE * 1.3, (count, 1))
    return np.concatenate([points, points[:40]])


@pytest.mark.parametrize("threads", ["serial", "two"])
@pytest.mark.parametrize("kind", ["holes", "all", "sensor-chunk-off"])
@pytest.mark.parametrize(("n", "offset"), CHUNKINGS)
def test_filtered_scans_match_the_model(
    monkeypatch: pytest.MonkeyPatch, threads: str, kind: str, n: int, offset: int
) -> None:
    monkeypatch.setattr(scan_module, "_PARALLEL_MIN_RAYS", 2**62 if threads == "serial" else 1)
    rng = np.random.default_rng(n * 31 + offset)
    m = OccupancyMap(RESOLUTION, OPTIONS)
    expected: dict[Voxel, int] = {}
    dirty_seen = 0
    for scan in range(3):  # the first scan creates blocks, the later ones reuse them
        origin = np.array([0.05, 0.05, 0.05]) + 0.7 * scan
        sensor = (float(origin[0]), float(origin[1]), float(origin[2]))
        sensor_voxel = oracle.voxel(sensor, 1.0 / RESOLUTION)
        active = active_pattern(kind, n, offset, sensor_voxel, seed=scan)
        is_active = active_chunks(active)
        points = cloud(rng, origin, 1500)
        chunk_filter = ChunkFilter(n, offset, LUT_LO, active)
        m.insert_point_cloud(points, origin, MAX_RANGE, chunk_filter=chunk_filter)
        dropped, dirty = filtered_oracle(expected, points, sensor, is_active, n, offset)
        assert m.last_result is not None
        assert m.last_result.dropped_points == dropped
        assert set(chunk_filter.dirty_chunks()) == dirty
        voxels, values = m.cells()
        got = {
            (int(v[0]), int(v[1]), int(v[2])): int(x) for v, x in zip(voxels, values, strict=True)
        }
        assert got == expected
        dirty_seen += len(dirty)
    assert dirty_seen > 0
    if kind == "holes":
        assert dropped > 0


@pytest.mark.parametrize("threads", ["serial", "two"])
def test_rays_through_endpoint_blocks_and_endpoint_voxels(
    monkeypatch: pytest.MonkeyPatch, threads: str
) -> None:
    """The two cases the marking pass leaves to ``mark_ray_chunks``, with clamped endpoints.

    Chunks of 16 voxels (offset 8), sensor in voxel 0. Chunk (1, 0, 0)'s only voxel on any
    ray is the endpoint (8, 7, 0), which the ray to (17, 15, 0) crosses: not dirty. Chunk
    (-1, 0, 0)'s ray voxels (-9 .. -11, 0, 0) share a block with their endpoint (-12, 0, 0):
    dirty. Once every endpoint is clamped, nothing but the rays makes a chunk dirty. On two
    threads the ray to (17, 15, 0) is the second thread's.
    """
    monkeypatch.setattr(scan_module, "_PARALLEL_MIN_RAYS", 2**62 if threads == "serial" else 1)
    voxels = np.array([[8, 7, 0], [17, 15, 0], [-12, 0, 0]])
    points = (voxels + 0.5) * RESOLUTION
    origin = (0.05, 0.05, 0.05)
    active = np.ones((LUT_SPAN,) * 3, np.uint8)
    is_active = active_chunks(active)
    m = OccupancyMap(RESOLUTION, OPTIONS)
    expected: dict[Voxel, int] = {}
    clamp_scans = -(-OPTIONS.clamp_max_logodds // OPTIONS.hit_logodds) + 1
    for _ in range(clamp_scans + 1):
        chunk_filter = ChunkFilter(16, 8, LUT_LO, active)
        m.insert_point_cloud(points, origin, MAX_RANGE, chunk_filter=chunk_filter)
        _, dirty = filtered_oracle(expected, points, origin, is_active, 16, 8)
        assert set(chunk_filter.dirty_chunks()) == dirty
    assert (1, 0, 0) not in dirty
    assert (-1, 0, 0) in dirty
    assert expected[(8, 7, 0)] == OPTIONS.clamp_max_logodds
