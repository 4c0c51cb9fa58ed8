"""An eviction hands the saver its chunk's rows: pinned in the grid until the saver copied them.

The grid part runs on a real grid; the rolling-map part on real files and threads, with the
one save thread held inside a write (an event), so the snapshots queued behind it wait,
uncopied, for as long as the test needs: that stands for a saver starved of CPU.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.chunk_io import URGENT_SAVER_NAME
from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.grid import _kernels as k
from rolling_bonxai.grid.voxel_grid import VoxelGrid
from rolling_bonxai.rolling_map import RollingOccupancyMap
from rolling_bonxai.storage.filesystem import FileChunkStore
from rolling_bonxai.types import ChunkKey
from tests._inject import assert_sound
from tests.conftest import ring_scan, rolling_params
from tests.test_interrupts import store_files

WAIT_S = 60.0  # hang guard only


def filled_grid(seed: int) -> VoxelGrid:
    rng = np.random.default_rng(seed)
    voxels = rng.integers(-40, 40, (6000, 3)).astype(np.int32)
    grid = VoxelGrid()
    grid.set_cells(voxels, rng.integers(-3_000_000, 3_000_000, 6000, dtype=np.int32))
    return grid


def box(lo: tuple[int, int, int], hi: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    return np.array(lo, np.int64), np.array(hi, np.int64)


BOXES = [((0, 0, 0), (16, 16, 16)), ((-5, 3, -9), (12, 21, 7)), ((100, 100, 100), (108, 108, 108))]


def rows_of_cells(grid: VoxelGrid) -> set[int]:
    voxels, _ = grid.cells()
    table, coords = grid.arrays.table, grid.arrays.block_coords
    return {int(k._find_block(table, coords, *(int(c) >> 3 for c in v))) for v in voxels}


@pytest.mark.parametrize(("lo", "hi"), BOXES)
def test_a_handover_gives_copy_box_s_copies_once_its_rows_are_copied(
    lo: tuple[int, int, int], hi: tuple[int, int, int]
) -> None:
    grid = filled_grid(1)
    want = grid.copy_box(*box(lo, hi))
    handover = grid.box_handover(*box(lo, hi))
    whole = [
        j
        for j, c in enumerate(want.coords)
        if all(lo[a] <= 8 * c[a] and 8 * c[a] + 8 <= hi[a] for a in range(3))
    ]
    assert handover.cell_count == want.cell_count
    assert handover.rows.shape[0] == len(whole)
    got = handover.copy()
    for field in ("coords", "logodds", "mask"):
        assert np.array_equal(getattr(got, field), getattr(want, field)), field


def test_pinned_rows_lose_their_cells_and_no_new_block_takes_them() -> None:
    grid = filled_grid(2)
    lo, hi = box((0, 0, 0), (16, 16, 16))
    want = grid.copy_box(lo, hi)
    cells = grid.cell_count
    handover = grid.box_handover(lo, hi)
    released: list[np.ndarray] = []
    handover.on_release = released.append
    removed = grid.pin_rows(handover.rows)
    assert removed == want.cell_count and grid.cell_count == cells - removed
    assert grid.pin_rows(handover.rows) == 0  # a second pin does nothing
    handover.mark_pinned()
    assert grid.pinned_row_count == handover.rows.shape[0] == 8
    assert_sound(grid)
    _, exists = grid.lookup(np.array([[1, 1, 1], [9, 9, 9]], np.int32))
    assert not exists.any()
    # New blocks elsewhere take new rows, not the pinned ones, whose rows stay as they were.
    rng = np.random.default_rng(3)
    grid.set_cells(rng.integers(200, 280, (500, 3)).astype(np.int32), np.ones(500, np.int32))
    assert not rows_of_cells(grid) & set(handover.rows.tolist())
    assert not released
    got = handover.copy()  # copied after the pin: released now, once
    assert np.array_equal(got.logodds, want.logodds)
    assert len(released) == 1 and np.array_equal(released[0], handover.rows)
    handover.copy()
    handover.mark_pinned()
    assert len(released) == 1
    grid.free_pinned_rows(released[0])
    assert grid.pinned_row_count == 0 and grid.free_row_count == 8
    assert_sound(grid)
    rows_before = grid.row_count
    grid.set_cells(np.array([[500, 500, 500]], np.int32), np.ones(1, np.int32))
    assert grid.row_count == rows_before  # a freed row again
    assert rows_of_cells(grid) & set(handover.rows.tolist())


def test_a_copy_before_the_pin_releases_at_the_pin_and_racing_copies_release_once() -> None:
    grid = filled_grid(4)
    lo, hi = box((0, 0, 0), (16, 16, 16))
    handover = grid.box_handover(lo, hi)
    released: list[np.ndarray] = []
    handover.on_release = released.append
    barrier = threading.Barrier(4)

    def copy() -> None:
        barrier.wait()
        handover.copy()

    threads = [threading.Thread(target=copy) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not released  # copied, not pinned yet: the rows are live blocks
    grid.pin_rows(handover.rows)
    handover.mark_pinned()
    assert len(released) == 1


def test_shrinking_leaves_pinned_rows_where_they_are() -> None:
    grid = filled_grid(5)
    grid.remove_box(*box((16, -40, -40), (40, 40, 40)))  # free rows for a compaction
    lo, hi = box((0, 0, 0), (16, 16, 16))
    want = grid.copy_box(lo, hi)
    handover = grid.box_handover(lo, hi)
    released: list[np.ndarray] = []
    handover.on_release = released.append
    grid.pin_rows(handover.rows)
    handover.mark_pinned()
    grid.shrink_to_fit()  # must not move blocks into pinned rows
    assert_sound(grid)
    assert np.array_equal(handover.copy().logodds, want.logodds)
    grid.free_pinned_rows(released[0])
    grid.shrink_to_fit()
    assert_sound(grid)
    assert grid.row_count == grid.block_count


def _params(root: Path) -> object:
    return rolling_params(
        root,
        overrides={
            "rolling.asyncio.idle_maintenance": False,
            "rolling.asyncio.max_save_backlog_mib": 1024,  # no urgent saver: the queue waits
        },
    )


def _drive(rm: RollingOccupancyMap, xs: np.ndarray, seed: int = 0) -> None:
    for i, x in enumerate(xs):
        origin = np.array([float(x), 0.05, 0.05])
        rm.insert_point_cloud(ring_scan(origin, 1.2, seed=seed + i), origin)


OUT = np.arange(0.0, 8.0, 0.4)


@contextlib.contextmanager
def opened_at_exit(gate: threading.Event) -> Iterator[None]:
    """Open ``gate`` when the block ends, however it ends (before the map closes)."""
    try:
        yield
    finally:
        gate.set()


def _hold_the_saver(monkeypatch: pytest.MonkeyPatch) -> tuple[threading.Event, threading.Event]:
    """Hold every shard saver's write until ``gate`` is set; ``held`` tells one is held."""
    gate, held = threading.Event(), threading.Event()
    write = FileChunkStore.write

    def held_write(self: FileChunkStore, key: ChunkKey, data: bytes, now_ns: int) -> ChunkTimestamp:
        if threading.current_thread().name != URGENT_SAVER_NAME:
            held.set()
            if not gate.wait(WAIT_S):
                raise RuntimeError("the test never opened the gate")
        return write(self, key, data, now_ns)

    monkeypatch.setattr(FileChunkStore, "write", held_write)
    return gate, held


