"""The save backlog bound: nice-19 savers plus an urgent saver, on real files and threads.

The shard savers may not run for a while (mapping keeps every core busy); here a real file
store makes their writes wait on an event, which stands for that starvation without timing.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.chunk_io import (
    DEFAULT_SAVE_BACKLOG_LIMIT_BYTES,
    URGENT_SAVER_NAME,
    ChunkCells,
    ChunkIO,
    UnsavedChunksError,
)
from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.grid.voxel_grid import VoxelGrid
from rolling_bonxai.rolling_map import RollingOccupancyMap
from rolling_bonxai.storage.filesystem import FileChunkStore
from rolling_bonxai.types import ChunkKey
from tests.conftest import fill_tmpfs, mounted_tmpfs, ring_scan, rolling_params
from tests.test_chunk_io import CS, WAIT_S, assert_same, file_cells, io_threads

CELLS = 64
SNAPSHOT_BYTES = CELLS * (3 * 4 + 4)  # (K, 3) int32 voxels + (K,) int32 log-odds


def numbered(key: ChunkKey, number: int, cells: int = CELLS) -> ChunkCells:
    """A snapshot of ``key`` with ``cells`` cells whose log-odds all equal ``number``."""
    lo, _ = CS.chunk_voxel_bounds(key)
    n = CS.voxels_per_chunk
    flat = np.arange(cells)
    local = np.stack([flat // (n * n), (flat // n) % n, flat % n], axis=1)
    voxels = (local + lo).astype(np.int32)
    return ChunkCells(voxels, np.full(cells, number, np.int32))


class GatedStore(FileChunkStore):
    """A real file store whose writes on shard threads wait until ``gate`` is set.

    It records every finished write as (thread name, key, snapshot number), and counts the
    times two threads were inside ``write`` for one key at once (which must never happen).
    """

    def __init__(self, root: Path, gate: threading.Event) -> None:
        super().__init__(root)
        self.gate = gate
        self.shard_waiting = threading.Event()  # a shard thread is held at the gate
        self.guard = threading.Lock()
        self.inside: dict[ChunkKey, int] = {}
        self.overlaps = 0
        self.log: list[tuple[str, ChunkKey, int]] = []
        self.niceness: dict[str, int] = {}  # thread name -> its nice value when it worked

    def _note_niceness(self) -> None:
        nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        with self.guard:
            self.niceness[threading.current_thread().name] = nice

    def read(self, key: ChunkKey, now_ns: int) -> bytes:
        self._note_niceness()
        return super().read(key, now_ns)

    def write(self, key: ChunkKey, data: bytes, now_ns: int) -> ChunkTimestamp:
        number = int(decode_cells(data).logodds[0])
        name = threading.current_thread().name
        self._note_niceness()
        with self.guard:
            self.inside[key] = self.inside.get(key, 0) + 1
            self.overlaps += self.inside[key] > 1
        try:
            if name != URGENT_SAVER_NAME:
                self.shard_waiting.set()
                if not self.gate.wait(WAIT_S):  # hang guard: fails the save, never passes
                    raise RuntimeError("the test never opened the gate")
            stamp = super().write(key, data, now_ns)
            with self.guard:
                self.log.append((name, key, number))
            return stamp
        finally:
            with self.guard:
                self.inside[key] -= 1

    def numbers(self, key: ChunkKey) -> list[int]:
        with self.guard:
            return [n for _, k, n in self.log if k == key]


def wait_until(condition: Callable[[], bool]) -> None:
    """Wait for another thread's progress; the deadline is a hang guard, not a threshold."""
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, "the I/O threads made no progress"
        time.sleep(0.005)


