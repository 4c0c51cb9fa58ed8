"""ChunkIO on real files and real threads: ordering, memory snapshots, corruption, full disk."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.chunk_io import (
    ChunkCells,
    ChunkIO,
    LoadResult,
    SaveFailure,
    UnsavedChunksError,
)
from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.errors import ChunkFormatError, StorageError
from rolling_bonxai.grid.bonxai_format import decode_cells, encode_cells
from rolling_bonxai.grid.voxel_grid import BoxBlocks, VoxelGrid
from rolling_bonxai.storage.filesystem import QUARANTINE_DIR, FileChunkStore
from rolling_bonxai.types import ChunkKey
from tests.conftest import mounted_tmpfs, run_command

RES = 0.1
CS = ChunkCoordinateSystem(RES, 3.2)  # 32 voxels per chunk edge
WAIT_S = 60.0  # hang guard only, never a performance threshold

Key = ChunkKey


def random_cells(
    rng: np.random.Generator, key: Key, k: int, cs: ChunkCoordinateSystem = CS
) -> ChunkCells:
    lo, _ = cs.chunk_voxel_bounds(key)
    n = cs.voxels_per_chunk
    flat = rng.choice(n**3, size=k, replace=False)
    local = np.stack([flat // (n * n), (flat // n) % n, flat % n], axis=1)
    voxels = (local + lo).astype(np.int32)
    logodds = rng.integers(-2_000_000, 3_500_000, size=k, dtype=np.int32)
    return ChunkCells(voxels, logodds)


def canonical(cells: ChunkCells) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort((cells.voxels[:, 2], cells.voxels[:, 1], cells.voxels[:, 0]))
    return cells.voxels[order], cells.logodds[order]


def assert_same(got: ChunkCells | None, want: ChunkCells) -> None:
    assert got is not None
    gv, gl = canonical(got)
    wv, wl = canonical(want)
    assert gv.dtype == np.int32 and gl.dtype == np.int32
    np.testing.assert_array_equal(gv, wv)
    np.testing.assert_array_equal(gl, wl)


def file_cells(store: FileChunkStore, key: Key) -> ChunkCells:
    decoded = decode_cells(store.read(key, 0))
    return ChunkCells(decoded.voxels, decoded.logodds)


def _file_store(io: ChunkIO) -> FileChunkStore:
    """The folder store of ``io`` (these tests only use folder stores)."""
    store = io._store
    assert isinstance(store, FileChunkStore)
    return store


def load(io: ChunkIO, key: Key, priority: float = 1.0) -> LoadResult:
    """Request one load, wait for it and return its result."""
    io.request_load(key, priority)
    assert io.wait_for_loads([key], timeout_s=WAIT_S)
    loads, failures = io.poll()
    assert failures == []
    assert [r.key for r in loads] == [key]
    return loads[0]


def io_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("rolling-bonxai-")]


@pytest.fixture
def make_io(tmp_path: Path) -> Iterator[Callable[..., ChunkIO]]:
    """Build ChunkIOs on ``tmp_path / "map"``; any left open are closed at the end."""
    made: list[ChunkIO] = []

    def make(root: Path | None = None, **kwargs: object) -> ChunkIO:
        store = FileChunkStore(root if root is not None else tmp_path / "map")
        io = ChunkIO(store, kwargs.pop("cs", CS), **kwargs)  # type: ignore[arg-type]
        made.append(io)
        return io

    yield make
    for io in made:
        with contextlib.suppress(StorageError):
            io.close()


# ---------------------------------------------------------------- values and validation


def test_chunk_cells_validation_and_copy() -> None:
    src_v = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.int64)
    src_l = np.array([7, -8], dtype=np.int16)
    cells = ChunkCells(src_v, src_l)  # type: ignore[arg-type]
    src_v[0, 0] = 99
    assert cells.voxels.dtype == np.int32 and cells.logodds.dtype == np.int32
    assert cells.voxels[0, 0] == 1
    assert not cells.voxels.flags.writeable and not cells.logodds.flags.writeable
    assert len(cells) == 2 and cells.nbytes == 2 * 3 * 4 + 2 * 4
    empty = ChunkCells.empty()
    assert len(empty) == 0 and empty.voxels.shape == (0, 3) and empty.nbytes == 0
    with pytest.raises(ValueError, match="shape"):
        ChunkCells(np.zeros((2, 2), np.int32), np.zeros(2, np.int32))
    with pytest.raises(ValueError, match="differ in length"):
        ChunkCells(np.zeros((2, 3), np.int32), np.zeros(3, np.int32))
    with pytest.raises(ValueError, match="integer"):
        ChunkCells(np.zeros((1, 3)), np.zeros(1, np.int32))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="int32"):
        ChunkCells(np.full((1, 3), 2**31, np.int64), np.zeros(1, np.int32))


def test_constructor_and_argument_validation(
    make_io: Callable[..., ChunkIO], tmp_path: Path
) -> None:
    store = FileChunkStore(tmp_path / "v")
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError, match="num_load_threads"):
            ChunkIO(store, CS, num_load_threads=bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="num_save_threads"):
            ChunkIO(store, CS, num_save_threads=bad)  # type: ignore[arg-type]
    io = make_io()
    with pytest.raises(ValueError, match="finite"):
        io.request_load((0, 0, 0), float("nan"))
    with pytest.raises(ValueError, match="chunk key"):
        io.request_load((0, 0), 1.0)  # type: ignore[arg-type]
    outside = ChunkCells(np.array([[16, 0, 0]], np.int32), np.array([1], np.int32))
    with pytest.raises(ValueError, match=r"outside chunk \(0, 0, 0\)"):
        io.submit_save((0, 0, 0), outside)
    io.submit_save((1, 0, 0), outside)  # voxel 16 belongs to chunk 1
    assert io.flush(timeout_s=WAIT_S)


# ---------------------------------------------------------------- round trips


def test_round_trip_bit_identical(make_io: Callable[..., ChunkIO], tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    keys: list[Key] = [(0, 0, 0), (-1, 2, -3), (5, -7, 0), (-40, 0, 9)]
    saved = {k: random_cells(rng, k, int(rng.integers(1, 3000))) for k in keys}
    saved[(2, 2, 2)] = ChunkCells.empty()
    writer = make_io(num_save_threads=2)
    for key, cells in saved.items():
        writer.submit_save(key, cells)
    assert writer.flush(timeout_s=WAIT_S)
    assert writer.pending_saves() == frozenset() and writer.unsaved_keys() == frozenset()
    writer.close()
    s = writer.stats()
    assert (s.saves_requested, s.saves_completed, s.saves_failed) == (5, 5, 0)
    assert s.bytes_written > 0 and s.save_seconds > 0.0

    reader = make_io()  # a fresh store re-indexes the folder
    for key in saved:
        assert reader.on_disk(key)
        assert reader.request_load(key, 1.0)
    assert not reader.on_disk((9, 9, 9))
    assert reader.wait_for_loads(timeout_s=WAIT_S)
    loads, failures = reader.poll()
    assert failures == []
    assert {r.key for r in loads} == set(saved)
    for r in loads:
        assert r.source == "disk" and r.error is None and r.foreign_cells == 0
        assert r.quarantined_to is None
        assert_same(r.cells, saved[r.key])
    s = reader.stats()
    assert (s.loads_requested, s.loads_completed, s.loads_failed) == (5, 5, 0)
    assert s.loads_from_memory == 0 and s.pending_loads == 0 and s.bytes_read > 0


def test_block_copies_save_the_same_file_and_become_cells_once(
    make_io: Callable[..., ChunkIO],
) -> None:
    """An eviction's block copies (``ChunkCells.from_blocks``) write byte for byte the file
    of the same cells given eagerly, encoded from the rows (the saver makes no cells);
    their cells are worked out once, on first use; and cells given eagerly turn into block
    rows that set the same cells."""
    rng = np.random.default_rng(12)
    key: Key = (1, -2, 0)
    eager = random_cells(rng, key, 2500)
    grid = VoxelGrid()
    grid.set_cells(eager.voxels, eager.logodds)
    lo, hi = CS.chunk_voxel_bounds(key)
    lazy = ChunkCells.from_blocks(grid.copy_box(lo, hi), lo, hi)
    assert len(lazy) == 2500 and lazy.nbytes == grid.copy_box(lo, hi).nbytes  # not cells yet
    io = make_io()
    io.submit_save(key, lazy)
    assert io.flush(timeout_s=WAIT_S)
    lazy_file = _file_store(io).read(key, 0)
    io.submit_save(key, eager)
    assert io.flush(timeout_s=WAIT_S)
    assert _file_store(io).read(key, 0) == lazy_file
    assert lazy.nbytes == grid.copy_box(lo, hi).nbytes  # saved from the rows as they are
    voxels, logodds = lazy.voxels, lazy.logodds  # made now, on first use
    assert lazy.nbytes == voxels.nbytes + logodds.nbytes  # cells replaced copies
    assert lazy.voxels is lazy.voxels and not lazy.voxels.flags.writeable
    assert_same(lazy, eager)
    twin = VoxelGrid()
    twin.set_blocks(eager.blocks())
    assert_same(ChunkCells(*twin.take_box(lo, hi, remove=False)), eager)
    assert eager.blocks() is eager.blocks()  # made once
    wrong = ChunkCells.from_blocks(grid.copy_box(lo - 1, hi), lo - 1, hi)
    with pytest.raises(ValueError, match=r"reach outside chunk \(1, -2, 0\)"):
        io.submit_save(key, wrong)


def test_missing_file_is_empty_result(make_io: Callable[..., ChunkIO]) -> None:
    io = make_io()
    r = load(io, (3, 3, 3))
    assert r == LoadResult((3, 3, 3), None, "disk", None, None, 0)
    assert io.stats().loads_completed == 1


# ---------------------------------------------------------------- load ordering


def test_priority_order_folding_and_cancel(make_io: Callable[..., ChunkIO]) -> None:
    io = make_io(num_load_threads=1)
    store = _file_store(io)
    rng = np.random.default_rng(2)
    gate: Key = (0, 0, 0)
    keys: list[Key] = [(i, 0, 1) for i in range(1, 13)]
    for key in [gate, *keys]:
        store.write(key, encode_cells(*canonical(random_cells(rng, key, 10)), RES), 1)
    prios = {key: float(p) for key, p in zip(keys, rng.permutation(len(keys)), strict=True)}
    prios[keys[0]] = prios[keys[1]] = 100.0  # equal priorities: request order
    with store._locked(gate):  # the single worker blocks on its first read
        assert io.request_load(gate, 1e9)  # highest: whatever the timing, it is popped first
        for key in keys:
            assert io.request_load(key, prios[key])
        assert not io.request_load(keys[2], -5.0)  # folded, priority kept
        assert not io.request_load(keys[3], 1000.0)  # folded, priority raised
        prios[keys[3]] = 1000.0
        assert not io.request_load(gate, 1.0)  # queued or running: folded either way
        assert io.cancel_load(keys[4])
        assert not io.cancel_load(keys[4])
        assert not io.cancel_load((50, 50, 50))
        assert io.pending_loads() == frozenset([gate, *keys]) - {keys[4]}
        loads, _ = io.poll()
        assert loads == []
    assert io.wait_for_loads(timeout_s=WAIT_S)
    assert io.pending_loads() == frozenset([gate, *keys]) - {keys[4]}  # finished, not polled
    assert not io.request_load(keys[5], 1.0)  # finished but not polled: folded
    loads, _ = io.poll()
    assert io.pending_loads() == frozenset()
    expected = sorted((k for k in keys if k != keys[4]), key=lambda k: -prios[k])  # stable
    assert [r.key for r in loads] == [gate, *expected]
    assert all(r.error is None and r.cells is not None for r in loads)
    s = io.stats()
    assert (s.loads_requested, s.loads_completed, s.loads_cancelled) == (13, 12, 1)
    assert io.request_load(keys[5], 1.0)  # polled: a new request is accepted


def test_close_cancels_queued_loads(make_io: Callable[..., ChunkIO]) -> None:
    started = threading.Event()

    def clock() -> int:  # called by the worker right before it reads a chunk
        started.set()
        return time.time_ns()

    io = make_io(num_load_threads=1, clock_ns=clock)
    store = _file_store(io)
    gate: Key = (0, 0, 0)
    store.write(gate, encode_cells(np.zeros((0, 3), np.int32), np.zeros(0, np.int32), RES), 1)
    with store._locked(gate):
        io.request_load(gate, 10.0)
        assert started.wait(WAIT_S)  # the gate load is running (blocked on the lock)
        for i in range(1, 6):
            io.request_load((i, 0, 0), 1.0)
        closer = threading.Thread(target=io.close)
        closer.start()
        deadline = time.monotonic() + WAIT_S
        while io.pending_loads() != {gate} and time.monotonic() < deadline:
            time.sleep(0.001)  # waits for a state, not a duration
        assert io.pending_loads() == {gate}
        with pytest.raises(RuntimeError, match="closed"):
            io.request_load((9, 0, 0), 1.0)
    closer.join(WAIT_S)
    assert not closer.is_alive()
    loads, _ = io.poll()
    assert [r.key for r in loads] == [gate]
    assert io.stats().loads_cancelled == 5
    assert io_threads() == []


# ---------------------------------------------------------------- saves and memory snapshots


def test_save_in_flight_is_served_from_memory(make_io: Callable[..., ChunkIO]) -> None:
    """D2: evict and re-request at once; the load must equal the last saved snapshot."""
    rng = np.random.default_rng(3)
    io = make_io(num_save_threads=3)
    key: Key = (-1, 0, 2)
    last = ChunkCells.empty()
    sources = set()
    for i in range(100):
        last = random_cells(rng, key, int(rng.integers(0, 400)))
        io.submit_save(key, last)
        assert io.on_disk(key)
        if i % 7 == 6:  # now and then the save lands first: the load reads the file
            assert io.flush(timeout_s=WAIT_S)
        r = load(io, key)
        assert r.error is None
        sources.add(r.source)
        if r.source == "memory":
            assert r.cells is last
        assert_same(r.cells, last)
    assert "disk" in sources
    assert io.flush(timeout_s=WAIT_S)
    assert_same(load(io, key).cells, last)
    assert_same(file_cells(_file_store(io), key), last)
    s = io.stats()
    assert s.saves_requested == s.saves_completed == 100
    assert s.loads_requested == 101 and s.loads_from_memory <= 100


def test_blocked_save_served_from_memory_and_newest_written(
    make_io: Callable[..., ChunkIO],
) -> None:
    rng = np.random.default_rng(4)
    io = make_io(num_save_threads=3)
    store = _file_store(io)
    key: Key = (2, -2, 0)
    old, mid, new = (random_cells(rng, key, 50) for _ in range(3))
    store.write(key, encode_cells(old.voxels, old.logodds, RES), 1)
    with store._locked(key):  # the first save job blocks inside the write
        io.submit_save(key, mid)
        io.submit_save(key, new)
        assert io.pending_saves() == {key}
        r = load(io, key)
        assert r.source == "memory" and r.cells is new
        io.submit_save(key, mid)
        r = load(io, key)
        assert r.source == "memory" and r.cells is mid
        assert io.snapshot(key) is mid
        io.submit_save(key, new)
        assert not io.flush(timeout_s=0.0)  # a save is still running
    assert io.flush(timeout_s=WAIT_S)
    assert io.snapshot(key) is None and io.pending_saves() == frozenset()
    assert_same(file_cells(store, key), new)
    assert io.stats().saves_completed == 4
    assert io.stats().loads_from_memory == 2


def test_a_load_served_from_memory_gets_its_block_rows_off_the_mapping_thread(
    make_io: Callable[..., ChunkIO], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The merge of a memory-served load needs block rows: a loader thread makes them, and
    they are kept (the mapping thread's merge does not make them again)."""
    made_on: list[str] = []
    from_cells = BoxBlocks.from_cells.__func__  # type: ignore[attr-defined]

    def recording(cls: type[BoxBlocks], voxels: np.ndarray, values: np.ndarray) -> BoxBlocks:
        made_on.append(threading.current_thread().name)
        return from_cells(cls, voxels, values)  # type: ignore[no-any-return]

    rng = np.random.default_rng(21)
    key: Key = (0, 1, -1)
    snapshot = random_cells(rng, key, 3000)
    monkeypatch.setattr(BoxBlocks, "from_cells", classmethod(recording))
    io = make_io()
    store = _file_store(io)
    with store._locked(key):  # the save blocks inside the write
        io.submit_save(key, snapshot)
        r = load(io, key)
        assert r.source == "memory" and r.cells is snapshot
        deadline = time.monotonic() + WAIT_S
        while not made_on:
            assert time.monotonic() < deadline, "no loader prepared the block rows"
            time.sleep(0.001)
        rows = snapshot.blocks()  # what the mapping thread merges
    assert io.flush(timeout_s=WAIT_S)
    assert len(made_on) == 1 and made_on[0].startswith("rolling-bonxai-load")
    assert snapshot.blocks() is rows
    lo, hi = CS.chunk_voxel_bounds(key)
    twin = VoxelGrid()
    twin.set_blocks(rows)
    assert_same(ChunkCells(*twin.take_box(lo, hi, remove=False)), snapshot)
    assert_same(file_cells(store, key), snapshot)


