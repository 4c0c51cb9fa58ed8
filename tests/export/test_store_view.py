"""StoreView: answers equal an in-memory OccupancyMap's, bounded cache, never writes."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.errors import ChunkFormatError, StorageError
from rolling_bonxai.export import StoreView
from rolling_bonxai.grid.occupancy import OccupancyMap
from tests.export.helpers import (
    mapped_room,
    random_cells,
    snapshot,
    sorted_rows,
    write_manifest,
    write_store,
)

RES = 0.1
CHUNK = 1.6


@pytest.fixture(scope="module")
def room() -> OccupancyMap:
    return mapped_room(RES)


def _store_of(m: OccupancyMap, root: Path, manifest: bool = True) -> None:
    voxels, logodds = m.cells()
    write_store(root, voxels, logodds, resolution=RES, chunk_size=CHUNK, manifest=manifest)


def _probe_points(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-4.0, 4.0, (5000, 3))


def test_queries_equal_the_in_memory_map(tmp_path: Path, room: OccupancyMap) -> None:
    _store_of(room, tmp_path)
    view = StoreView(tmp_path, cache_chunks=8)
    assert (view.resolution, view.chunk_size) == (RES, CHUNK)
    occupied_vox = room.occupied_voxels()
    pts = np.concatenate([_probe_points(0), room.point_from_voxel(occupied_vox[:500])])
    np.testing.assert_array_equal(view.is_occupied(pts), room.is_occupied(pts))
    np.testing.assert_array_equal(view.is_free(pts), room.is_free(pts))
    np.testing.assert_array_equal(view.is_unknown(pts), room.is_unknown(pts))
    assert view.is_occupied(pts).any() and view.is_free(pts).any() and view.is_unknown(pts).any()
    vox = room.voxel_from_point(pts)
    np.testing.assert_array_equal(view.logodds_at(vox), room.logodds_at(vox))
    np.testing.assert_array_equal(
        sorted_rows(view.occupied_voxels()), sorted_rows(occupied_vox.astype(np.int32))
    )
    box = (-1.0, -2.0, -0.3, 1.5, 0.5, 0.4)
    centres = room.point_from_voxel(occupied_vox)
    inside = np.all((centres >= box[:3]) & (centres <= box[3:]), axis=1)
    got = view.occupied_voxels(bbox_m=box)
    assert got.shape[0] == int(np.count_nonzero(inside)) > 0
    np.testing.assert_array_equal(sorted_rows(got), sorted_rows(occupied_vox[inside]))
    assert len(view.chunk_keys()) == sum(1 for p in tmp_path.glob("*_*_*") if p.is_dir())


def test_cache_never_exceeds_its_bound(tmp_path: Path, room: OccupancyMap) -> None:
    _store_of(room, tmp_path)
    view = StoreView(tmp_path, cache_chunks=2)
    n_chunks = len(view.chunk_keys())
    assert n_chunks > 6
    for seed in range(4):
        view.is_occupied(_probe_points(seed))
        info = view.cache_info()
        assert info.cached <= 2 and info.peak <= 2
    view.occupied_voxels()
    info = view.cache_info()
    assert info.peak == 2 and info.limit == 2
    assert info.misses > n_chunks, "a 2-chunk cache must re-read chunks"
    # a second pass over two chunks only is served from the cache
    two = view.chunk_keys()[:2]
    pts = np.array([view.coordinate_system.chunk_center(k) for k in two])
    view.is_occupied(pts)
    hits = view.cache_info().hits
    view.is_occupied(pts)
    assert view.cache_info().hits == hits + 2
    with pytest.raises(ValueError, match="cache_chunks"):
        StoreView(tmp_path, cache_chunks=0)


def test_queries_from_several_threads(tmp_path: Path, room: OccupancyMap) -> None:
    _store_of(room, tmp_path)
    view = StoreView(tmp_path, cache_chunks=3)
    probes = [_probe_points(seed) for seed in range(8)]
    results: dict[int, np.ndarray] = {}

    def worker(i: int) -> None:
        for _ in range(3):
            results[i] = view.is_occupied(probes[i])

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, pts in enumerate(probes):
        np.testing.assert_array_equal(results[i], room.is_occupied(pts))
    assert view.cache_info().peak <= 3


def test_read_only_and_corrupt_chunk_reported(tmp_path: Path, room: OccupancyMap) -> None:
    _store_of(room, tmp_path)
    key = StoreView(tmp_path).chunk_keys()[0]
    name = f"{key[0]}_{key[1]}_{key[2]}"
    chunk = tmp_path / name / f"{name}.chunk"
    data = bytearray(chunk.read_bytes())
    data[-2] ^= 0x10
    chunk.write_bytes(bytes(data))
    before = snapshot(tmp_path)

    view = StoreView(tmp_path, cache_chunks=4)
    centre = view.coordinate_system.chunk_center(key)
    lo, hi = view.coordinate_system.chunk_metric_bounds(key)
    pts = np.random.default_rng(3).uniform(lo, hi, (200, 3))
    assert view.is_unknown(pts).all(), "a corrupt chunk reads as unknown"
    view.occupied_voxels()
    view.is_occupied(_probe_points(1))
    assert [b.key for b in view.bad_chunks] == [key]
    assert "checksum mismatch" in view.bad_chunks[0].reason
    assert snapshot(tmp_path) == before, "no stamp touched, no quarantine, no lock file"
    strict = StoreView(tmp_path, strict=True)
    with pytest.raises(ChunkFormatError, match="checksum mismatch"):
        strict.is_occupied(centre[None, :])
    assert snapshot(tmp_path) == before


def test_geometry_from_manifest_inference_or_argument(tmp_path: Path) -> None:
    vox, lo = random_cells(20000, 30, seed=4)  # dense: every chunk face is touched
    root = tmp_path / "s"
    write_store(root, vox, lo, resolution=RES, chunk_size=CHUNK)
    inferred = StoreView(root)
    assert inferred.chunk_size == pytest.approx(CHUNK)
    write_manifest(root, RES, CHUNK)
    assert StoreView(root).chunk_size == CHUNK
    (root / "rolling_bonxai_store.yaml").write_text("{{{ not yaml", encoding="ascii")
    assert StoreView(root, chunk_size=CHUNK).chunk_size == CHUNK  # bad manifest ignored

    sparse = tmp_path / "sparse"
    write_store(
        sparse,
        np.array([[0, 0, 0]], np.int32),
        np.array([5], np.int32),
        resolution=RES,
        chunk_size=CHUNK,
    )
    with pytest.raises(StorageError, match="pass chunk_size="):
        StoreView(sparse)
    with pytest.raises(StorageError, match="not a folder"):
        StoreView(tmp_path / "missing", chunk_size=CHUNK)
