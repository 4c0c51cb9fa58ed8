"""PostgresChunkStore against a real PostgreSQL server (tests/storage/pg_server.py)."""

from __future__ import annotations

import logging
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.errors import ChunkFormatError, StorageError, StoreMismatchError
from rolling_bonxai.grid.bonxai_format import decode_cells, encode_cells
from rolling_bonxai.rolling_map import RollingOccupancyMap
from rolling_bonxai.storage.base import ChunkStore, open_store
from rolling_bonxai.storage.postgres import PostgresChunkStore
from tests.conftest import ring_scan, rolling_params
from tests.storage.pg_server import PgServer

RES = 0.1
CHUNK = 1.6  # 16 voxels
CLAMP = (-2_000_000, 3_500_000)
Key = tuple[int, int, int]


def cells_bytes(values: dict[tuple[int, int, int], int]) -> bytes:
    vox = np.array(sorted(values), dtype=np.int32).reshape(-1, 3)
    lo = np.array([values[v] for v in sorted(values)], dtype=np.int32)
    return encode_cells(vox, lo, RES)


def as_dict(data: bytes) -> dict[tuple[int, int, int], int]:
    d = decode_cells(data)
    return {
        (int(a), int(b), int(c)): int(v) for (a, b, c), v in zip(d.voxels, d.logodds, strict=True)
    }


def store(url: str, *, read_only: bool = False, poll_interval_s: float = 1.0) -> PostgresChunkStore:
    return PostgresChunkStore(
        url,
        resolution=RES,
        chunk_size=CHUNK,
        clamp=CLAMP,
        read_only=read_only,
        poll_interval_s=poll_interval_s,
    )


def test_round_trip_versions_stamps_and_protocol(pg_url: str) -> None:
    key: Key = (1, -2, 3)
    data = cells_bytes({(16, -32, 48): 100, (17, -31, 49): -50})
    opened = open_store(pg_url, resolution=RES, chunk_size=CHUNK)
    assert isinstance(opened, PostgresChunkStore) and isinstance(opened, ChunkStore)
    opened.close()
    with store(pg_url) as s:
        assert not s.contains(key) and s.keys() == frozenset()
        with pytest.raises(KeyError):
            s.read(key, 1)
        stamp = s.write(key, data, 1000)
        assert (stamp.creation_ns, stamp.modified_ns, stamp.count) == (1000, 1000, 0)
        assert s.contains(key) and s.version(key) == 1
        assert s.contains_many([(9, 9, 9), key]) == [False, True]
        assert s.read(key, 2000) == data
        assert s.timestamp(key) is not None and s.timestamp(key).count == 1  # type: ignore[union-attr]
        s.write(key, data, 3000)
        assert s.version(key) == 2 and s.merges == 0
        assert s.bytes_written == 2 * len(data) and s.bytes_read == len(data)
        assert "rb_" in s.describe_key(key) and "(1, -2, 3)" in s.describe_key(key)
    with store(pg_url, read_only=True) as view:  # a second store sees the rows
        assert view.keys() == {key}
        assert view.read(key, 9) == data
        assert view.timestamp(key).count == 1  # type: ignore[union-attr]  # reads not recorded
        with pytest.raises(StorageError, match="read-only"):
            view.write(key, data, 1)


