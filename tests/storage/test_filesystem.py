"""FileChunkStore on real files: layout, index, integrity, crash safety, full/read-only disks."""

from __future__ import annotations

import logging
import os
import random
import signal
import subprocess
import sys
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.errors import ChunkFormatError, ConfigError, StorageError
from rolling_bonxai.storage import filesystem
from rolling_bonxai.storage.filesystem import QUARANTINE_DIR, FileChunkStore
from rolling_bonxai.storage.timestamp_file import read_timestamp_file
from tests.conftest import mounted_tmpfs, run_command

T0 = 1_797_130_007_221_912_289
CPP_STAMP = b"creation: 100\nmodified: 200\naccessed: 300\ncount: 2"


def _tmp_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.name.endswith(".rbtmp"))


def test_layout_and_names(tmp_path: Path) -> None:
    store = FileChunkStore(tmp_path / "a" / "b")  # parents are created
    for key, name in [
        ((-3, 7, -2), "-3_7_-2"),
        ((1000000, -1000000, 999999), "1000000_-1000000_999999"),
        ((0, 0, 0), "0_0_0"),
    ]:
        stamp = store.write(key, b"data" + name.encode(), T0)
        assert stamp == ChunkTimestamp(T0, T0, T0, 0)
        chunk = tmp_path / "a" / "b" / name / f"{name}.chunk"
        assert chunk == store.chunk_path(key)
        assert chunk.read_bytes() == b"data" + name.encode()
        text = (chunk.parent / f"{name}.timestamp").read_bytes()
        assert text.startswith(
            f"creation: {T0}\nmodified: {T0}\naccessed: {T0}\ncount: 0\n".encode()
        )
        assert not text.endswith(b"\n")
        assert store.contains(key)
    assert store.keys() == {(-3, 7, -2), (1000000, -1000000, 999999), (0, 0, 0)}
    assert not store.contains((1, 1, 1))
    assert store.contains_many([(0, 0, 0), (1, 1, 1), (-3, 7, -2)]) == [True, False, True]
    assert store.bytes_written == sum(
        len(b"data" + n.encode()) for n in ["-3_7_-2", "0_0_0"]
    ) + len(b"data1000000_-1000000_999999")
    assert _tmp_files(tmp_path) == []


def test_timestamp_updates(tmp_path: Path) -> None:
    store = FileChunkStore(tmp_path)
    key = (1, 2, 3)
    store.write(key, b"v1", 10)
    assert store.write(key, b"v2", 20) == ChunkTimestamp(10, 20, 10, 0)
    assert store.read(key, 30) == b"v2"
    assert store.timestamp(key) == ChunkTimestamp(10, 20, 30, 1)
    assert store.touch(key, 40) == ChunkTimestamp(10, 20, 40, 2)
    assert store.write(key, b"v3", 50) == ChunkTimestamp(10, 50, 40, 2)
    assert read_timestamp_file(store.timestamp_path(key)).stamp == ChunkTimestamp(10, 50, 40, 2)
    assert store.bytes_read == 2
    assert store.touch((9, 9, 9), 1) is None


def test_empty_path_is_config_error() -> None:
    with pytest.raises(ConfigError, match=r"rolling\.storage\.full_save_folder_path"):
        FileChunkStore("")


def test_root_is_a_file(tmp_path: Path) -> None:
    target = tmp_path / "file"
    target.write_bytes(b"")
    with pytest.raises(StorageError, match="file"):
        FileChunkStore(target / "sub")


