"""Idle maintenance: the transition work a scan leaves is done between scans, one chunk a step.

Real maps, files and threads. No timing thresholds: waits are hang guards only, and the one
ordering test holds the idle thread inside a chunk's step with an Event.
"""

from __future__ import annotations

import itertools
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
from numpy.typing import NDArray

from rolling_bonxai._idle import THREAD_NAME, IdleWorker
from rolling_bonxai.config import RollingParams, params_from_dict
from rolling_bonxai.errors import StorageError
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.rolling_map import RollingOccupancyMap, UpdateStats, _Integrated
from rolling_bonxai.storage.base import ChunkStore
from rolling_bonxai.types import ChunkKey
from tests.conftest import ring_scan, rolling_params

Cells = dict[tuple[int, int, int], int]
HANG_S = 60.0  # hang guard only: every wait below ends long before on any machine
ORIGIN = np.array([0.0, 0.05, 0.05])


def params(root: Path | None, *, idle: bool = True) -> RollingParams:
    return rolling_params(root, overrides={"rolling.asyncio.idle_maintenance": idle})


def as_dict(voxels: NDArray[np.int32], values: NDArray[np.int32]) -> Cells:
    return {(int(v[0]), int(v[1]), int(v[2])): int(x) for v, x in zip(voxels, values, strict=True)}


def wait_until(condition: Callable[[], bool], what: str) -> None:
    """Poll ``condition`` until it holds; fail (never hang) after ``HANG_S``."""
    deadline = time.monotonic() + HANG_S
    while not condition():
        assert time.monotonic() < deadline, f"still not {what} after {HANG_S:g} s"
        time.sleep(0.002)


def jump(rm: RollingOccupancyMap, x: float) -> UpdateStats:
    return rm.insert_point_cloud(np.zeros((0, 3)), (x, 0.05, 0.05))


def gap_used(rm: RollingOccupancyMap) -> bool:
    """The idle thread took the share of the backlog the last scan left for this gap."""
    return rm._idle_evictions == 0 or rm.stats().evicting_chunks == 0


def idle_threads() -> set[threading.Thread]:
    """Live idle-maintenance threads (of this test's maps and of any other still open)."""
    return {t for t in threading.enumerate() if t.name == THREAD_NAME and t.is_alive()}


@pytest.fixture
def no_thread_left() -> Iterator[None]:
    """The test leaves no idle thread behind (others' maps may still hold theirs)."""
    before = idle_threads()
    yield
    assert idle_threads() <= before


def assert_on_disk(rm: RollingOccupancyMap, chunks: dict[ChunkKey, Cells]) -> None:
    """Every non-empty chunk of ``chunks`` is in the map's store with exactly these cells."""
    store = rm.store
    assert store is not None
    saved = stored_cells(store)
    for key, cells in chunks.items():
        if cells:
            assert saved[key] == cells, key


def stored_cells(store: ChunkStore) -> dict[ChunkKey, Cells]:
    out: dict[ChunkKey, Cells] = {}
    for key in store.keys():  # noqa: SIM118 (a store, not a dict)
        decoded = decode_cells(store.read(key, 0))
        out[key] = as_dict(decoded.voxels, decoded.logodds)
    return out