def test_block_copies_asked_for_are_kept_when_the_cells_are_made() -> None:
    """An eviction's copies drop once its cells exist, unless a load asked for them first."""
    rng = np.random.default_rng(22)
    key: Key = (1, 0, 0)
    eager = random_cells(rng, key, 2000)
    grid = VoxelGrid()
    grid.set_cells(eager.voxels, eager.logodds)
    lo, hi = CS.chunk_voxel_bounds(key)
    dropped = ChunkCells.from_blocks(grid.copy_box(lo, hi), lo, hi)
    assert dropped.voxels.shape[0] == 2000  # made the cells: the copies go
    assert dropped.nbytes == dropped.voxels.nbytes + dropped.logodds.nbytes
    copies = grid.copy_box(lo, hi)
    kept = ChunkCells.from_blocks(copies, lo, hi)
    assert kept.blocks() is copies  # a load asked for them
    assert_same(kept, eager)  # makes the cells
    assert kept.blocks() is copies
    assert kept.nbytes == copies.nbytes + kept.voxels.nbytes + kept.logodds.nbytes


def test_quick_saves_of_one_key_end_with_newest(make_io: Callable[..., ChunkIO]) -> None:
    rng = np.random.default_rng(5)
    io = make_io(num_save_threads=3)
    newest = {}
    for round_ in range(3):
        for i in range(20):
            key = (i, round_, 0)
            for _ in range(int(rng.integers(2, 5))):
                newest[key] = random_cells(rng, key, int(rng.integers(1, 200)))
                io.submit_save(key, newest[key])
    assert io.flush(timeout_s=WAIT_S)
    fresh = FileChunkStore(_file_store(io).root, read_only=True)  # io still owns the store
    assert fresh.keys() == set(newest)
    for key, cells in newest.items():
        assert_same(file_cells(fresh, key), cells)


