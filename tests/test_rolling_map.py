from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rolling_bonxai.chunks import TransitionState, policies
from rolling_bonxai.errors import ConfigError
from rolling_bonxai.grid import OccupancyMap
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.rolling_map import RollingOccupancyMap, occupancy_options
from rolling_bonxai.storage.filesystem import FileChunkStore
from tests.conftest import ring_scan, rolling_params

Cells = dict[tuple[int, int, int], int]


def as_dict(voxels: np.ndarray, values: np.ndarray) -> Cells:
    return {(int(v[0]), int(v[1]), int(v[2])): int(x) for v, x in zip(voxels, values, strict=True)}


def map_ring(rm: RollingOccupancyMap, x: float, seed: int = 0) -> None:
    origin = np.array([x, 0.05, 0.05])
    rm.insert_point_cloud(ring_scan(origin, 1.2, seed=seed), origin)


def move(rm: RollingOccupancyMap, x: float) -> None:
    """Move the window with an empty cloud (no cell changes)."""
    rm.insert_point_cloud(np.zeros((0, 3)), (x, 0.05, 0.05))


def test_first_cloud_is_not_dropped(store_root: Path) -> None:
    # D7: the original dropped the first two clouds; chunks not on disk are created at once.
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        stats = rm.insert_point_cloud(ring_scan(np.zeros(3), 1.0), (0.0, 0.0, 0.0))
        assert stats.dropped_points == 0
        assert stats.transition
        assert stats.chunks_created == 27
        assert len(rm.active_chunks()) == 27
        assert rm.occupied_voxels().shape[0] > 100
        assert rm.transition_state in (
            TransitionState.STABLE_SOURCE,
            TransitionState.HYSTERESIS_SOURCE,
        )


def test_drive_away_and_back_finds_chunks_bit_identical(store_root: Path) -> None:
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        for i in range(5):
            map_ring(rm, 0.0, seed=i)
        before = {key: as_dict(*rm.chunk_cells(key)) for key in rm.active_chunks()}
        assert sum(len(c) for c in before.values()) > 1000
        for x in np.arange(0.0, 12.0, 0.5):
            move(rm, float(x))
        assert not set(before) & set(rm.active_chunks())
        for x in np.arange(12.0, -0.5, -0.5):
            move(rm, float(x))
        assert rm.wait_for_loads(timeout_s=30)
        assert set(before) <= set(rm.active_chunks())
        for key, cells in before.items():
            assert as_dict(*rm.chunk_cells(key)) == cells, key
        assert rm.stats().chunks_loaded >= len([c for c in before.values() if c])


def test_jump_away_and_back_100_times_never_reloads_empty(store_root: Path) -> None:
    # D2: a chunk evicted and re-requested before its save finished came back empty.
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        map_ring(rm, 0.0)
        reference = as_dict(*rm.cells())
        for i in range(100):
            move(rm, 40.0 + (i % 3))  # a jump: far away, several chunks
            while rm.stats().evicting_chunks:  # hand every chunk to the saver...
                move(rm, 40.0 + (i % 3))
            move(rm, 0.0)  # ...and straight back, while saves may still be in flight
            rm.wait_for_loads(timeout_s=30)
            assert as_dict(*rm.cells()) == reference, f"round trip {i}"
        assert rm.dropped_points == 0
        io = rm.stats().io
        assert io is not None and io.saves_requested > 0
        assert io.loads_from_memory + io.loads_completed > 0


def test_close_saves_every_dirty_chunk(store_root: Path) -> None:
    rm = RollingOccupancyMap(rolling_params(store_root))
    map_ring(rm, 0.0)
    dirty = rm.dirty_chunks()
    cells = {key: as_dict(*rm.chunk_cells(key)) for key in dirty}
    rm.close()
    rm.close()  # idempotent
    store = FileChunkStore(store_root, read_only=True)
    assert set(store.keys()) == set(dirty)
    for key in dirty:
        decoded = decode_cells(store.read(key, 0))
        assert as_dict(decoded.voxels, decoded.logodds) == cells[key]
    with pytest.raises(RuntimeError, match="closed"):
        map_ring(rm, 0.0)