def test_paced_scans_leave_the_transition_work_to_the_idle_thread(store_root: Path) -> None:
    """Paced scans: each gap takes the next share of the backlog (ceil(waiting / 8), the
    pace the scans themselves would keep), so no scan takes a chunk out itself."""
    with RollingOccupancyMap(params(store_root)) as rm:
        rm.insert_point_cloud(ring_scan(ORIGIN, 1.2), ORIGIN)
        before = {key: as_dict(*rm.chunk_cells(key)) for key in rm.active_chunks()}
        away = jump(rm, 40.0)  # deactivates all 27 chunks; the transition scan takes none
        assert away.transition and away.chunks_evicted == 27
        waiting = [rm.stats().evicting_chunks]
        for i in range(60):
            wait_until(lambda: gap_used(rm), "the gap's share taken")
            waiting.append(rm.stats().evicting_chunks)
            if not waiting[-1]:
                break
            nxt = jump(rm, 40.0 + 0.01 * (i + 1))
            assert not nxt.transition and nxt.chunks_loaded == 0
        shares = [a - b for a, b in itertools.pairwise(waiting)]
        assert shares[:3] == [4, 3, 3]  # ceil(27 / 8), ceil(23 / 8), ceil(20 / 8): kept pace
        assert waiting[-1] == 0
        assert rm.stats().idle_chunks_evicted == 27  # every one by the idle thread
        assert rm.flush(timeout_s=HANG_S)
        assert_on_disk(rm, before)  # the idle thread's saves reached the disk
        assert sum(map(len, before.values())) > 300

        back = jump(rm, 0.0)  # the saved chunks are requested again
        assert back.transition and back.loads_requested > 0 and back.chunks_loaded == 0
        wait_until(lambda: rm.stats().pending_loads == 0, "merged without a scan")
        assert rm.stats().idle_chunks_merged == back.loads_requested
        nxt = jump(rm, 0.01)
        assert nxt.chunks_loaded == 0  # nothing was left to merge
        for key, cells in before.items():
            assert as_dict(*rm.chunk_cells(key)) == cells, key


class GatedMap(RollingOccupancyMap):
    """Holds the idle thread inside its first chunk step once armed; logs who did what."""

    def __init__(self, p: RollingParams) -> None:
        super().__init__(p)
        self.armed = False
        self.entered = threading.Event()
        self.release = threading.Event()
        self.events: list[str] = []

    def _evict_oldest(self) -> None:
        if threading.current_thread().name == THREAD_NAME:
            self.events.append("idle")
            if self.armed:
                self.armed = False
                self.entered.set()
                assert self.release.wait(HANG_S)
        else:
            self.events.append("scan")
        super()._evict_oldest()

    def _integrate(
        self, cloud: NDArray[np.float64], sensor: NDArray[np.float64], range_m: float
    ) -> _Integrated:
        self.events.append("integrate")
        return super()._integrate(cloud, sensor, range_m)

    def _drain_evictions(self, count: int, budget_s: float = float("inf")) -> None:
        super()._drain_evictions(count, budget_s)
        if threading.current_thread().name != THREAD_NAME:
            self.events.append("drained")


def test_an_insert_waits_for_at_most_the_one_chunk_under_way(store_root: Path) -> None:
    rm = GatedMap(params(store_root))
    with rm:
        rm.insert_point_cloud(ring_scan(ORIGIN, 1.2), ORIGIN)
        rm.armed = True
        jump(rm, 40.0)  # 27 chunks to take out: the idle thread starts on the first
        assert rm.entered.wait(HANG_S)
        start = len(rm.events) - 1
        assert rm.events[start:] == ["idle"]
        results: list[UpdateStats] = []
        insert = threading.Thread(target=lambda: results.append(jump(rm, 40.01)))
        insert.start()
        assert rm._idle is not None
        wait_until(lambda: rm._idle is not None and rm._idle.yield_requested, "announced")
        assert "integrate" not in rm.events[start:]  # the insert waits for the chunk...
        rm.release.set()
        insert.join(HANG_S)
        assert not insert.is_alive() and len(results) == 1
        log = rm.events[start:]
        end = log.index("drained")
        # ... and only for it: no second idle chunk before the insert's own steps ended.
        assert log[:2] == ["idle", "integrate"]
        assert set(log[2:end]) <= {"scan"} and len(log[2:end]) >= 1
        wait_until(lambda: gap_used(rm), "the next gap's share taken")
        stats = rm.stats()
        assert stats.idle_chunks_evicted > 1
        assert rm.events.count("idle") == stats.idle_chunks_evicted