def test_backlog_over_the_bound_is_drained_by_the_urgent_saver(tmp_path: Path) -> None:
    """The shard thread is stuck in a write; the urgent saver writes the oldest waiting keys
    until the backlog is under the bound, then stops; per-key order holds throughout."""
    gate = threading.Event()
    store = GatedStore(tmp_path / "map", gate)
    bound = 5 * SNAPSHOT_BYTES // 2  # two and a half snapshots
    io = ChunkIO(store, CS, num_load_threads=1, num_save_threads=1, max_save_backlog_bytes=bound)
    keys: list[ChunkKey] = [(i, 0, 0) for i in range(6)]
    k0, k1, k2, k3, k4, k5 = keys
    io.submit_save(k0, numbered(k0, 1))
    assert store.shard_waiting.wait(WAIT_S)  # the only shard thread now holds k0
    assert io.stats().save_backlog_bytes == SNAPSHOT_BYTES
    assert not any(t.name == URGENT_SAVER_NAME for t in threading.enumerate())  # not needed
    newest = {k0: 1}
    for number, key in enumerate([k1, k2, k1, k3, k4, k5], start=2):  # k1 twice
        io.submit_save(key, numbered(key, number))
        newest[key] = number

    # Memory falls to the bound: k0 (being written) and the newest key, k5, are left.
    wait_until(lambda: io.stats().save_backlog_bytes <= bound)
    s = io.stats()
    assert s.save_backlog_bytes == 2 * SNAPSHOT_BYTES
    assert bound < s.peak_save_backlog_bytes <= 7 * SNAPSHOT_BYTES
    assert io.pending_saves() == {k0, k5}
    with store.guard:
        urgent = [(k, n) for name, k, n in store.log if name == URGENT_SAVER_NAME]
        assert len(urgent) == len(store.log)  # the shard thread wrote nothing yet
    first_seen = list(dict.fromkeys(k for k, _ in urgent))
    assert first_seen == [k1, k2, k3, k4]  # oldest first
    assert s.urgent_saves == len(urgent) and 4 <= len(urgent) <= 5
    assert store.numbers(k1)[-1] == newest[k1]  # k1's second snapshot replaced its first
    assert_same(file_cells(store, k1), numbered(k1, newest[k1]))
    assert io.snapshot(k5) is not None  # a load of k5 would be served from memory

    gate.set()  # the shard thread runs again and writes what is left
    assert io.flush(timeout_s=WAIT_S)
    assert io.poll() == ([], [])
    assert io.request_load(k1, 1.0) and io.wait_for_loads(timeout_s=WAIT_S)  # from disk
    loads, _ = io.poll()
    assert [r.source for r in loads] == ["disk"]
    if sys.platform.startswith("linux"):  # savers at 19; loaders and the urgent one at 5
        base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        by_kind = {
            name.rsplit("_", 1)[0]: nice
            for name, nice in store.niceness.items()
            if name.startswith("rolling-bonxai-")  # not this test's own reads
        }
        assert by_kind == {
            "rolling-bonxai-save-0": max(19, base),
            URGENT_SAVER_NAME: max(5, base),
            "rolling-bonxai-load": max(5, base),
        }
    io.close()
    assert store.overlaps == 0
    for key, last in newest.items():
        numbers = store.numbers(key)
        assert numbers == sorted(numbers), f"an older snapshot of {key} was written later"
        assert numbers[-1] == last
        assert_same(file_cells(store, key), numbered(key, last))
    with store.guard:
        by_shard = {k for name, k, _ in store.log if name != URGENT_SAVER_NAME}
    assert by_shard == {k0, k5}
    s = io.stats()
    assert s.saves_requested == s.saves_completed == 7 and s.saves_failed == 0
    assert s.save_backlog_bytes == 0 and s.pending_saves == 0
    assert io_threads() == []  # close() stopped the urgent saver too


def test_a_hot_key_holds_at_most_the_snapshot_being_written_and_the_newest(
    tmp_path: Path,
) -> None:
    """Saves of a key whose write is stuck (its claimant cannot run) replace each other while
    they wait, so the key's memory stays bounded too; the newest one is written next."""
    gate = threading.Event()
    store = GatedStore(tmp_path / "map", gate)
    io = ChunkIO(store, CS, num_save_threads=1)
    key: ChunkKey = (4, 0, 0)
    io.submit_save(key, numbered(key, 1))
    assert store.shard_waiting.wait(WAIT_S)
    for number in range(2, 101):
        io.submit_save(key, numbered(key, number))
        assert io.stats().save_backlog_bytes == 2 * SNAPSHOT_BYTES
        assert_same(io.snapshot(key), numbered(key, number))  # loads get the newest
    gate.set()
    assert io.flush(timeout_s=WAIT_S)
    io.close()
    assert store.numbers(key) == [1, 100]
    s = io.stats()
    assert s.saves_requested == s.saves_completed == 100
    assert s.save_backlog_bytes == 0 and s.peak_save_backlog_bytes == 2 * SNAPSHOT_BYTES
    assert_same(file_cells(FileChunkStore(tmp_path / "map"), key), numbered(key, 100))


