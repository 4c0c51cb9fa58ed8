"""One owner per store, read-only views, and the self-describing manifest (issue 7 items 1, 2).

Two real processes, real files, real maps: nothing is mocked.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.errors import StorageError, StoreLockedError, StoreMismatchError
from rolling_bonxai.folder_tools import inspect_chunks
from rolling_bonxai.grid.bonxai_format import encode_cells
from rolling_bonxai.rolling_map import RollingOccupancyMap
from rolling_bonxai.storage.filesystem import QUARANTINE_DIR, FileChunkStore
from rolling_bonxai.storage.lock import LOCK_FILE_NAME, read_lock_holder
from rolling_bonxai.storage.manifest import CELL_FORMAT, MANIFEST_NAME, StoreManifest
from tests.conftest import ring_scan, rolling_params

_HOLDER = """
import sys
from rolling_bonxai.storage.filesystem import FileChunkStore
store = FileChunkStore(sys.argv[1], resolution=0.1, chunk_size=1.6)
store.write((0, 0, 0), b"child", 1)
sys.stdout.write("ready\\n")
sys.stdout.flush()
sys.stdin.readline()  # hold the store until the parent says so
store.close()
sys.stdout.write("closed\\n")
sys.stdout.flush()
sys.stdin.readline()
"""

_OPENER = """
import sys
from rolling_bonxai.errors import StoreLockedError
from rolling_bonxai.storage.filesystem import FileChunkStore
try:
    FileChunkStore(sys.argv[1], resolution=0.1, chunk_size=1.6)
except StoreLockedError as err:
    sys.stdout.write(f"locked: {err}\\n")
    sys.exit(3)