def test_idle_maintenance_does_not_change_the_map(tmp_path: Path) -> None:
    """The same scans with and without the idle thread give the same cells, in memory and
    on disk (a straight drive: no chunk comes back, so no result depends on load timing)."""
    results = []
    for idle in (True, False):
        root = tmp_path / f"idle-{idle}"
        with RollingOccupancyMap(params(root, idle=idle)) as rm:
            for i, x in enumerate(np.arange(0.0, 9.0, 0.3)):
                origin = np.array([x, 0.05, 0.05])
                rm.insert_point_cloud(ring_scan(origin, 1.2, n=200, seed=i), origin)
                if idle:  # paced: the idle thread takes its share between scans
                    wait_until(lambda: gap_used(rm), "the gap's share taken")
            assert rm.flush(timeout_s=HANG_S)
            stats = rm.stats()
            assert (stats.idle_chunks_evicted > 0) == idle
            memory = as_dict(*rm.cells())
            store = rm.store
            assert store is not None
            results.append((memory, stored_cells(store), sorted(rm.active_chunks())))
    with_idle, without = results
    assert with_idle == without
    assert len(with_idle[1]) > 20 and sum(map(len, with_idle[1].values())) > 1000


def test_close_with_a_backlog_saves_everything_and_joins_the_thread(
    store_root: Path, no_thread_left: None
) -> None:
    rm = RollingOccupancyMap(params(store_root))
    rm.insert_point_cloud(ring_scan(ORIGIN, 1.2), ORIGIN)
    before = {key: as_dict(*rm.chunk_cells(key)) for key in rm.active_chunks()}
    jump(rm, 40.0)  # 27 chunks to take out; the idle thread is at it while close() comes
    assert rm._idle is not None
    thread = rm._idle.thread
    assert thread is not None and thread.name == THREAD_NAME
    rm.close()
    assert not thread.is_alive()
    assert_on_disk(rm, before)
    with pytest.raises(RuntimeError, match="closed"):
        jump(rm, 0.0)
    assert rm._idle.thread is thread  # a call on a closed map starts nothing


def test_deterministic_mode_and_the_off_switch_have_no_thread(
    store_root: Path, no_thread_left: None
) -> None:
    before = idle_threads()
    for p, deterministic in ((params(store_root), True), (params(None, idle=False), False)):
        with RollingOccupancyMap(p, deterministic=deterministic) as rm:
            rm.insert_point_cloud(ring_scan(ORIGIN, 1.2), ORIGIN)
            jump(rm, 40.0)
            jump(rm, 40.01)
            assert rm._idle is None and idle_threads() <= before
            assert rm.stats().idle_chunks_evicted == 0 == rm.stats().idle_chunks_merged


def test_the_config_switch_reaches_the_map(tmp_path: Path, no_thread_left: None) -> None:
    before = idle_threads()
    p = params_from_dict(
        {
            "rolling": {
                "asyncio": {
                    "idle_maintenance": False,
                    "enable_io": True,
                },
                "storage": {"full_save_folder_path": str(tmp_path / "map")},
            }
        }
    )
    assert p.rolling.asyncio.idle_maintenance is False
    with RollingOccupancyMap(p) as rm:
        jump(rm, 0.0)
        assert rm._idle is None and idle_threads() <= before
    with RollingOccupancyMap(RollingParams()) as rm:  # on by default, started by a scan
        assert rm._idle is not None and rm._idle.thread is None
        jump(rm, 0.0)
        assert rm._idle.thread is not None


class FailingMap(RollingOccupancyMap):
    """Its idle thread's first chunk step fails, as a full disk would."""

    failed = False

    def _evict_oldest(self) -> None:
        if threading.current_thread().name == THREAD_NAME and not self.failed:
            self.failed = True
            raise StorageError("could not queue the save: the disk is full")
        super()._evict_oldest()