def test_block_copies_count_at_their_size_until_written(tmp_path: Path) -> None:
    """An eviction's block copies count at their size; the saver encodes them as they are
    (no cells are made), and they stop counting once written."""
    gate = threading.Event()
    store = GatedStore(tmp_path / "map", gate)
    io = ChunkIO(store, CS, num_save_threads=1)
    key: ChunkKey = (1, -2, 0)
    eager = numbered(key, 7, cells=500)
    grid = VoxelGrid()
    grid.set_cells(eager.voxels, eager.logodds)
    lo, hi = CS.chunk_voxel_bounds(key)
    lazy = ChunkCells.from_blocks(grid.copy_box(lo, hi), lo, hi)
    copies = lazy.nbytes
    io.submit_save(key, lazy)
    assert store.shard_waiting.wait(WAIT_S)  # encoded, held at the gate
    assert io.stats().save_backlog_bytes == lazy.nbytes == copies != eager.nbytes
    io.submit_save(key, eager)  # queued behind the write in progress
    assert io.stats().save_backlog_bytes == copies + eager.nbytes
    gate.set()
    assert io.flush(timeout_s=WAIT_S)
    assert io.stats().save_backlog_bytes == 0 and io.stats().urgent_saves == 0
    io.close()
    assert store.numbers(key) == [7, 7]


def test_one_key_never_runs_on_two_threads_under_contention(tmp_path: Path) -> None:
    """The bound is one small snapshot, so the urgent saver keeps taking waiting keys while
    two shard threads drain theirs. Each key's writes stay in order and one at a time, and
    nothing is lost. The shard threads are held until the urgent saver wrote once, so both
    kinds of thread certainly write; a flush every few saves lets them race for the keys
    (without the claims they would drain one key's list at once: overlaps, lost ops)."""
    urgent_wrote = threading.Event()

    class FirstUrgentStore(GatedStore):
        def write(self, key: ChunkKey, data: bytes, now_ns: int) -> ChunkTimestamp:
            stamp = super().write(key, data, now_ns)
            if threading.current_thread().name == URGENT_SAVER_NAME:
                urgent_wrote.set()  # opens the gate of the shard threads
            return stamp

    cells = 4
    store = FirstUrgentStore(tmp_path / "map", urgent_wrote)
    io = ChunkIO(
        store,
        CS,
        num_load_threads=1,
        num_save_threads=2,
        max_save_backlog_bytes=numbered((0, 0, 0), 0, cells).nbytes,
    )
    keys: list[ChunkKey] = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (-2, 3, 1)]
    newest: dict[ChunkKey, int] = {keys[0]: 1}
    io.submit_save(keys[0], numbered(keys[0], 1, cells))  # at the bound, not over it
    assert store.shard_waiting.wait(WAIT_S)  # a shard thread holds key 0 at the gate
    for number in range(2, 2001):
        key = keys[number % len(keys)] if number % 3 else keys[0]  # key 0 is hot
        io.submit_save(key, numbered(key, number, cells))
        newest[key] = number
        if number % 5 == 0:  # the savers and the urgent one work at once while we wait
            assert io.flush(timeout_s=WAIT_S)
            assert io.poll() == ([], [])  # raises if a job crashed
    assert io.flush(timeout_s=WAIT_S)
    assert io.poll() == ([], [])
    s = io.stats()
    io.close()
    assert store.overlaps == 0
    for key, last in newest.items():
        numbers = store.numbers(key)
        assert numbers == sorted(numbers), f"an older snapshot of {key} was written later"
        assert numbers[-1] == last
    with store.guard:
        names = {name for name, _, _ in store.log}
    assert URGENT_SAVER_NAME in names and names - {URGENT_SAVER_NAME}  # both kinds wrote
    assert s.urgent_saves >= 1
    assert s.saves_requested == s.saves_completed == 2000 and s.saves_failed == 0
    assert s.save_backlog_bytes == 0 and s.pending_saves == 0
    fresh = FileChunkStore(tmp_path / "map")
    assert fresh.keys() == set(keys)
    for key, last in newest.items():
        assert_same(file_cells(fresh, key), numbered(key, last, cells))