sys.stdout.write("opened\\n")
"""


def _start_holder(root: Path) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(root)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    assert proc.stdout is not None
    assert proc.stdout.readline() == "ready\n"
    return proc


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=30)
    for stream in (proc.stdin, proc.stdout):
        if stream is not None:
            stream.close()


def _tree(root: Path, *, lock_file: bool = True) -> dict[str, tuple[int, bytes]]:
    """Every file under ``root`` with its mtime and content (to prove nothing changed).

    ``lock_file=False`` leaves out the lock file, which every writable open rewrites.
    """
    return {
        str(p.relative_to(root)): (p.stat().st_mtime_ns, p.read_bytes())
        for p in sorted(root.rglob("*"))
        if p.is_file() and (lock_file or p.name != LOCK_FILE_NAME)
    }


def _cells_file(voxels: list[list[int]], resolution: float = 0.1) -> bytes:
    vox = np.array(voxels, dtype=np.int32).reshape(-1, 3)
    return encode_cells(vox, np.full(vox.shape[0], 847297, np.int32), resolution)


def _put_chunk(root: Path, key: tuple[int, int, int], data: bytes) -> None:
    name = "_".join(str(c) for c in key)
    (root / name).mkdir(parents=True)
    (root / name / f"{name}.chunk").write_bytes(data)


# --------------------------------------------------------------------------- the lock


def test_a_second_process_is_refused_while_the_first_owns_the_store(tmp_path: Path) -> None:
    root = tmp_path / "map"
    holder = _start_holder(root)
    try:
        with pytest.raises(StoreLockedError) as info:
            FileChunkStore(root, resolution=0.1, chunk_size=1.6)
        message = str(info.value)
        assert f"process {holder.pid}" in message
        assert socket.gethostname() in message and " UTC" in message
        assert str(root) in message and "read_only=True" in message
        recorded = read_lock_holder(root / LOCK_FILE_NAME)
        assert recorded is not None and recorded.pid == holder.pid
        # A read-only view needs no lock and sees the owner's chunk.
        view = FileChunkStore(root, read_only=True)
        assert view.read((0, 0, 0), 2) == b"child"
        # Another process is refused the same way (its own error, exit code 3).
        other = subprocess.run(
            [sys.executable, "-c", _OPENER, str(root)],
            capture_output=True,
            text=True,
            timeout=120,
            env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
            check=False,
        )
        assert other.returncode == 3, other.stderr
        assert f"process {holder.pid}" in other.stdout
        # Once the owner closes the store, it can be opened.
        assert holder.stdin is not None and holder.stdout is not None
        holder.stdin.write("close\n")
        holder.stdin.flush()
        assert holder.stdout.readline() == "closed\n"
        with FileChunkStore(root, resolution=0.1, chunk_size=1.6) as store:
            assert store.read((0, 0, 0), 3) == b"child"
    finally:
        _stop(holder)


def test_a_killed_owner_leaves_no_lock_behind(tmp_path: Path) -> None:
    root = tmp_path / "map"
    holder = _start_holder(root)
    holder.send_signal(signal.SIGKILL)
    _stop(holder)
    with FileChunkStore(root, resolution=0.1, chunk_size=1.6) as store:
        assert store.keys() == {(0, 0, 0)}
        recorded = read_lock_holder(root / LOCK_FILE_NAME)
        assert recorded is not None and recorded.pid == os.getpid()


def test_a_second_store_in_the_same_process_is_refused(tmp_path: Path) -> None:
    first = FileChunkStore(tmp_path)
    with pytest.raises(StoreLockedError, match="already open in this process"):
        FileChunkStore(tmp_path)
    first.close()
    first.close()  # idempotent
    with pytest.raises(StorageError, match="closed"):
        first.write((0, 0, 0), b"x", 1)
    with FileChunkStore(tmp_path) as second:
        second.write((0, 0, 0), b"x", 1)
    FileChunkStore(tmp_path).close()


def test_two_maps_on_one_folder(store_root: Path) -> None:
    params = rolling_params(store_root)
    with RollingOccupancyMap(params) as rm:
        rm.insert_point_cloud(ring_scan(np.zeros(3), 1.0), (0.0, 0.0, 0.0))
        with pytest.raises(StoreLockedError, match=str(store_root)):
            RollingOccupancyMap(params)
    with RollingOccupancyMap(params) as again:  # closing released the lock
        assert again.store is not None and again.store.keys()


# --------------------------------------------------------------------------- read-only


def test_read_only_never_writes_quarantines_or_cleans(tmp_path: Path) -> None:
    with FileChunkStore(tmp_path, resolution=0.1, chunk_size=1.6) as store:
        store.write((1, 0, 0), _cells_file([[8, 0, 0]]), 1)
        store.write((2, 0, 0), _cells_file([[24, 0, 0]]), 1)
    store.chunk_path((2, 0, 0)).write_bytes(b"damaged")
    (tmp_path / "1_0_0" / ".1_0_0.chunk.0123456789ab.rbtmp").write_bytes(b"left over")
    before = _tree(tmp_path)
    view = FileChunkStore(tmp_path, read_only=True, resolution=0.1, chunk_size=1.6)
    assert view.read_only and view.keys() == {(1, 0, 0), (2, 0, 0)}
    assert view.read((1, 0, 0), 99) == _cells_file([[8, 0, 0]])
    assert view.touch((1, 0, 0), 100) is None
    with pytest.raises(StorageError, match="checksum mismatch"):
        view.read((2, 0, 0), 99)
    for action in (
        lambda: view.write((3, 0, 0), b"x", 1),
        lambda: view.quarantine((2, 0, 0), "corrupt", 1),
    ):
        with pytest.raises(StorageError, match="read-only"):
            action()
    assert _tree(tmp_path) == before
    assert not (tmp_path / QUARANTINE_DIR).exists()


def test_read_only_needs_an_existing_folder(tmp_path: Path) -> None:
    with pytest.raises(StorageError, match="is not a folder"):
        FileChunkStore(tmp_path / "missing", read_only=True)
    assert not (tmp_path / "missing").exists()


# --------------------------------------------------------------------------- manifest


def test_a_new_store_writes_its_manifest(tmp_path: Path) -> None:
    with FileChunkStore(tmp_path, resolution=0.05, chunk_size=2.0, clock_ns=lambda: 123):
        pass
    manifest = StoreManifest.from_text(
        (tmp_path / MANIFEST_NAME).read_bytes(), source=MANIFEST_NAME
    )
    assert manifest == StoreManifest(
        resolution=0.05,
        chunk_size=2.0,
        voxels_per_chunk=40,
        cell_format="Bonxai::Occupancy::CellOcc,2,3",
        format_version=1,
        created_ns=123,
        created_by=manifest.created_by,
    )
    assert manifest.created_by.startswith("rolling-bonxai ")
    assert CELL_FORMAT == "Bonxai::Occupancy::CellOcc,2,3"
    # The text round-trips and the store reports it.
    assert StoreManifest.from_text(manifest.to_text(), source="x") == manifest
    with FileChunkStore(tmp_path, resolution=0.05, chunk_size=2.0) as again:
        assert again.manifest == manifest


@pytest.mark.parametrize(
    ("overrides", "named"),
    [
        ({"chunk_size": 3.2}, ["chunk_size 3.2 m", "1.6 m"]),
        ({"resolution": 0.05}, ["resolution 0.05 m", "0.1 m"]),
    ],
)
def test_reopening_a_map_with_another_geometry_is_refused(
    store_root: Path, overrides: dict[str, float], named: list[str]
) -> None:
    """Today's main reopens with another chunk size and loses voxels, exit 0."""
    with RollingOccupancyMap(rolling_params(store_root)) as rm:
        rm.insert_point_cloud(ring_scan(np.zeros(3), 1.0), (0.0, 0.0, 0.0))
    before = _tree(store_root, lock_file=False)
    with pytest.raises(StoreMismatchError) as info:
        RollingOccupancyMap(rolling_params(store_root, **overrides))  # type: ignore[arg-type]
    for text in named:
        assert text in str(info.value)
    assert "new folder" in str(info.value)
    assert _tree(store_root, lock_file=False) == before  # nothing quarantined or rewritten
    with RollingOccupancyMap(rolling_params(store_root)) as rm:  # and it is not locked
        assert rm.store is not None and rm.store.keys()