def failed_idle_step(store_root: Path) -> tuple[FailingMap, dict[ChunkKey, Cells]]:
    """A map whose idle thread failed its first chunk step after a jump, and the cells of
    the chunks it left behind."""
    rm = FailingMap(params(store_root))
    rm.insert_point_cloud(ring_scan(ORIGIN, 1.2), ORIGIN)
    before = {key: as_dict(*rm.chunk_cells(key)) for key in rm.active_chunks()}
    jump(rm, 40.0)
    wait_until(lambda: rm.failed, "failed")
    return rm, before


def test_an_error_in_the_thread_is_raised_on_the_mapping_thread(
    store_root: Path, no_thread_left: None
) -> None:
    rm, before = failed_idle_step(store_root)
    assert rm._idle is not None
    thread = rm._idle.thread
    assert thread is not None
    thread.join(HANG_S)
    assert not thread.is_alive()
    with pytest.raises(StorageError, match="disk is full") as caught:
        jump(rm, 40.01)
    assert any("idle-maintenance thread" in note for note in caught.value.__notes__)
    jump(rm, 40.02)  # raised once; the work goes on, the thread starts again
    wait_until(lambda: gap_used(rm), "the gap's share taken after the error")
    rm.close()
    assert rm._idle.thread is not None and not rm._idle.thread.is_alive()
    assert_on_disk(rm, before)  # the failed step lost nothing


@pytest.mark.skipif(
    threading.current_thread() is not threading.main_thread(), reason="needs the main thread"
)
def test_ctrl_c_while_an_insert_waits_for_the_idle_chunk_is_held_back(
    store_root: Path, no_thread_left: None, default_sigint: None
) -> None:
    """SIGINT lands while the main thread's insert waits for the idle thread's chunk: the
    insert completes, then KeyboardInterrupt; the map stays sound and saves everything."""
    rm = GatedMap(params(store_root))
    with rm:
        rm.insert_point_cloud(ring_scan(ORIGIN, 1.2), ORIGIN)
        before = {key: as_dict(*rm.chunk_cells(key)) for key in rm.active_chunks()}
        rm.armed = True
        jump(rm, 40.0)
        assert rm.entered.wait(HANG_S)
        assert rm._idle is not None
        idle = rm._idle

        def interrupt() -> None:
            wait_until(lambda: idle.yield_requested, "announced")
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # not a threshold: the release may come at any time
            rm.release.set()

        helper = threading.Thread(target=interrupt)
        helper.start()
        with pytest.raises(KeyboardInterrupt):
            jump(rm, 40.01)
        helper.join(HANG_S)
        assert "drained" in rm.events  # the insert ran to its end before the interrupt
        wait_until(lambda: gap_used(rm), "the gap's share taken after the interrupt")
    assert_on_disk(rm, before)


def test_close_saves_everything_then_raises_an_error_of_the_thread(
    store_root: Path, no_thread_left: None
) -> None:
    rm, before = failed_idle_step(store_root)
    with pytest.raises(StorageError, match="disk is full"):
        rm.close()
    rm.close()  # idempotent, raised once
    assert_on_disk(rm, before)


def test_signal_stop_never_waits_for_the_worker_s_lock() -> None:
    """A map's finalizer may run during interpreter shutdown, when a frozen daemon thread can
    hold the worker's lock: ``signal_stop`` must return at once all the same, and still stop
    the worker."""

    class Owner:
        def step(self) -> Literal["idle"]:
            return "idle"

    owner = Owner()  # the worker holds its step weakly
    worker = IdleWorker(owner.step, poll_s=0.01)
    held, release = threading.Event(), threading.Event()

    def hold_the_lock() -> None:
        with worker._changed:
            held.set()
            release.wait(HANG_S)

    holder = threading.Thread(target=hold_the_lock, daemon=True)
    holder.start()
    assert held.wait(HANG_S)
    returned = threading.Event()

    def stop() -> None:
        worker.signal_stop()
        returned.set()

    threading.Thread(target=stop, daemon=True).start()
    try:
        assert returned.wait(2.0), "signal_stop waited for a lock another thread holds"
        assert worker.yield_requested  # stopped: the thread ends at its next look
    finally:
        release.set()
        holder.join(HANG_S)