def test_conflicting_saves_of_one_chunk_keep_both_robots_evidence(pg_url: str) -> None:
    key: Key = (0, 0, 0)
    start = {(1, 1, 1): 1000, (2, 2, 2): 0, (3, 3, 3): 3_000_000}
    with store(pg_url) as setup:
        setup.write(key, cells_bytes(start), 1)
    a, b = store(pg_url, poll_interval_s=0), store(pg_url, poll_interval_s=0)
    try:
        assert as_dict(a.read(key, 2)) == start and as_dict(b.read(key, 2)) == start
        assert a.adopt(key) and b.adopt(key)  # what the map does when it takes the cells
        mine_a = {(1, 1, 1): 1500, (2, 2, 2): -700, (3, 3, 3): 3_400_000, (4, 4, 4): 900}
        mine_b = {(1, 1, 1): 1200, (2, 2, 2): 0, (3, 3, 3): 3_300_000, (5, 5, 5): -400}
        a.write(key, cells_bytes(mine_a), 3)  # base current: plain write
        assert a.merges == 0
        b.write(key, cells_bytes(mine_b), 4)  # base outdated: merge
        assert b.merges == 1 and b.version(key) == 3
        got = as_dict(b.read(key, 5))
        assert got == {
            (1, 1, 1): 1000 + 500 + 200,
            (2, 2, 2): -700,
            (3, 3, 3): CLAMP[1],  # 3.0e6 + 0.4e6 + 0.3e6 clamped
            (4, 4, 4): 900,
            (5, 5, 5): -400,
        }
        # a learns of b's save by polling; its next save merges on top of the merge
        a.refresh()
        assert a.changed_elsewhere() == {key}
        mine_a2 = dict(mine_a)
        mine_a2[(1, 1, 1)] = 1600
        a.write(key, cells_bytes(mine_a2), 6)
        assert a.merges == 1
        assert as_dict(a.read(key, 7))[(1, 1, 1)] == 1000 + 500 + 200 + 100
    finally:
        a.close()
        b.close()


def test_a_read_older_than_our_own_save_is_not_adopted(pg_url: str) -> None:
    key: Key = (2, 0, 0)
    with store(pg_url, poll_interval_s=0) as s:
        s.write(key, cells_bytes({(33, 1, 1): 10}), 1)
        s.read(key, 2)  # e.g. a refresh load...
        s.write(key, cells_bytes({(33, 1, 1): 20}), 3)  # ...overtaken by our own save
        assert not s.adopt(key)  # the map must drop that read
        s.read(key, 4)
        assert s.adopt(key)
        assert s.adopt(key)  # nothing left to adopt


def test_concurrent_saves_from_threads_lose_no_evidence(pg_url: str) -> None:
    """Eight stores (robots) each add +10 to one cell 5 times at once: the sum is kept."""
    key: Key = (0, 0, 0)
    cell = (1, 2, 3)
    robots = [store(pg_url, poll_interval_s=0) for _ in range(8)]
    barrier = threading.Barrier(len(robots))
    errors: list[BaseException] = []

    def work(s: PostgresChunkStore) -> None:
        try:
            value = 0
            barrier.wait()
            for _ in range(5):
                value += 10
                s.write(key, cells_bytes({cell: value}), 1)
        except BaseException as err:
            errors.append(err)

    threads = [threading.Thread(target=work, args=(s,)) for s in robots]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert not errors
        assert as_dict(robots[0].read(key, 2)) == {cell: 8 * 5 * 10}
        assert robots[0].version(key) == 40
    finally:
        for s in robots:
            s.close()


def test_manifest_mismatch_is_refused(pg_url: str) -> None:
    with store(pg_url) as s:
        assert s.manifest is not None and s.manifest.voxels_per_chunk == 16
    with pytest.raises(StoreMismatchError, match=r"chunk size 1\.6 m") as info:
        open_store(pg_url, resolution=RES, chunk_size=3.2)
    assert "another ?map= name" in "".join(getattr(info.value, "__notes__", []))
    with pytest.raises(StoreMismatchError, match=r"occupancy\.resolution 0\.05"):
        open_store(pg_url, resolution=0.05, chunk_size=CHUNK)


@pytest.mark.parametrize(
    "name",
    ["x;DROP TABLE pg_class", "Upper", "a" * 49, "", "caf\u00e9", "a-b", "a b", "t\x00"],
)
def test_hostile_map_name_is_refused_before_any_sql(pg_server: PgServer, name: str) -> None:
    from urllib.parse import quote

    import psycopg

    def tables() -> set[str]:
        with psycopg.connect(pg_server.base_url, autocommit=True) as conn:
            rows = conn.execute(
                "SELECT tablename FROM pg_tables WHERE schemaname = 'public'"
            ).fetchall()
        return {str(r[0]) for r in rows}

    before = tables()
    with pytest.raises(ValueError, match="map name"):
        open_store(f"{pg_server.base_url}?map={quote(name)}", resolution=RES, chunk_size=CHUNK)
    assert tables() == before  # nothing created, nothing dropped