def test_read_only_checks_the_geometry_too(tmp_path: Path) -> None:
    FileChunkStore(tmp_path, resolution=0.1, chunk_size=1.6).close()
    with pytest.raises(StoreMismatchError, match=r"chunk_size 0\.8 m"):
        FileChunkStore(tmp_path, read_only=True, resolution=0.1, chunk_size=0.8)
    assert FileChunkStore(tmp_path, read_only=True).manifest is not None


def test_a_folder_without_manifest_is_adopted(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Chunk (1, 0, 0) at n = 16 owns voxels [8, 24) along x; (0, 0, 0) owns [-8, 8).
    _put_chunk(tmp_path, (1, 0, 0), _cells_file([[8, 0, 0], [23, -8, 7]]))
    _put_chunk(tmp_path, (0, 0, 0), _cells_file([[-8, 0, 0]]))
    with caplog.at_level(logging.WARNING, logger="rolling_bonxai.storage.filesystem"):
        store = FileChunkStore(tmp_path, resolution=0.1, chunk_size=1.6)
    store.close()
    assert "adopted" in caplog.text and "cannot be read from chunk files" in caplog.text
    manifest = StoreManifest.from_text((tmp_path / MANIFEST_NAME).read_text(), source="m")
    assert (manifest.resolution, manifest.chunk_size, manifest.voxels_per_chunk) == (0.1, 1.6, 16)


@pytest.mark.parametrize(
    ("chunks", "match"),
    [
        ({(1, 0, 0): ([[8, 0, 0]], 0.2)}, "resolution 0.2 m"),
        # Written with chunk_size 3.2 (n = 32): chunk (1, 0, 0) owns [16, 48).
        ({(1, 0, 0): ([[40, 0, 0]], 0.1)}, "another chunk size"),
    ],
)
def test_adoption_refuses_chunks_of_another_geometry(
    tmp_path: Path, chunks: dict[tuple[int, int, int], tuple[list[list[int]], float]], match: str
) -> None:
    for key, (voxels, resolution) in chunks.items():
        _put_chunk(tmp_path, key, _cells_file(voxels, resolution))
    with pytest.raises(StoreMismatchError, match=match):
        FileChunkStore(tmp_path, resolution=0.1, chunk_size=1.6)
    assert not (tmp_path / MANIFEST_NAME).exists()
    FileChunkStore(tmp_path).close()  # the refusal released the lock


def test_read_only_adoption_writes_nothing(tmp_path: Path) -> None:
    _put_chunk(tmp_path, (0, 0, 0), _cells_file([[1, 2, 3]]))
    before = _tree(tmp_path)
    view = FileChunkStore(tmp_path, read_only=True, resolution=0.1, chunk_size=1.6)
    assert view.manifest is not None and view.manifest.voxels_per_chunk == 16
    assert _tree(tmp_path) == before


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("format_version: 1\nresolution: 0.1\n", "misses chunk_size"),
        ("[1, 2]", "must be a YAML mapping"),
        (
            "format_version: 2\nresolution: 0.1\nchunk_size: 1.6\nvoxels_per_chunk: 16\n"
            "cell_format: x\ncreated_ns: 0\ncreated_by: x\n",
            "format version 2 is not supported",
        ),
        (
            "format_version: 1\nresolution: 0.1\nchunk_size: 1.6\nvoxels_per_chunk: 15\n"
            "cell_format: x\ncreated_ns: 0\ncreated_by: x\n",
            "voxels_per_chunk 15",
        ),
        (
            "format_version: 1\nresolution: 1:30\nchunk_size: 1.6\nvoxels_per_chunk: 16\n"
            "cell_format: x\ncreated_ns: 0\ncreated_by: x\n",
            "must be a float",
        ),
        ("a: &x 1\nb: *x", "anchors"),
        ("#" * 5000, "more than the 4096 allowed"),
    ],
)
def test_a_bad_manifest_is_a_storage_error(tmp_path: Path, text: str, match: str) -> None:
    (tmp_path / MANIFEST_NAME).write_text(text)
    with pytest.raises(StorageError, match=match):
        FileChunkStore(tmp_path, resolution=0.1, chunk_size=1.6)
    (tmp_path / MANIFEST_NAME).unlink()
    FileChunkStore(tmp_path).close()  # a failed open does not keep the lock


def test_another_cell_format_is_refused(tmp_path: Path) -> None:
    manifest = StoreManifest(0.1, 1.6, 16, cell_format="Bonxai::Occupancy::CellOcc,2,4")
    (tmp_path / MANIFEST_NAME).write_text(manifest.to_text())
    with pytest.raises(StoreMismatchError, match="cell format"):
        FileChunkStore(tmp_path, resolution=0.1, chunk_size=1.6)


def test_geometry_arguments_go_together(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="both resolution and chunk_size"):
        FileChunkStore(tmp_path, resolution=0.1)


# --------------------------------------------------------------------------- inspect


def test_inspect_refuses_a_folder_that_holds_no_store(tmp_path: Path) -> None:
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "000001.pcd").write_bytes(b"not a chunk")
    with pytest.raises(StorageError, match="holds no chunk store"):
        inspect_chunks(tmp_path)
    # An empty store that has its manifest is a store with 0 chunks.
    FileChunkStore(tmp_path / "empty", resolution=0.1, chunk_size=1.6).close()
    assert inspect_chunks(tmp_path / "empty").chunks == []
