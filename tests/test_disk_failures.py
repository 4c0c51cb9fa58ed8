"""A rolling map on a disk that fills up or turns read-only (SPEC A9, A10, D3, D17).

Real tmpfs mounts (root with CAP_SYS_ADMIN; skipped otherwise): a small tmpfs filled to the
last page by a filler file stands for a full disk, ``mount -o remount,ro`` for a disk that
turns read-only. Mapping must go on, failures must be counted, chunks whose save failed
must stay in memory and be served from there, files already on disk must stay intact, and
``close()`` must name what could not be saved. After the disk is repaired (remounted
bigger or writable) a flush writes everything.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.chunk_io import UnsavedChunksError
from rolling_bonxai.errors import StorageError
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.rolling_map import RollingOccupancyMap
from rolling_bonxai.storage.filesystem import FileChunkStore
from tests.conftest import fill_tmpfs, mount, mounted_tmpfs, ring_scan, rolling_params

Key = tuple[int, int, int]
Cells = dict[tuple[int, int, int], int]

TMPFS_SIZE = "256k"
WAIT_S = 30.0
HOME_X = 0.0
AWAY_X = 8.0  # chunk 5: home's chunks -1..1 are all evicted (radius 1)
REASONS = {"full": "disk full", "read-only": "read-only"}


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A fresh tmpfs of ``TMPFS_SIZE``, unmounted afterwards whatever happened."""
    with mounted_tmpfs(tmp_path, TMPFS_SIZE, "mnt") as mnt:
        yield mnt


def _break(mode: str, mnt: Path) -> None:
    if mode == "full":
        fill_tmpfs(mnt)
    else:
        mount("-o", "remount,ro", str(mnt))


def _repair(mode: str, mnt: Path) -> None:
    if mode == "full":
        mount("-o", "remount,size=64m", str(mnt))
    else:
        mount("-o", "remount,rw", str(mnt))


def _as_dict(voxels: np.ndarray, values: np.ndarray) -> Cells:
    return {(int(v[0]), int(v[1]), int(v[2])): int(x) for v, x in zip(voxels, values, strict=True)}


def _map_ring(rm: RollingOccupancyMap, x: float, seed: int) -> None:
    origin = np.array([x, 0.05, 0.05])
    rm.insert_point_cloud(ring_scan(origin, 1.2, seed=seed), origin)


def _move(rm: RollingOccupancyMap, x: float) -> None:
    rm.insert_point_cloud(np.zeros((0, 3)), (x, 0.05, 0.05))


def _drive(rm: RollingOccupancyMap, start: float, stop: float, *, mapping: bool) -> None:
    step = 0.4 if stop > start else -0.4
    for i, x in enumerate(np.arange(start, stop + step / 2, step)):
        if mapping:
            _map_ring(rm, float(x), seed=100 + i)
        else:
            _move(rm, float(x))


def _wait_for_failed_saves(rm: RollingOccupancyMap, x: float) -> None:
    """Saves run on a worker; keep mapping (empty clouds) until the failures are polled."""
    deadline = time.monotonic() + WAIT_S
    while True:
        stats = rm.stats()
        if stats.failed_saves and not stats.pending_saves and not stats.evicting_chunks:
            return
        assert time.monotonic() < deadline, f"no failed save reported: {stats}"
        _move(rm, x)
        time.sleep(0.01)


def _chunk_path(root: Path, key: Key) -> Path:
    name = FileChunkStore.key_name(key)
    return root / name / f"{name}.chunk"


def _files(store: FileChunkStore) -> dict[Key, bytes]:
    return {key: store.chunk_path(key).read_bytes() for key in sorted(store.keys())}


def _saved_home(rm: RollingOccupancyMap) -> tuple[dict[Key, bytes], dict[Key, Cells]]:
    """Map home and flush it to disk, then map it again so it is dirty; returns the files
    on disk and the home chunks' cells now in memory (newer than the files)."""
    for seed in range(3):
        _map_ring(rm, HOME_X, seed)
    assert rm.flush(timeout_s=WAIT_S)
    assert isinstance(rm.store, FileChunkStore)
    on_disk = _files(rm.store)
    assert on_disk
    _map_ring(rm, HOME_X, seed=50)
    dirty = rm.dirty_chunks()
    assert dirty
    home = {key: _as_dict(*rm.chunk_cells(key)) for key in dirty}
    return on_disk, home