def test_evicted_chunks_wait_pinned_for_a_held_saver_and_files_match_an_unheld_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with RollingOccupancyMap(_params(tmp_path / "reference"), deterministic=True) as rm:  # type: ignore[arg-type]
        _drive(rm, OUT)
    reference = store_files(tmp_path / "reference")
    gate, held = _hold_the_saver(monkeypatch)
    held_map = RollingOccupancyMap(_params(tmp_path / "held"), deterministic=True)  # type: ignore[arg-type]
    with held_map as rm, opened_at_exit(gate):
        _drive(rm, OUT)
        assert held.wait(WAIT_S)
        grid = rm._map.grid
        pinned = grid.pinned_row_count
        assert pinned > 0  # snapshots wait uncopied behind the held write
        assert_sound(grid)
        rows = {int(r) for h in rm._pinned_handovers for r in h.rows}
        assert len(rows) == pinned
        assert not rows_of_cells(grid) & rows  # scans since made blocks, never in those rows
        points = np.array([[0.05 + 1.2, 0.05, 0.05]])  # the first ring's wall: evicted
        assert rm.is_unknown(points).all()
        gate.set()
        assert rm.flush(timeout_s=WAIT_S)
        rm.insert_point_cloud(np.zeros((0, 3)), (OUT[-1], 0.05, 0.05))  # its drain frees rows
        assert grid.pinned_row_count == 0
        assert_sound(grid)
    assert store_files(tmp_path / "held") == reference


def test_coming_back_to_a_chunk_still_pinned_loads_its_snapshot(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    gate, held = _hold_the_saver(monkeypatch)
    with RollingOccupancyMap(_params(tmp_path / "map")) as rm, opened_at_exit(gate):  # type: ignore[arg-type]
        _drive(rm, np.zeros(4))
        before = {key: rm.chunk_cells(key) for key in rm.active_chunks()}
        for x in [*OUT, *OUT[::-1]]:  # away and back without a cell changed
            rm.insert_point_cloud(np.zeros((0, 3)), (float(x), 0.05, 0.05))
            if x == OUT[-1]:
                assert held.wait(WAIT_S) and rm._map.grid.pinned_row_count > 0
        assert rm.wait_for_loads(timeout_s=WAIT_S)  # served from the waiting snapshots
        for key, (voxels, values) in before.items():
            got = rm.chunk_cells(key)
            assert np.array_equal(got[0], voxels) and np.array_equal(got[1], values), key
        gate.set()
        assert rm.flush(timeout_s=WAIT_S)


def test_release_memory_copies_what_waits_and_compacts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    gate, held = _hold_the_saver(monkeypatch)
    with RollingOccupancyMap(_params(tmp_path / "map")) as rm, opened_at_exit(gate):  # type: ignore[arg-type]
        _drive(rm, OUT)
        assert held.wait(WAIT_S) and rm._map.grid.pinned_row_count > 0
        active = {key: rm.chunk_cells(key) for key in rm.active_chunks()}
        assert rm.release_memory() > 0
        grid = rm._map.grid
        assert grid.pinned_row_count == 0 and grid.row_count == grid.block_count
        assert_sound(grid)
        assert grid.cell_count == sum(len(values) for _, values in active.values())
        for key, (voxels, values) in active.items():
            got = rm.chunk_cells(key)
            assert np.array_equal(got[0], voxels) and np.array_equal(got[1], values), key
        gate.set()
        assert rm.flush(timeout_s=WAIT_S)