def test_on_disk_many_answers_for_each_key_as_on_disk(make_io: Callable[..., ChunkIO]) -> None:
    """A file, a file on its way to the quarantine, a save still queued, nothing at all."""
    rng = np.random.default_rng(8)
    io = make_io(num_save_threads=1)
    store = _file_store(io)
    saved, aside, queued, unknown = (0, 0, 0), (0, 1, 0), (1, 0, 0), (5, 5, 5)
    for key in (saved, aside):
        io.submit_save(key, random_cells(rng, key, 20))
    assert io.flush(timeout_s=WAIT_S)
    with store._locked(queued), store._locked(aside):  # the saver waits: both stay queued
        io.submit_save(queued, random_cells(rng, queued, 20))
        io.set_aside(aside, "stale")
        keys = [unknown, saved, aside, queued, saved]
        assert io.on_disk_many(keys) == [False, True, False, True, True]
        assert io.on_disk_many(keys) == [io.on_disk(key) for key in keys]
    assert io.on_disk_many([]) == []
    with pytest.raises(ValueError, match="three integers"):
        io.on_disk_many([saved, (1, 2)])  # type: ignore[list-item]
    assert io.flush(timeout_s=WAIT_S)


def test_set_aside_is_ordered_with_saves(make_io: Callable[..., ChunkIO]) -> None:
    rng = np.random.default_rng(6)
    io = make_io(num_save_threads=2)
    store = _file_store(io)
    key: Key = (0, 1, 0)
    stale, fresh = random_cells(rng, key, 30), random_cells(rng, key, 40)
    with store._locked(key):
        io.submit_save(key, stale)
        io.set_aside(key, "stale")
        assert not io.on_disk(key)  # on its way to the quarantine
        r = load(io, key)
        assert (r.source, r.cells, r.error) == ("memory", None, None)
        io.submit_save(key, fresh)
        assert io.on_disk(key)
    assert io.flush(timeout_s=WAIT_S)
    assert_same(file_cells(store, key), fresh)
    moved = sorted((store.root / QUARANTINE_DIR).glob("0_1_0.stale.*.chunk"))
    assert len(moved) == 1
    aside = decode_cells(moved[0].read_bytes())
    assert_same(ChunkCells(aside.voxels, aside.logodds), stale)
    io.set_aside((7, 7, 7), "stale")  # nothing on disk: a no-op, not a failure
    assert io.flush(timeout_s=WAIT_S)
    assert io.poll() == ([], [])
    assert io.stats().quarantined == 1