def test_reopen_continues_the_saved_map(store_root: Path) -> None:
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        map_ring(rm, 0.0)
        first = as_dict(*rm.cells())
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        move(rm, 0.0)
        rm.wait_for_loads(timeout_s=30)
        assert as_dict(*rm.cells()) == first
        stats = rm.stats()
        assert stats.chunks_loaded == len(FileChunkStore(store_root, read_only=True).keys())


def test_rays_update_loaded_chunks_even_when_the_endpoint_chunk_is_not_loaded() -> None:
    # A11 / D7: the original dropped the whole ray of a point whose endpoint chunk was absent.
    with RollingOccupancyMap(rolling_params(None, radius=0)) as rm:
        stats = rm.insert_point_cloud([[3.05, 0.05, 0.05]], (0.05, 0.05, 0.05))
        assert stats.dropped_points == 1 and rm.dropped_points == 1
        free = rm.free_voxels()
        # Chunk 0 owns voxels [-8, 8): the ray carved x = 0..7 inside it and nothing outside.
        assert sorted(int(v[0]) for v in free) == list(range(8))
        assert rm.occupied_voxels().shape[0] == 0
        assert rm.is_unknown([[3.05, 0.05, 0.05]]).tolist() == [True]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seeds=st.lists(st.integers(0, 10_000), min_size=1, max_size=3),
    radius=st.integers(0, 1),
    sensor=st.tuples(*[st.floats(-1.5, 1.5)] * 3),
    chunk_size=st.sampled_from([0.8, 1.6]),  # chunk edges inside blocks / on block edges
)
def test_rolling_update_equals_the_single_map_restricted_to_active_chunks(
    seeds: list[int], radius: int, sensor: tuple[float, float, float], chunk_size: float
) -> None:
    # Hits win across chunk borders and every voxel lives in one chunk (A4, A6, D5, D8).
    params = rolling_params(None, radius=radius, chunk_size=chunk_size)
    single = OccupancyMap(params.occupancy.resolution, occupancy_options(params))
    with RollingOccupancyMap(params) as rm:
        origin = np.array(sensor)
        for seed in seeds:
            points = ring_scan(origin, 1.0 + seed % 3 * 0.5, n=120, seed=seed)
            rm.insert_point_cloud(points, origin)
            single.insert_point_cloud(points, origin, params.sensor_model.max_range)
        active = set(rm.active_chunks())
        voxels, values = single.cells()
        chunks = rm.coordinate_system.chunk_from_voxel(voxels)
        inside = np.array([tuple(int(c) for c in ch) in active for ch in chunks], dtype=bool)
        assert as_dict(*rm.cells()) == as_dict(voxels[inside], values[inside])
        occupied = rm.occupied_voxels()
        assert len({tuple(v) for v in occupied.tolist()}) == occupied.shape[0]  # no duplicates


def test_sliding_window_without_io_forgets() -> None:
    # A12 / D12: enable_io false is a forgetful sliding window, and says so.
    with RollingOccupancyMap(rolling_params(None)) as rm:
        map_ring(rm, 0.0)
        assert rm.is_occupied([[1.2, 0.05, 0.05]]).any() or rm.occupied_voxels().shape[0] > 0
        for x in np.arange(0.0, 10.0, 0.5):
            move(rm, float(x))
        for x in np.arange(10.0, -0.5, -0.5):
            move(rm, float(x))
        assert rm.occupied_voxels().shape[0] == 0
        assert rm.store is None