def test_index_built_at_startup(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    store = FileChunkStore(tmp_path)
    store.write((1, -2, 3), b"abc", 5)
    store.write((4, 5, 6), b"defg", 6)
    (tmp_path / "not_a_key").mkdir()
    (tmp_path / "01_2_3").mkdir()  # non-canonical decimal
    (tmp_path / "7_8_9").mkdir()  # no .chunk inside: not a chunk
    (tmp_path / "7_8_9" / "7_8_9.timestamp").write_bytes(CPP_STAMP)
    leftover = tmp_path / "4_5_6" / ".4_5_6.chunk.0123456789ab.rbtmp"
    leftover.write_bytes(b"half written")
    (tmp_path / ".write_test.aaaaaaaaaaaa.rbtmp").write_bytes(b"")
    store.close()
    with caplog.at_level(logging.INFO, logger="rolling_bonxai.storage.filesystem"):
        again = FileChunkStore(tmp_path)
    assert again.keys() == {(1, -2, 3), (4, 5, 6)}
    assert again.timestamp((1, -2, 3)) == ChunkTimestamp(5, 5, 5, 0)
    assert again.timestamp((7, 8, 9)) is None
    assert not leftover.exists()
    assert _tmp_files(tmp_path) == []
    assert "not_a_key" in caplog.text and "01_2_3" in caplog.text
    assert "temporary file" in caplog.text
    assert again.read((4, 5, 6), 7) == b"defg"


def test_cpp_stamp_without_integrity(tmp_path: Path) -> None:
    (tmp_path / "-1_0_2").mkdir()
    (tmp_path / "-1_0_2" / "-1_0_2.chunk").write_bytes(b"cpp chunk")
    (tmp_path / "-1_0_2" / "-1_0_2.timestamp").write_bytes(CPP_STAMP)
    store = FileChunkStore(tmp_path)
    assert store.timestamp((-1, 0, 2)) == ChunkTimestamp(100, 200, 300, 2)
    assert store.read((-1, 0, 2), 400) == b"cpp chunk"
    assert store.timestamp((-1, 0, 2)) == ChunkTimestamp(100, 200, 400, 3)
    # After a verified read, the stamp gains our integrity keys; C++ keys keep their order.
    text = store.timestamp_path((-1, 0, 2)).read_text()
    assert text.startswith("creation: 100\nmodified: 200\naccessed: 400\ncount: 3\nbytes: 9\n")
    # A C++-written chunk without any stamp reads too, and gets a fresh stamp (count 1).
    (tmp_path / "5_5_5").mkdir()
    (tmp_path / "5_5_5" / "5_5_5.chunk").write_bytes(b"x")
    store.close()
    store = FileChunkStore(tmp_path)
    assert store.timestamp((5, 5, 5)) is None
    assert store.read((5, 5, 5), 9) == b"x"
    assert store.timestamp((5, 5, 5)) == ChunkTimestamp(9, 9, 9, 1)


def test_missing_is_key_error(tmp_path: Path) -> None:
    store = FileChunkStore(tmp_path)
    with pytest.raises(KeyError):
        store.read((0, 0, 0), 1)


@pytest.mark.parametrize("damage", ["truncate", "flip", "append"])
def test_corruption_detected(tmp_path: Path, damage: str) -> None:
    store = FileChunkStore(tmp_path)
    data = bytes(range(256)) * 4
    store.write((2, 2, 2), data, 1)
    path = store.chunk_path((2, 2, 2))
    if damage == "truncate":
        path.write_bytes(data[:-10])
    elif damage == "flip":
        path.write_bytes(data[:100] + bytes([data[100] ^ 0x10]) + data[101:])
    else:
        path.write_bytes(data + b"\x00")
    for fresh in (store, FileChunkStore(tmp_path, read_only=True)):
        with pytest.raises(ChunkFormatError, match="checksum mismatch") as info:
            fresh.read((2, 2, 2), 2)
        assert f"expected crc32 {zlib.crc32(data):#010x}" in str(info.value)
        assert str(path) in str(info.value)


def test_quarantine(tmp_path: Path) -> None:
    store = FileChunkStore(tmp_path)
    store.write((0, -1, 0), b"good", 1)
    store.chunk_path((0, -1, 0)).write_bytes(b"bad!")
    with pytest.raises(ChunkFormatError):
        store.read((0, -1, 0), 2)
    moved = store.quarantine((0, -1, 0), "checksum mismatch", 3)
    assert moved == tmp_path / QUARANTINE_DIR / "0_-1_0.checksum_mismatch.3.chunk"
    assert moved.read_bytes() == b"bad!"
    assert moved.with_suffix(".timestamp").is_file()
    assert not store.contains((0, -1, 0))
    assert store.quarantined_count == 1
    store.write((0, -1, 0), b"new", 4)
    assert store.read((0, -1, 0), 5) == b"new"
    assert moved.read_bytes() == b"bad!"
    # Same reason and time again: a distinct name, nothing overwritten.
    second = store.quarantine((0, -1, 0), "checksum mismatch", 3)
    assert second != moved and second.read_bytes() == b"new"
    assert moved.read_bytes() == b"bad!"
    assert store.quarantined_count == 2
    # The quarantine folder is not mistaken for a chunk, and is not warned about.
    assert FileChunkStore(tmp_path, read_only=True).keys() == frozenset()
    with pytest.raises(KeyError):
        store.quarantine((0, -1, 0), "again", 6)


def test_interrupted_chunk_write_keeps_old_version(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Simulate a crash between step 1 (stamp) and step 2 (chunk) of the write protocol."""
    store = FileChunkStore(tmp_path)
    store.write((1, 1, 1), b"old version", 1)
    store.close()
    real = filesystem._atomic_write

    def crash_on_chunk(path: Path, data: bytes) -> None:
        if path.suffix == ".chunk":
            raise KeyboardInterrupt  # not an OSError: nothing is cleaned up, like SIGKILL
        real(path, data)

    monkeypatch.setattr(filesystem, "_atomic_write", crash_on_chunk)
    for attempt in (b"newer version", b"newest version!"):
        with FileChunkStore(tmp_path) as writer, pytest.raises(KeyboardInterrupt):
            writer.write((1, 1, 1), attempt, 2)
        integrity = read_timestamp_file(store.timestamp_path((1, 1, 1))).integrity
        assert integrity is not None and integrity.size_bytes == len(attempt)
        assert integrity.prev_size_bytes == len(b"old version")
    monkeypatch.setattr(filesystem, "_atomic_write", real)
    assert FileChunkStore(tmp_path).read((1, 1, 1), 3) == b"old version"


def test_failed_write_restores_stamp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = FileChunkStore(tmp_path)
    store.write((1, 1, 1), b"old", 1)
    before = store.timestamp_path((1, 1, 1)).read_bytes()
    real = filesystem._atomic_write

    def fail_on_chunk(path: Path, data: bytes) -> None:
        if path.suffix == ".chunk":
            raise OSError(28, "No space left on device")
        real(path, data)

    monkeypatch.setattr(filesystem, "_atomic_write", fail_on_chunk)
    with pytest.raises(StorageError, match="disk full"):
        store.write((1, 1, 1), b"new", 2)
    with pytest.raises(StorageError, match="disk full"):
        store.write((2, 2, 2), b"brand new", 2)
    monkeypatch.setattr(filesystem, "_atomic_write", real)
    assert store.timestamp_path((1, 1, 1)).read_bytes() == before
    assert not store.timestamp_path((2, 2, 2)).exists()
    assert store.keys() == {(1, 1, 1)}
    assert FileChunkStore(tmp_path, read_only=True).read((1, 1, 1), 3) == b"old"


def test_threads(tmp_path: Path) -> None:
    store = FileChunkStore(tmp_path)
    versions = {i: bytes([i]) * (100 + i) for i in range(8)}
    errors: list[BaseException] = []

    def worker(n: int) -> None:
        try:
            for i in range(20):
                key = (n % 3, 0, 0)
                store.write(key, versions[(n + i) % 8], i)
                assert store.read(key, i) in versions.values()
        except BaseException as err:  # pragma: no cover - reported below
            errors.append(err)

    threads = [threading.Thread(target=worker, args=(n,)) for n in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    store.close()
    fresh = FileChunkStore(tmp_path)
    assert fresh.keys() == {(0, 0, 0), (1, 0, 0), (2, 0, 0)}
    for key in sorted(fresh.keys()):
        assert fresh.read(key, 99) in versions.values()


_WRITER = """
import sys
from rolling_bonxai.storage.filesystem import FileChunkStore
root, n = sys.argv[1], int(sys.argv[2])
versions = [bytes([65 + v]) * (1000 + 1500 * v) for v in range(3)]
store = FileChunkStore(root)
i = 0
while True:
    for k in range(n):
        store.write((k, -k, 0), versions[(i + k) % 3], i)
    if i == 0:
        sys.stdout.write("ready\\n")
        sys.stdout.flush()
    i += 1
"""


def test_sigkill_never_tears(tmp_path: Path) -> None:
    n_keys = 3
    versions = {bytes([65 + v]) * (1000 + 1500 * v) for v in range(3)}
    rng = random.Random(1234)
    for _ in range(25):
        proc = subprocess.Popen(
            [sys.executable, "-c", _WRITER, str(tmp_path), str(n_keys)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert proc.stdout is not None
        assert proc.stdout.readline() == "ready\n"
        threading.Event().wait(rng.uniform(0.0, 0.05))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        assert proc.returncode == -signal.SIGKILL
        with FileChunkStore(tmp_path) as store:  # the killed writer's lock is gone
            assert store.keys() == {(k, -k, 0) for k in range(n_keys)}
            for key in sorted(store.keys()):
                assert store.read(key, 0) in versions
        assert _tmp_files(tmp_path) == []


# ---------------------------------------------------------------- full and read-only disks


@pytest.fixture
def tiny_fs(tmp_path: Path) -> Iterator[Path]:
    """A 64 KiB tmpfs mounted inside tmp_path (needs root / CAP_SYS_ADMIN)."""
    with mounted_tmpfs(tmp_path, "64k", "tiny") as mnt:
        yield mnt


def test_disk_full(tiny_fs: Path) -> None:
    store = FileChunkStore(tiny_fs / "map")
    small = os.urandom(8 * 1024)
    store.write((0, 0, 0), small, 1)
    big = os.urandom(200 * 1024)
    with pytest.raises(StorageError, match="disk full") as info:
        store.write((1, 0, 0), big, 2)
    assert str(tiny_fs / "map") in str(info.value)
    with pytest.raises(StorageError, match="disk full"):
        store.write((0, 0, 0), big, 3)
    assert _tmp_files(tiny_fs) == []
    assert store.read((0, 0, 0), 4) == small
    store.close()
    fresh = FileChunkStore(tiny_fs / "map")
    assert fresh.keys() == {(0, 0, 0)}
    assert fresh.read((0, 0, 0), 5) == small


def test_read_only(tiny_fs: Path, caplog: pytest.LogCaptureFixture) -> None:
    store = FileChunkStore(tiny_fs / "map")
    store.write((0, 0, 0), b"keep me", 1)
    res = run_command("mount", "-o", "remount,ro", str(tiny_fs))
    assert res.returncode == 0, res.stderr
    with pytest.raises(StorageError, match="read-only or not permitted"):
        store.write((0, 0, 0), b"lost?", 2)
    with pytest.raises(StorageError, match="read-only or not permitted"):
        store.write((3, 3, 3), b"new", 2)
    with caplog.at_level(logging.WARNING, logger="rolling_bonxai.storage.filesystem"):
        assert store.read((0, 0, 0), 3) == b"keep me"  # the failing touch is only logged
    assert "cannot record access" in caplog.text
    store.close()
    with pytest.raises(StorageError, match="read-only or not permitted"):
        FileChunkStore(tiny_fs / "map")
    assert FileChunkStore(tiny_fs / "map", read_only=True).read((0, 0, 0), 4) == b"keep me"
    assert run_command("mount", "-o", "remount,rw", str(tiny_fs)).returncode == 0
    assert FileChunkStore(tiny_fs / "map").read((0, 0, 0), 4) == b"keep me"