# ---------------------------------------------------------------- bad files


@pytest.mark.parametrize("damage", ["bitflip", "truncate", "garbage"])
def test_corrupt_file_is_quarantined(make_io: Callable[..., ChunkIO], damage: str) -> None:
    rng = np.random.default_rng(7)
    io = make_io()
    store = _file_store(io)
    key: Key = (1, 1, -1)
    cells = random_cells(rng, key, 300)
    if damage == "garbage":  # valid checksum, undecodable content
        store.write(key, b"Bonxai::VoxelGrid<nonsense>\n1234", 1)
    else:
        io.submit_save(key, cells)
        assert io.flush(timeout_s=WAIT_S)
        path = store.chunk_path(key)
        data = bytearray(path.read_bytes())
        if damage == "bitflip":
            data[len(data) // 2] ^= 0x10
        else:
            del data[len(data) // 3 :]
        path.write_bytes(bytes(data))
    bad = store.chunk_path(key).read_bytes()
    r = load(io, key)
    assert isinstance(r.error, ChunkFormatError) and r.cells is None
    assert r.quarantined_to is not None and r.quarantined_to.parent.name == QUARANTINE_DIR
    assert ".corrupt." in r.quarantined_to.name
    assert r.quarantined_to.read_bytes() == bad  # moved, never rewritten
    assert not store.chunk_path(key).exists() and not io.on_disk(key)
    s = io.stats()
    assert (s.loads_failed, s.quarantined) == (1, 1)


def test_wrong_resolution_is_rejected(make_io: Callable[..., ChunkIO]) -> None:
    io = make_io()
    store = _file_store(io)
    key: Key = (0, 0, 0)
    store.write(key, encode_cells(np.array([[1, 1, 1]], np.int32), np.array([5], np.int32), 0.2), 1)
    r = load(io, key)
    assert isinstance(r.error, ChunkFormatError)
    assert "written at resolution 0.2, map uses 0.1" in str(r.error)
    assert r.quarantined_to is not None and r.quarantined_to.is_file()


def test_resolution_compared_at_six_decimals(make_io: Callable[..., ChunkIO]) -> None:
    res = 0.1234567  # the header says 0.123457
    cs = ChunkCoordinateSystem(res, res * 8)
    io = make_io(cs=cs)
    cells = ChunkCells(np.array([[0, 1, 2]], np.int32), np.array([-3], np.int32))
    io.submit_save((0, 0, 0), cells)
    assert io.flush(timeout_s=WAIT_S)
    assert b"(0.123457)\n" in _file_store(io).chunk_path((0, 0, 0)).read_bytes()
    r = load(io, (0, 0, 0))
    assert r.error is None and r.source == "disk"
    assert_same(r.cells, cells)


def test_foreign_cells_dropped_and_counted(
    make_io: Callable[..., ChunkIO], caplog: pytest.LogCaptureFixture
) -> None:
    rng = np.random.default_rng(8)
    io = make_io()
    key: Key = (0, 0, 0)
    inside = random_cells(rng, key, 100)
    foreign_v = np.array([[16, 0, 0], [-17, 0, 0], [0, 0, 40], [5, 16, -16]], np.int32)
    vox = np.concatenate([inside.voxels, foreign_v])
    lo = np.concatenate([inside.logodds, np.full(4, 777, np.int32)])
    _file_store(io).write(key, encode_cells(vox, lo, RES), 1)
    with caplog.at_level(logging.WARNING, logger="rolling_bonxai.chunk_io"):
        r = load(io, key)
    assert r.error is None and r.foreign_cells == 4
    assert_same(r.cells, inside)
    assert "dropped 4 of 104 cells" in caplog.text


def test_read_error_does_not_move_the_file(make_io: Callable[..., ChunkIO]) -> None:
    io = make_io()
    store = _file_store(io)
    key: Key = (0, 0, 0)
    store.write(key, encode_cells(np.zeros((0, 3), np.int32), np.zeros(0, np.int32), RES), 1)
    path = store.chunk_path(key)
    path.unlink()
    path.mkdir()  # reading it fails with an OSError (EISDIR) like a transient I/O error
    r = load(io, key)
    assert isinstance(r.error, StorageError) and not isinstance(r.error, ChunkFormatError)
    assert r.quarantined_to is None and path.exists()
    assert io.stats().quarantined == 0


# ---------------------------------------------------------------- failures come back


def test_worker_exceptions_come_back_through_poll(make_io: Callable[..., ChunkIO]) -> None:
    broken = threading.Event()

    def clock() -> int:
        if broken.is_set():
            raise RuntimeError("clock broke")
        return time.time_ns()

    io = make_io(clock_ns=clock, num_load_threads=2, num_save_threads=2)
    key: Key = (0, 0, 0)
    cells = ChunkCells(np.array([[1, 2, 3]], np.int32), np.array([9], np.int32))
    broken.set()
    r = load(io, (4, 4, 4))
    assert isinstance(r.error, RuntimeError) and r.cells is None
    io.submit_save(key, cells)
    assert not io.flush(timeout_s=WAIT_S)
    loads, failures = io.poll()
    assert loads == [] and len(failures) == 1
    assert failures[0].key == key and isinstance(failures[0].error, RuntimeError)
    assert io.unsaved_keys() == {key} and io.pending_saves() == frozenset()
    assert io.on_disk(key) and not _file_store(io).contains(key)
    r = load(io, key)
    assert r.source == "memory" and r.cells is cells
    broken.clear()
    assert io.retry_failed_saves() == 1
    assert io.flush(timeout_s=WAIT_S)
    assert io.unsaved_keys() == frozenset() and io.snapshot(key) is None
    assert_same(file_cells(_file_store(io), key), cells)
    # a snapshot the encoder rejects (duplicate voxels) fails in the worker, loudly
    dup = ChunkCells(np.array([[1, 1, 1], [1, 1, 1]], np.int32), np.array([1, 2], np.int32))
    io.submit_save(key, dup)
    assert not io.flush(timeout_s=WAIT_S)
    _, failures = io.poll()
    assert [type(f.error) for f in failures] == [ValueError]
    s = io.stats()
    assert (s.saves_failed, s.loads_failed, s.saves_completed) == (2, 1, 1)
    with pytest.raises(UnsavedChunksError, match="duplicate voxel") as info:
        io.close()
    assert info.value.keys == {key}
    assert io.snapshot(key) is dup  # the data is still there for the caller
    io.close()  # idempotent, does not raise again
    assert io_threads() == []


# ---------------------------------------------------------------- full disk (tmpfs)


@pytest.fixture
def tiny_fs(tmp_path: Path) -> Iterator[Path]:
    """A 64 KiB tmpfs mounted inside tmp_path (needs root / CAP_SYS_ADMIN)."""
    with mounted_tmpfs(tmp_path, "64k", "tiny") as mnt:
        yield mnt


def _fill_disk(io: ChunkIO, rng: np.random.Generator) -> tuple[Key, ChunkCells, Key, ChunkCells]:
    small_key, big_key = (0, 0, 0), (1, 0, 0)
    small = random_cells(rng, small_key, 20)
    big = random_cells(rng, big_key, 12_000)  # ~ 100 KB encoded, > the 64 KiB disk
    io.submit_save(small_key, small)
    io.submit_save(big_key, big)
    assert not io.flush(timeout_s=WAIT_S)
    loads, failures = io.poll()
    assert loads == []
    assert [f.key for f in failures] == [big_key]
    assert isinstance(failures[0], SaveFailure) and isinstance(failures[0].error, StorageError)
    assert "disk full" in str(failures[0].error)
    assert io.unsaved_keys() == {big_key} and io.pending_saves() == frozenset()
    assert io.on_disk(big_key) and not _file_store(io).contains(big_key)
    r = load(io, big_key)
    assert r.source == "memory" and r.cells is big
    s = io.stats()
    assert (s.saves_requested, s.saves_completed, s.saves_failed) == (2, 1, 1)
    return small_key, small, big_key, big


def test_full_disk_close_raises_naming_keys(make_io: Callable[..., ChunkIO], tiny_fs: Path) -> None:
    io = make_io(tiny_fs / "map")
    small_key, small, big_key, big = _fill_disk(io, np.random.default_rng(9))
    with pytest.raises(UnsavedChunksError) as info:
        io.close()
    assert isinstance(info.value, StorageError)
    assert "(1, 0, 0)" in str(info.value) and "disk full" in str(info.value)
    assert info.value.keys == {big_key}
    assert io.snapshot(big_key) is big
    assert io.stats().saves_failed == 2  # close made one more attempt
    assert io_threads() == []
    fresh = FileChunkStore(tiny_fs / "map")
    assert fresh.keys() == {small_key}
    assert_same(file_cells(fresh, small_key), small)


def test_full_disk_retry_after_space_freed(make_io: Callable[..., ChunkIO], tiny_fs: Path) -> None:
    io = make_io(tiny_fs / "map")
    _, _, big_key, big = _fill_disk(io, np.random.default_rng(10))
    res = run_command("mount", "-o", "remount,size=1m", str(tiny_fs))
    assert res.returncode == 0, res.stderr
    assert io.retry_failed_saves() == 1
    assert io.flush(timeout_s=WAIT_S)
    assert io.unsaved_keys() == frozenset() and io.poll() == ([], [])
    io.close()
    assert_same(file_cells(FileChunkStore(tiny_fs / "map"), big_key), big)


# ---------------------------------------------------------------- close


def test_close_drains_queued_saves(make_io: Callable[..., ChunkIO]) -> None:
    """D1: saves queued at close are written, not dropped."""
    rng = np.random.default_rng(11)
    before = set(threading.enumerate())
    io = make_io(num_save_threads=1)
    saved = {(i, -i, i % 3): random_cells(rng, (i, -i, i % 3), 200) for i in range(50)}
    for key, cells in saved.items():
        io.submit_save(key, cells)
    io.close()
    assert set(threading.enumerate()) <= before and io_threads() == []
    assert io.stats().saves_completed == 50
    fresh = FileChunkStore(_file_store(io).root)
    assert fresh.keys() == set(saved)
    for key, cells in saved.items():
        assert_same(file_cells(fresh, key), cells)


def test_context_manager_and_use_after_close(tmp_path: Path) -> None:
    cells = ChunkCells(np.array([[0, 0, 0]], np.int32), np.array([1], np.int32))
    with ChunkIO(FileChunkStore(tmp_path), CS, num_load_threads=4, num_save_threads=2) as io:
        io.submit_save((0, 0, 0), cells)
        io.request_load((0, 0, 0), 1.0)
        io.request_load((5, 5, 5), 1.0)
    assert io_threads() == []
    with pytest.raises(RuntimeError, match="closed"):
        io.submit_save((0, 0, 0), cells)
    with pytest.raises(RuntimeError, match="closed"):
        io.set_aside((0, 0, 0), "stale")
    io.close()
    loads, _ = io.poll()  # results finished before close are still delivered
    assert {r.key for r in loads} <= {(0, 0, 0), (5, 5, 5)}
    assert FileChunkStore(tmp_path).keys() == {(0, 0, 0)}


def test_close_timeout_reports_saves_still_running(make_io: Callable[..., ChunkIO]) -> None:
    io = make_io()
    store = _file_store(io)
    key: Key = (0, 0, 3)
    cells = ChunkCells(np.array([[0, 0, 100]], np.int32), np.array([4], np.int32))
    with store._locked(key):  # the save cannot finish before the timeout
        io.submit_save(key, cells)
        with pytest.raises(UnsavedChunksError, match="still being written") as info:
            io.close(timeout_s=0.0)
        assert info.value.keys == {key}
    for pool in io._save_pools:  # the save goes on in the background and lands
        pool.shutdown(wait=True)
    assert_same(file_cells(store, key), cells)
    assert io_threads() == []


# ---------------------------------------------------------------- several save threads, one key


class _RecordingStore(FileChunkStore):
    """A real file store that records, per key, which thread wrote which snapshot and when
    two threads were inside ``write`` for one key at once (which must never happen)."""

    def __init__(self, root: Path) -> None:
        super().__init__(root)
        self.guard = threading.Lock()
        self.inside: dict[Key, int] = {}
        self.overlaps = 0
        self.written: dict[Key, list[int]] = {}
        self.threads: dict[Key, set[str]] = {}

    def write(self, key: Key, data: bytes, now_ns: int) -> ChunkTimestamp:
        stamp = int(decode_cells(data).logodds[0])  # the snapshot's number (see below)
        with self.guard:
            self.inside[key] = self.inside.get(key, 0) + 1
            self.overlaps += self.inside[key] > 1
            self.written.setdefault(key, []).append(stamp)
            self.threads.setdefault(key, set()).add(threading.current_thread().name)
        try:
            return super().write(key, data, now_ns)
        finally:
            with self.guard:
                self.inside[key] -= 1


def _numbered(key: Key, number: int) -> ChunkCells:
    """A one-cell snapshot of ``key`` whose log-odds is ``number``."""
    lo, _ = CS.chunk_voxel_bounds(key)
    return ChunkCells(np.asarray(lo, np.int32).reshape(1, 3), np.array([number], np.int32))


def test_many_save_threads_one_key_newest_wins_in_order(tmp_path: Path) -> None:
    """Item 4: thousands of saves on one hot key and a few others, four save threads.

    Each key's writes run on one thread, in submission order (the written snapshot numbers
    only grow), never two at once, no worker job crashes, and every file ends as its newest
    snapshot. The first phase gates the hot key's first write on the store's key lock, so
    the queue behind it is long when it resumes (the case the old ownership flags broke).
    """
    store = _RecordingStore(tmp_path / "map")
    io = ChunkIO(store, CS, num_load_threads=1, num_save_threads=4)
    hot: Key = (0, 0, 0)
    others: list[Key] = [(1, 0, 0), (0, -1, 0), (-3, 2, 1), (5, 5, -5), (2, 2, 2)]
    newest: dict[Key, int] = {}
    number = 0

    def save(key: Key) -> None:
        nonlocal number
        number += 1
        newest[key] = number
        io.submit_save(key, _numbered(key, number))

    with store._locked(hot):  # the hot key's first write waits inside the store
        save(hot)
        for _ in range(1500):
            save(hot)
            save(others[number % len(others)])
    for round_ in range(3000):
        save(hot)
        if round_ % 3 == 0:
            save(others[round_ % len(others)])
        if round_ % 500 == 499:
            assert io.flush(timeout_s=WAIT_S)
            assert io.poll() == ([], [])  # raises if a worker job crashed
    assert io.flush(timeout_s=WAIT_S)
    assert io.poll() == ([], [])
    io.close()
    assert store.overlaps == 0
    for key, numbers in store.written.items():
        assert numbers == sorted(numbers), f"an older snapshot of {key} was written later"
        assert numbers[-1] == newest[key]
        assert len(store.threads[key]) == 1, f"{key} was written by {store.threads[key]}"
    fresh = FileChunkStore(tmp_path / "map")
    assert fresh.keys() == set(newest)
    for key, last in newest.items():
        assert_same(file_cells(fresh, key), _numbered(key, last))
    s = io.stats()
    assert s.saves_requested == s.saves_completed == number
    assert s.pending_saves == 0


def test_close_gives_up_on_a_hung_write_and_names_the_key(tmp_path: Path) -> None:
    """close() always ends: a write that never returns is reported, the rest is saved."""
    store = FileChunkStore(tmp_path / "map")
    io = ChunkIO(store, CS, num_save_threads=2)
    hung: Key = (0, 0, 0)
    fine = [
        k
        for k in ((1, 0, 0), (2, 0, 0), (3, 0, 0), (4, 0, 0))
        if io._shard(k) is not io._shard(hung)
    ]
    assert fine
    with store._locked(hung):
        io.submit_save(hung, _numbered(hung, 1))
        for i, key in enumerate(fine):
            io.submit_save(key, _numbered(key, i + 2))
        with pytest.raises(UnsavedChunksError, match=r"\(0, 0, 0\): still being written") as info:
            io.close(stall_timeout_s=0.5)
        assert info.value.keys == {hung}
        for i, key in enumerate(fine):  # the other shard's saves landed
            assert_same(file_cells(store, key), _numbered(key, i + 2))
    for pool in io._save_pools:  # released: the hung write lands in the background
        pool.shutdown(wait=True)
    assert_same(file_cells(store, hung), _numbered(hung, 1))