def test_unreachable_server_names_host_and_port() -> None:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]  # bound, not listening: connection refused
        with pytest.raises(StorageError, match=rf"host 127\.0\.0\.1 port {port}"):
            open_store(
                f"postgresql://u@127.0.0.1:{port}/db?map=m", resolution=RES, chunk_size=CHUNK
            )


def test_password_never_logged_and_stripped_from_location(
    pg_server: PgServer, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    url = f"postgresql://postgres:s3cr3tpw@127.0.0.1:{pg_server.port}/postgres?map=pw_test"
    with store(url) as s:  # trust auth: the password is sent but not needed
        assert "s3cr3tpw" not in s.location and "***" in s.location
        s.write((0, 0, 0), cells_bytes({(0, 0, 0): 1}), 1)
    assert "s3cr3tpw" not in caplog.text


def test_corrupt_row_is_quarantined_by_the_map_reader(pg_url: str, pg_server: PgServer) -> None:
    import psycopg

    key: Key = (0, 0, 0)
    with store(pg_url) as s:
        s.write(key, cells_bytes({(1, 1, 1): 5}), 1)
        table = f"rb_{s.map_name}_chunks"
    with psycopg.connect(pg_server.base_url, autocommit=True) as conn:
        conn.execute(f"UPDATE {table} SET crc = crc + 1")
    with store(pg_url) as s:
        with pytest.raises(ChunkFormatError, match="checksum mismatch"):
            s.read(key, 2)
        where = s.quarantine(key, "corrupt", 3)
        assert "quarantine" in where and not s.contains(key)
        with pytest.raises(KeyError):
            s.read(key, 4)
        with pytest.raises(KeyError):
            s.quarantine(key, "corrupt", 5)
    assert zlib.crc32(b"") == 0  # zlib in use by the store; keeps the import honest


def _pg_params(url: str, radius: int = 1) -> object:
    return rolling_params(
        None,
        radius=radius,
        overrides={"rolling.storage.url": url, "rolling.asyncio.enable_io": True},
    )


def test_server_restart_mid_run_saves_wait_and_drain(pg_url: str, pg_server: PgServer) -> None:
    """Stop the server while a map holds dirty chunks: nothing is lost, saves drain after."""
    origin = np.zeros(3)
    with RollingOccupancyMap(_pg_params(pg_url)) as rm:  # type: ignore[arg-type]
        rm.insert_point_cloud(ring_scan(origin, 1.0, seed=0), origin)
        assert rm.flush(timeout_s=60)
        first = rm.occupied_voxels().shape[0]
        pg_server.stop()
        try:
            rm.insert_point_cloud(ring_scan(origin, 1.3, seed=1), origin)
            assert not rm.flush(timeout_s=60)  # the server is down: saves fail, kept in memory
            stats = rm.stats()
            assert stats.unsaved_chunks > 0 and stats.failed_saves > 0
            assert rm.occupied_voxels().shape[0] > first  # mapping went on from memory
        finally:
            pg_server.start()
        assert rm.flush(timeout_s=60)  # retried and drained
        assert rm.stats().unsaved_chunks == 0
        want = {tuple(int(c) for c in v) for v in rm.occupied_voxels()}
    with RollingOccupancyMap(_pg_params(pg_url)) as again:  # type: ignore[arg-type]
        again.insert_point_cloud(np.zeros((0, 3)), origin)
        assert again.wait_for_loads(timeout_s=60)
        again.insert_point_cloud(np.zeros((0, 3)), origin)
        got = {tuple(int(c) for c in v) for v in again.occupied_voxels()}
    assert got == want


def _cells_dict(rm: RollingOccupancyMap) -> dict[tuple[int, int, int], int]:
    vox, lo = rm.cells()
    return {(int(a), int(b), int(c)): int(v) for (a, b, c), v in zip(vox, lo, strict=True)}


def test_a_robot_folds_in_another_robots_save_of_a_chunk_it_holds(pg_url: str) -> None:
    """B holds a clean chunk; A saves more evidence into it; B's copy follows at a safe point."""
    origin = np.zeros(3)
    with RollingOccupancyMap(_pg_params(pg_url)) as a:  # type: ignore[arg-type]
        a.insert_point_cloud(ring_scan(origin, 0.7, seed=0), origin)
        assert a.flush(timeout_s=60)
        with RollingOccupancyMap(_pg_params(pg_url)) as b:  # type: ignore[arg-type]
            b.insert_point_cloud(np.zeros((0, 3)), origin)
            assert b.wait_for_loads(timeout_s=60)
            assert _cells_dict(b) == _cells_dict(a)  # B loaded A's chunks
            a.insert_point_cloud(ring_scan(origin, 0.7, seed=1), origin)
            assert a.flush(timeout_s=60)
            assert _cells_dict(b) != _cells_dict(a)
            store_b = b.store
            assert isinstance(store_b, PostgresChunkStore)
            store_b.refresh()  # what the poller does every second
            assert store_b.changed_elsewhere()
            b.insert_point_cloud(np.zeros((0, 3)), origin)  # safe point: queues reloads
            assert b.wait_for_loads(timeout_s=60)
            assert b.stats().folded_chunks > 0
            assert _cells_dict(b) == _cells_dict(a)
            assert not store_b.changed_elsewhere()


def test_close_during_an_outage_names_the_chunks_and_they_can_be_rescued(
    pg_url: str, pg_server: PgServer, tmp_path: Path
) -> None:
    from rolling_bonxai.chunk_io import UnsavedChunksError

    origin = np.zeros(3)
    rm = RollingOccupancyMap(_pg_params(pg_url))  # type: ignore[arg-type]
    rm.insert_point_cloud(ring_scan(origin, 1.0, seed=0), origin)
    want = _cells_dict(rm)
    pg_server.stop()
    try:
        with pytest.raises(UnsavedChunksError) as info:
            rm.close()
        assert info.value.keys and "(0, 0, 0)" in str(info.value)
        assert "save_unsaved" in "".join(getattr(info.value, "__notes__", []))
        rescued = rm.save_unsaved(tmp_path / "rescue")
        assert rescued == info.value.keys
    finally:
        pg_server.start()
    from typer.testing import CliRunner

    from rolling_bonxai.cli import app

    result = CliRunner().invoke(
        app, ["store", "copy", str(tmp_path / "rescue"), pg_url, "--replace"]
    )
    assert result.exit_code == 0, result.output
    with RollingOccupancyMap(_pg_params(pg_url)) as again:  # type: ignore[arg-type]
        again.insert_point_cloud(np.zeros((0, 3)), origin)
        assert again.wait_for_loads(timeout_s=60)
        assert _cells_dict(again) == want


def test_failed_saves_are_retried_by_the_mapping_loop_itself(
    pg_url: str, pg_server: PgServer
) -> None:
    """No flush: the inserts' poll re-queues failed saves with a growing pause."""
    import time

    origin = np.zeros(3)
    with RollingOccupancyMap(_pg_params(pg_url)) as rm:  # type: ignore[arg-type]
        rm.insert_point_cloud(ring_scan(origin, 1.0, seed=0), origin)
        pg_server.stop()
        try:
            assert not rm.flush(timeout_s=60)
            assert rm.stats().unsaved_chunks > 0
        finally:
            pg_server.start()
        deadline = time.monotonic() + 120
        while rm.stats().unsaved_chunks and time.monotonic() < deadline:
            rm.insert_point_cloud(np.zeros((0, 3)), origin)  # the mapping loop polls
            time.sleep(0.05)
        stats = rm.stats()
        assert stats.unsaved_chunks == 0 and stats.pending_saves == 0
        assert stats.io is not None and stats.io.retry_rounds >= 1


def test_storage_url_parameter_is_validated() -> None:
    from rolling_bonxai.config import RollingParams
    from rolling_bonxai.errors import ConfigError

    ok = RollingParams().with_overrides(
        **{
            "rolling.storage.url": "postgresql://robot@db:5432/fleet?map=a",
            "rolling.asyncio.enable_io": True,
        }
    )
    assert ok.rolling.storage.target.startswith("postgresql://")
    with pytest.raises(ConfigError, match="not a store URL"):
        RollingParams().with_overrides(**{"rolling.storage.url": "mysql://x/y"})
    with pytest.raises(ConfigError, match="holds a password"):
        RollingParams().with_overrides(**{"rolling.storage.url": "postgresql://u:pw@h/db"})