def test_a_folder_without_io_is_warned_of_once_the_map_is_made(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A folder set with ``enable_io`` left false (its default) would keep nothing: an
    ordinary mistake that loses the whole map, so the map says so when it is made. A
    sliding window chosen on purpose (no folder) and a map with I/O say nothing."""
    folder = tmp_path / "my_map"
    forgetful = rolling_params(
        None, overrides={"rolling.storage.full_save_folder_path": str(folder)}
    )
    cases = [(forgetful, True), (rolling_params(None), False), (rolling_params(folder), False)]
    for params, warned in cases:
        caplog.clear()
        with caplog.at_level("WARNING", logger="rolling_bonxai.rolling_map"):
            RollingOccupancyMap(params).close()
        said = f"nothing will be saved to {folder}" in caplog.text
        assert said == warned, (params.rolling.storage.target, caplog.text)
        assert ("enable_io is false" in caplog.text) == warned


def test_empty_cloud_moves_the_window_without_touching_cells(store_root: Path) -> None:
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        stats = rm.insert_point_cloud(np.zeros((0, 3)), (0.0, 0.0, 0.0))
        assert stats.transition and stats.chunks_created == 27
        assert rm.stats().occupancy.total_active_cells == 0
        assert rm.dirty_chunks() == []
        stats = rm.insert_point_cloud(np.zeros((0, 3)), (5.0, 0.0, 0.0))
        assert stats.transition and stats.chunks_evicted > 0
    assert not FileChunkStore(store_root, read_only=True).keys()  # nothing dirty, nothing written


def test_queries_answer_unknown_outside_memory(store_root: Path) -> None:
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        map_ring(rm, 0.0)
        wall = rm.occupied_voxels()[:5]
        points = (wall + 0.5) * rm.resolution
        assert rm.is_occupied(points).all()
        for x in np.arange(0.0, 12.0, 0.5):
            move(rm, float(x))
        assert rm.is_unknown(points).all()
        assert not rm.is_occupied(points).any() and not rm.is_free(points).any()


def test_corrupt_chunk_is_moved_aside_counted_and_never_overwritten(store_root: Path) -> None:
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        map_ring(rm, 0.0)
    store = FileChunkStore(store_root, read_only=True)
    victim = sorted(store.keys())[0]
    path = store.chunk_path(victim)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        move(rm, 0.0)
        rm.wait_for_loads(timeout_s=30)
        stats = rm.stats()
        assert stats.corrupt_chunks == 1
        assert victim in rm.active_chunks()  # carries on with an empty chunk
        map_ring(rm, 0.0, seed=5)
    quarantined = list((store_root / "_quarantine").glob("*.chunk"))
    assert len(quarantined) == 1
    assert quarantined[0].read_bytes() == bytes(data)  # kept exactly as found
    assert FileChunkStore(store_root, read_only=True).contains(
        victim
    )  # a fresh file took its place


def test_wrong_resolution_chunk_is_detected(store_root: Path) -> None:
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        map_ring(rm, 0.0)
    store = FileChunkStore(store_root, read_only=True)
    victim = sorted(store.keys())[0]
    text = store.chunk_path(victim).read_bytes().replace(b"(0.100000)", b"(0.200000)", 1)
    store.chunk_path(victim).write_bytes(text)
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        move(rm, 0.0)
        rm.wait_for_loads(timeout_s=30)
        assert rm.stats().corrupt_chunks == 1


def test_temporal_policy_replaces_stale_chunks_and_keeps_the_file(store_root: Path) -> None:
    now = [1_800_000_000_000_000_000]
    params = rolling_params(store_root, policy="temporal")
    params = params.with_overrides(**{"rolling.loading_policy.temporal.max_age_s": 60})
    with RollingOccupancyMap(params, clock_ns=lambda: now[0]) as rm:
        map_ring(rm, 0.0)
    saved = set(FileChunkStore(store_root, read_only=True).keys())
    now[0] += 61 * 10**9
    with RollingOccupancyMap(params, clock_ns=lambda: now[0]) as rm:
        move(rm, 0.0)
        rm.wait_for_loads(timeout_s=30)
        assert rm.occupied_voxels().shape[0] == 0  # stale: fresh empty chunks
        assert rm.stats().chunks_loaded == 0
    aside = list((store_root / "_quarantine").glob("*stale*.chunk"))
    assert len(aside) == len(saved)


def test_temporal_policy_loads_fresh_chunks(store_root: Path) -> None:
    now = [1_800_000_000_000_000_000]
    params = rolling_params(store_root, policy="temporal")
    with RollingOccupancyMap(params, clock_ns=lambda: now[0]) as rm:
        map_ring(rm, 0.0)
        first = as_dict(*rm.cells())
    now[0] += 10 * 10**9
    with RollingOccupancyMap(params, clock_ns=lambda: now[0]) as rm:
        move(rm, 0.0)
        rm.wait_for_loads(timeout_s=30)
        assert as_dict(*rm.cells()) == first


def test_bad_parameters_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="full_save_folder_path"):
        rolling_params(None, overrides={"rolling.asyncio.enable_io": True})
    with pytest.raises(ConfigError, match="chunk_size"):
        rolling_params(None, resolution=0.3, chunk_size=5.0)


def test_points_outside_the_height_band_are_ignored() -> None:
    params = rolling_params(
        None, overrides={"occupancy.occupancy_min_z": -0.5, "occupancy.occupancy_max_z": 0.5}
    )
    with RollingOccupancyMap(params) as rm:
        stats = rm.insert_point_cloud([[1.0, 0.0, 0.0], [1.0, 0.0, 2.0]], (0.0, 0.0, 0.0))
        assert stats.points_outside_z == 1
        assert rm.occupied_voxels().shape[0] == 1


def test_temporal_policy_never_sets_aside_a_chunk_still_being_saved(store_root: Path) -> None:
    now = [1_800_000_000_000_000_000]
    params = rolling_params(store_root, policy="temporal")
    params = params.with_overrides(**{"rolling.loading_policy.temporal.max_age_s": 60})
    with RollingOccupancyMap(params, clock_ns=lambda: now[0]) as rm:
        map_ring(rm, 0.0)
    now[0] += 61 * 10**9  # everything on disk is stale now
    with RollingOccupancyMap(params, clock_ns=lambda: now[0]) as rm:
        map_ring(rm, 0.0, seed=9)  # fresh chunks replace the stale ones, then get new data
        fresh = as_dict(*rm.cells())
        for _ in range(3):
            move(rm, 40.0)
            while rm.stats().evicting_chunks:
                move(rm, 40.0)
            move(rm, 0.0)  # back at once: the new data may still be on its way to disk
            rm.wait_for_loads(timeout_s=30)
            assert as_dict(*rm.cells()) == fresh


def test_a_failed_read_is_retried_and_never_replaced_by_an_empty_chunk(store_root: Path) -> None:
    import time

    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        map_ring(rm, 0.0)
        before = as_dict(*rm.cells())
    store = FileChunkStore(store_root, read_only=True)
    victim = max(store.keys(), key=lambda k: len(decode_cells(store.read(k, 0)).logodds))
    path = store.chunk_path(victim)
    kept = path.with_name("kept.bin")
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        path.rename(kept)
        path.mkdir()  # a real read error (EISDIR) that is not the file's fault
        move(rm, 0.0)
        rm.wait_for_loads(timeout_s=30)
        assert victim not in rm.active_chunks()  # not started empty over the good file
        assert rm.stats().corrupt_chunks == 0
        path.rmdir()
        kept.rename(path)
        time.sleep(1.1)
        move(rm, 0.05)  # any insert retries once the pause is over
        rm.wait_for_loads(timeout_s=30)
        assert victim in rm.active_chunks()
        assert as_dict(*rm.cells()) == before


def test_the_window_is_worked_out_when_the_map_is_made_not_in_its_first_scan() -> None:
    """The neighbourhood window (0.2 s at radius 16) is judged once, at construction."""
    window = policies._neighbourhood_window
    window.cache_clear()
    with RollingOccupancyMap(rolling_params(None, radius=3)) as rm:
        assert window.cache_info().misses == 1
        origin = np.array([0.05, 0.05, 0.05])
        rm.insert_point_cloud(ring_scan(origin, 1.2), origin)
        rm.insert_point_cloud(np.zeros((0, 3)), (3.3, 0.05, 0.05))  # a jump of two chunks
        info = window.cache_info()
        assert info.misses == 1 and info.hits >= 2