@pytest.mark.parametrize("mode", sorted(REASONS))
def test_broken_disk_keeps_mapping_reports_and_close_names_unsaved_chunks(
    tmpfs: Path, mode: str
) -> None:
    root = tmpfs / "map"
    rm = RollingOccupancyMap(rolling_params(root))
    closed = False
    try:
        on_disk, home = _saved_home(rm)
        home_dirty = sorted(home)
        _break(mode, tmpfs)

        _drive(rm, HOME_X, AWAY_X, mapping=False)  # home chunks evicted: their saves fail
        _drive(rm, AWAY_X, AWAY_X + 2.0, mapping=True)  # no exception: mapping goes on
        _wait_for_failed_saves(rm, AWAY_X + 2.0)
        stats = rm.stats()
        assert stats.failed_saves > 0
        assert stats.io is not None and stats.io.saves_failed > 0
        assert stats.unsaved_chunks > 0
        # Queries still answer for the chunks in memory (the rings around AWAY_X + 2).
        occupied = rm.occupied_voxels()
        assert occupied.shape[0] > 100
        assert rm.is_occupied((occupied + 0.5) * rm.resolution).all()

        # Coming home: chunks whose save failed come back from memory, unchanged.
        _drive(rm, AWAY_X + 2.0, HOME_X, mapping=False)
        assert rm.wait_for_loads(timeout_s=WAIT_S)
        assert set(home_dirty) <= set(rm.active_chunks())
        for key in home_dirty:
            assert _as_dict(*rm.chunk_cells(key)) == home[key], key
        io = rm.stats().io
        assert io is not None and io.loads_from_memory >= len(home_dirty)

        closed = True
        with pytest.raises(UnsavedChunksError) as info:
            rm.close()
    finally:
        if not closed:
            with contextlib.suppress(StorageError):
                rm.close()
    error = info.value
    assert isinstance(error, StorageError)
    assert set(home_dirty) <= error.keys
    message = str(error)
    assert str(root) in message and REASONS[mode] in message
    assert str(sorted(error.keys)[0]) in message

    # Nothing already on disk was touched: same bytes, passes the integrity check, decodes.
    for key, data in on_disk.items():
        assert _chunk_path(root, key).read_bytes() == data, key
    _repair(mode, tmpfs)
    store = FileChunkStore(root)
    assert set(store.keys()) == set(on_disk)
    for key, data in on_disk.items():
        assert store.read(key, time.time_ns()) == data
        decode_cells(data)


@pytest.mark.parametrize("mode", sorted(REASONS))
def test_after_the_disk_is_repaired_a_flush_writes_every_chunk(tmpfs: Path, mode: str) -> None:
    root = tmpfs / "map"
    with RollingOccupancyMap(rolling_params(root)) as rm:
        _, home = _saved_home(rm)
        expected = _as_dict(*rm.cells())  # every cell lives in the home chunks so far
        _break(mode, tmpfs)
        _drive(rm, HOME_X, AWAY_X, mapping=False)  # home chunks evicted, their saves fail
        for seed in range(2):
            _map_ring(rm, AWAY_X, seed)
        _wait_for_failed_saves(rm, AWAY_X)
        assert rm.stats().unsaved_chunks >= len(home)
        assert not rm.flush(timeout_s=WAIT_S)  # still broken: reported, not raised
        expected.update(_as_dict(*rm.cells()))

        _repair(mode, tmpfs)
        assert rm.flush(timeout_s=WAIT_S)  # retries the failed saves
        stats = rm.stats()
        assert stats.unsaved_chunks == 0 and stats.pending_saves == 0
    # Every chunk landed: the files hold exactly the cells the map had.
    store = FileChunkStore(root)
    on_disk: Cells = {}
    for key in sorted(store.keys()):
        decoded = decode_cells(store.read(key, time.time_ns()))
        on_disk.update(_as_dict(decoded.voxels, decoded.logodds))
    assert on_disk == expected
    assert set(home) <= set(store.keys())


def test_read_only_folder_is_refused_with_its_path(tmpfs: Path) -> None:
    root = tmpfs / "map"
    with RollingOccupancyMap(rolling_params(root)) as rm:
        _map_ring(rm, HOME_X, seed=0)
    saved = _files(FileChunkStore(root))
    assert saved
    mount("-o", "remount,ro", str(tmpfs))
    with pytest.raises(StorageError) as info:
        RollingOccupancyMap(rolling_params(root))
    assert str(root) in str(info.value) and "read-only" in str(info.value)
    for key, data in saved.items():  # and it left the map alone
        assert _chunk_path(root, key).read_bytes() == data