def test_a_failed_save_is_not_retried_by_the_urgent_saver(tmp_path: Path) -> None:
    """A failed snapshot stays counted (it holds memory) and keeps the backlog over the
    bound, but the urgent saver does not spin on it: it writes the other keys, and the
    failed one is written again only when retried."""
    gate = threading.Event()
    gate.set()
    bad: ChunkKey = (3, 3, 3)
    fail = threading.Event()
    fail.set()
    attempts: list[ChunkKey] = []

    class FailingStore(GatedStore):
        def write(self, key: ChunkKey, data: bytes, now_ns: int) -> ChunkTimestamp:
            attempts.append(key)
            if key == bad and fail.is_set():
                raise OSError(28, "No space left on device")
            return super().write(key, data, now_ns)

    store = FailingStore(tmp_path / "map", gate)
    io = ChunkIO(store, CS, num_save_threads=1, max_save_backlog_bytes=SNAPSHOT_BYTES // 2)
    io.submit_save(bad, numbered(bad, 1))
    assert io.flush(timeout_s=WAIT_S) is False
    _, failures = io.poll()
    assert [f.key for f in failures] == [bad]
    others: list[ChunkKey] = [(i, 1, 0) for i in range(8)]
    for number, key in enumerate(others, start=2):
        io.submit_save(key, numbered(key, number))
    assert io.flush(timeout_s=WAIT_S) is False  # only the failed key is left
    s = io.stats()
    assert attempts.count(bad) == 1 and s.saves_failed == 1
    assert s.save_backlog_bytes == SNAPSHOT_BYTES and s.unsaved_saves == 1
    assert io.unsaved_keys() == {bad}
    fail.clear()
    assert io.retry_failed_saves() == 1
    assert io.flush(timeout_s=WAIT_S)
    io.close()
    assert attempts.count(bad) == 2 and store.numbers(bad) == [1]
    for number, key in enumerate(others, start=2):
        assert store.numbers(key) == [number]
    assert io.stats().save_backlog_bytes == 0


def test_the_urgent_saver_skips_jobs_queued_before_a_failure(tmp_path: Path) -> None:
    """A save queued behind a write that then fails waits for a retry, as on the shard:
    the urgent saver, finding that save's job later, skips it."""
    bad, urgent_key, other = (0, 0, 7), (1, 0, 7), (2, 0, 7)
    gates = {bad: threading.Event(), urgent_key: threading.Event()}
    inside = {bad: threading.Event(), urgent_key: threading.Event()}
    attempts: list[ChunkKey] = []

    class KeyGatedStore(FileChunkStore):
        def write(self, key: ChunkKey, data: bytes, now_ns: int) -> ChunkTimestamp:
            attempts.append(key)
            if key in gates:
                inside[key].set()
                if not gates[key].wait(WAIT_S):
                    raise RuntimeError("the test never opened the gate")
            if key == bad:
                raise OSError(28, "No space left on device")
            return super().write(key, data, now_ns)

    store = KeyGatedStore(tmp_path / "map")
    bound = 3 * SNAPSHOT_BYTES // 2
    io = ChunkIO(store, CS, num_save_threads=1, max_save_backlog_bytes=bound)
    io.submit_save(bad, numbered(bad, 1))  # under the bound: the shard thread takes it
    assert inside[bad].wait(WAIT_S)
    io.submit_save(urgent_key, numbered(urgent_key, 2))  # over it: the urgent saver
    assert inside[urgent_key].wait(WAIT_S)
    io.submit_save(other, numbered(other, 3))  # queued: keeps the next job in the list
    io.submit_save(bad, numbered(bad, 4))  # queued behind the write that will fail
    gates[bad].set()
    wait_until(lambda: io.stats().saves_failed == 1)
    gates[urgent_key].set()  # the urgent saver goes on: other, then bad's second job
    assert io.flush(timeout_s=WAIT_S) is False
    assert attempts.count(bad) == 1  # not run again: it waits for a retry
    assert io.unsaved_keys() == {bad}
    assert store.contains(urgent_key) and store.contains(other)
    s = io.stats()
    assert s.save_backlog_bytes == 2 * SNAPSHOT_BYTES  # both snapshots of bad are held
    assert s.urgent_saves >= 1
    with pytest.raises(UnsavedChunksError, match=r"\(0, 0, 7\): \[Errno 28\] No space left"):
        io.close()
    assert attempts.count(bad) == 2  # close() gave it one more attempt, with the newest


def test_bound_validation(tmp_path: Path) -> None:
    store = FileChunkStore(tmp_path / "v")
    for bad in (-1, True, 1.5, "64MiB"):
        with pytest.raises(ValueError, match=r"max_save_backlog_bytes must be an integer >= 0"):
            ChunkIO(store, CS, max_save_backlog_bytes=bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match=r"save_backlog_limit_bytes must be an integer >= 0"):
            ChunkIO(store, CS, save_backlog_limit_bytes=bad)  # type: ignore[arg-type]
    for bad_stall in (0, -1.0, "5"):
        with pytest.raises(ValueError, match=r"save_stall_timeout_s must be a number > 0"):
            ChunkIO(store, CS, save_stall_timeout_s=bad_stall)  # type: ignore[arg-type]
    store.close()


class HeldStore(FileChunkStore):
    """A real file store whose every write, on any thread, waits until ``gate`` is set: a disk
    slower than the evictions, without timing. Counts the writes that finished."""

    def __init__(self, root: Path, gate: threading.Event) -> None:
        super().__init__(root)
        self.gate = gate
        self.entered = threading.Event()  # a write waits at the gate
        self.finished = 0
        self._count_lock = threading.Lock()  # the shard saver and the urgent one both write

    def write(self, key: ChunkKey, data: bytes, now_ns: int) -> ChunkTimestamp:
        self.entered.set()
        if not self.gate.wait(WAIT_S):  # hang guard: fails the save, never passes
            raise RuntimeError("the test never opened the gate")
        stamp = super().write(key, data, now_ns)
        with self._count_lock:
            self.finished += 1
        return stamp


def submit_in_thread(
    io: ChunkIO, key: ChunkKey, cells: ChunkCells
) -> tuple[threading.Event, list[int]]:
    """``io.submit_save`` on a thread of its own (it may wait); returns (returned, writes
    finished when it returned)."""
    returned = threading.Event()
    finished: list[int] = []
    store = io._store
    assert isinstance(store, HeldStore)

    def submit() -> None:
        io.submit_save(key, cells)
        finished.append(store.finished)
        returned.set()

    threading.Thread(target=submit, daemon=True).start()
    return returned, finished


def test_a_save_past_the_hard_limit_waits_for_a_write_to_finish(tmp_path: Path) -> None:
    """Memory is bounded when the disk is slower than the evictions: a save that brings the
    backlog over ``save_backlog_limit_bytes`` returns only once a write made room."""
    gate = threading.Event()
    store = HeldStore(tmp_path / "map", gate)
    limit = 2 * SNAPSHOT_BYTES
    io = ChunkIO(store, CS, max_save_backlog_bytes=0, save_backlog_limit_bytes=limit)
    k0, k1, k2 = (0, 0, 3), (1, 0, 3), (2, 0, 3)
    io.submit_save(k0, numbered(k0, 1))
    io.submit_save(k1, numbered(k1, 2))  # at the limit, not over it: no wait
    assert store.entered.wait(WAIT_S) and io.stats().save_waits == 0
    returned, finished = submit_in_thread(io, k2, numbered(k2, 3))
    # The gate is shut, so no write can finish and the third save must still be waiting.
    assert not returned.wait(0.5)
    assert io.stats().save_waits == 0  # counted once the wait ends
    gate.set()
    assert returned.wait(WAIT_S)
    assert finished[0] >= 1  # it returned after a write, not before
    io.close()
    s = io.stats()
    assert s.save_waits == 1 and s.save_wait_seconds > 0
    for key, number in ((k0, 1), (k1, 2), (k2, 3)):
        assert_same(file_cells(store, key), numbered(key, number))


def test_a_flush_s_save_still_waits_for_room_but_is_neither_warned_of_nor_counted(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A flush or a close waits for every save anyway: its saves past the hard limit still
    wait for a write (memory stays bounded), but ``save_waits`` and the warning are for the
    waits that slow mapping."""
    gate = threading.Event()
    store = HeldStore(tmp_path / "map", gate)
    io = ChunkIO(store, CS, max_save_backlog_bytes=0, save_backlog_limit_bytes=SNAPSHOT_BYTES)
    k0, k1 = (0, 0, 6), (1, 0, 6)
    with caplog.at_level("WARNING", logger="rolling_bonxai.chunk_io"), io.flushing():
        io.submit_save(k0, numbered(k0, 1))  # at the limit: no wait
        assert store.entered.wait(WAIT_S)
        returned, finished = submit_in_thread(io, k1, numbered(k1, 2))
        assert not returned.wait(0.5)  # over it, and no write can finish: it waits
        gate.set()
        assert returned.wait(WAIT_S) and finished[0] >= 1
    io.close()
    s = io.stats()
    assert s.save_waits == 0 and s.save_wait_seconds == 0.0
    assert "cannot keep up" not in caplog.text
    for key, number in ((k0, 1), (k1, 2)):
        assert_same(file_cells(store, key), numbered(key, number))


def test_a_map_s_flush_and_close_are_not_counted_as_mapping_waits(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """With a hard limit of 0 every save waits for its write. A map that never left its
    chunks waited for none while mapping; its flush and close wait for every chunk, which
    neither says that saves cannot keep up with evictions nor counts as a mapping wait (a
    replay's summary would blame the disk for a slow mapping)."""
    params = rolling_params(
        tmp_path / "map",
        overrides={
            "rolling.asyncio.save_backlog_limit_mib": 0,
            "rolling.asyncio.max_save_backlog_mib": 0,
        },
    )
    origin = np.array([0.0, 0.05, 0.05])
    with caplog.at_level("WARNING", logger="rolling_bonxai.chunk_io"):
        rm = RollingOccupancyMap(params)
        for _ in range(3):
            rm.insert_point_cloud(ring_scan(origin, 1.2), origin)
        dirty = rm.dirty_chunks()
        assert len(dirty) > 1
        assert rm.flush()
        io = rm.stats().io
        assert io is not None and io.saves_completed == len(dirty) and io.save_waits == 0
        rm.insert_point_cloud(ring_scan(origin, 1.5), origin)  # dirty again
        rm.close()
    io = rm.stats().io
    assert io is not None and io.saves_completed > len(dirty) and io.save_waits == 0
    assert "cannot keep up" not in caplog.text


def test_a_disk_on_which_no_save_finishes_is_not_waited_for_again(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A hung disk must not stop the mapping: the wait ends after the stall timeout with a
    warning, and later saves do not wait until a write finishes again."""
    gate = threading.Event()
    store = HeldStore(tmp_path / "map", gate)
    stall_s = 0.3
    io = ChunkIO(
        store,
        CS,
        max_save_backlog_bytes=0,
        save_backlog_limit_bytes=SNAPSHOT_BYTES,
        save_stall_timeout_s=stall_s,
    )
    keys: list[ChunkKey] = [(i, 0, 4) for i in range(4)]
    io.submit_save(keys[0], numbered(keys[0], 0))
    with caplog.at_level("WARNING", logger="rolling_bonxai.chunk_io"):
        io.submit_save(keys[1], numbered(keys[1], 1))  # over the limit; nothing finishes
    s = io.stats()
    assert s.save_waits == 1 and s.save_wait_seconds >= stall_s
    assert "no chunk save finished for 0.3 s" in caplog.text
    io.submit_save(keys[2], numbered(keys[2], 2))  # still stalled: no second wait
    assert io.stats().save_waits == 1
    gate.set()  # the disk comes back: every save lands
    io.close()
    assert store.finished == 3


def test_failed_saves_do_not_make_later_saves_wait(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Snapshots whose write failed (here a real full tmpfs) stay in memory for a retry, and
    only a retry drains them: they do not count against the hard limit, or a full disk would
    stop the mapping until the stall timeout, on every save."""
    with mounted_tmpfs(tmp_path, "256k", "mnt") as mnt:
        store = FileChunkStore(mnt / "map")
        fill_tmpfs(mnt)
        io = ChunkIO(
            store,
            CS,
            max_save_backlog_bytes=0,
            save_backlog_limit_bytes=SNAPSHOT_BYTES,
            save_stall_timeout_s=10.0,  # far longer than a write takes to fail
        )
        keys: list[ChunkKey] = [(i, 0, 5) for i in range(4)]
        with caplog.at_level("WARNING", logger="rolling_bonxai.chunk_io"):
            for number, key in enumerate(keys):
                io.submit_save(key, numbered(key, number))  # returns once the others failed
        assert "no chunk save finished" not in caplog.text  # no wait ran into the timeout
        wait_until(lambda: io.stats().saves_failed == len(keys))
        assert io.unsaved_keys() == set(keys)
        assert io.stats().save_backlog_bytes == len(keys) * SNAPSHOT_BYTES  # all held
        with pytest.raises(UnsavedChunksError, match="No space left"):
            io.close()


def test_the_parameter_reaches_the_map_s_io(tmp_path: Path) -> None:
    """``rolling.asyncio.max_save_backlog_mib`` is the bound of the map's ChunkIO; with 0
    the map still saves every chunk and nothing stays held once it is closed."""
    params = rolling_params(tmp_path / "map", overrides={"rolling.asyncio.max_save_backlog_mib": 0})
    assert params.rolling.asyncio.max_save_backlog_bytes == 0
    with RollingOccupancyMap(params) as rm:
        assert rm._io is not None and rm._io._max_backlog_bytes == 0
        for x in np.arange(0.0, 6.0, 0.4):
            origin = np.array([float(x), 0.05, 0.05])
            rm.insert_point_cloud(ring_scan(origin, 1.2), origin)
        rm.flush()
        io = rm.stats().io
        assert io is not None and io.saves_completed > 0 and io.save_backlog_bytes == 0
    default = rolling_params(tmp_path / "other")
    assert default.rolling.asyncio.max_save_backlog_bytes == 64 * 2**20
    with RollingOccupancyMap(default) as rm:
        assert rm._io is not None and rm._io._max_backlog_bytes == 64 * 2**20
        assert rm._io._limit_bytes == DEFAULT_SAVE_BACKLOG_LIMIT_BYTES == 256 * 2**20


def test_the_hard_limit_parameter_reaches_the_map_s_io(tmp_path: Path) -> None:
    """``rolling.asyncio.save_backlog_limit_mib`` is the map's hard limit, raised to the
    urgent saver's bound where lower (the map waits only once that saver fell behind)."""
    for limit_mib, bound_mib, expected_mib in ((32, 8, 32), (16, 64, 64), (0, 0, 0)):
        params = rolling_params(
            tmp_path / f"map{limit_mib}_{bound_mib}",
            overrides={
                "rolling.asyncio.save_backlog_limit_mib": limit_mib,
                "rolling.asyncio.max_save_backlog_mib": bound_mib,
            },
        )
        assert params.rolling.asyncio.save_backlog_limit_bytes == expected_mib * 2**20
        with RollingOccupancyMap(params) as rm:
            assert rm._io is not None and rm._io._limit_bytes == expected_mib * 2**20
            if expected_mib == 0:  # every save waits for its write: all on disk at once
                for x in np.arange(0.0, 6.0, 0.4):
                    origin = np.array([float(x), 0.05, 0.05])
                    rm.insert_point_cloud(ring_scan(origin, 1.2), origin)
                io = rm.stats().io
                assert io is not None and io.saves_completed > 0
                assert io.save_waits > 0 and io.save_backlog_bytes == 0
