"""Streaming PLY/PCD export of a chunk store, read back with the tests' own parsers."""

from __future__ import annotations

import weakref
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rolling_bonxai.adapters.pcd import read_pcd_fields
from rolling_bonxai.errors import StorageError
from rolling_bonxai.export import export_store, pointcloud_files
from rolling_bonxai.export._store_reader import read_verified
from rolling_bonxai.folder_tools import export_ply
from rolling_bonxai.grid.bonxai_format import DecodedCells, encode_cells
from rolling_bonxai.grid.logodds import probability
from tests.export.helpers import (
    chunk_dirs,
    chunk_path,
    open_store,
    random_cells,
    read_pcd,
    read_ply,
    snapshot,
    sorted_rows,
    write_cpp_folder,
    write_manifest,
    write_store,
)

RES = 0.1
CHUNK = 1.6


def _xyz(rows: Any) -> np.ndarray:
    return np.stack([rows["x"], rows["y"], rows["z"]], axis=1).astype(np.float64)


def _centres(voxels: np.ndarray) -> np.ndarray:
    return ((voxels.astype(np.float64) + 0.5) * RES).astype(np.float32).astype(np.float64)


@pytest.fixture
def store(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    vox, lo = random_cells(3000, 20, seed=1)
    root = tmp_path / "store"
    write_store(root, vox, lo, resolution=RES, chunk_size=CHUNK)
    return root, vox, lo


def test_ply_occupied_round_trip(
    tmp_path: Path, store: tuple[Path, np.ndarray, np.ndarray]
) -> None:
    root, vox, lo = store
    before = snapshot(root)
    report = export_store(root, tmp_path / "map.ply")
    header, rows = read_ply(tmp_path / "map.ply")
    assert "format binary_little_endian 1.0" in header
    assert rows.dtype.names == ("x", "y", "z")
    expected = _centres(vox[lo > 0])
    assert report.points == report.occupied == expected.shape[0] == rows.shape[0]
    assert report.free == 0 and report.bad_chunks == ()
    assert report.chunks_read == len(list(root.glob("*_*_*")))
    np.testing.assert_array_equal(sorted_rows(_xyz(rows)), sorted_rows(expected))
    assert snapshot(root) == before, "export must not write to the store"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.ply", "store"], "no temp left"


def test_pcd_free_and_probability(
    tmp_path: Path, store: tuple[Path, np.ndarray, np.ndarray]
) -> None:
    root, vox, lo = store
    out = tmp_path / "map.pcd"
    report = export_store(root, out, fmt="pcd", include_free=True, with_probability=True)
    fields, rows = read_pcd(out)
    assert fields["FIELDS"] == ["x", "y", "z", "probability", "state"]
    assert fields["SIZE"] == ["4", "4", "4", "4", "1"]
    known = lo != 0
    assert report.points == rows.shape[0] == int(np.count_nonzero(known))
    assert report.occupied == int(np.count_nonzero(lo > 0))
    assert report.free == int(np.count_nonzero(lo < 0))
    # match each exported point to its cell by position
    exp_xyz = _centres(vox[known])
    exp_lo = lo[known]
    o_exp = np.lexsort(exp_xyz.T[::-1])
    got = _xyz(rows)
    o_got = np.lexsort(got.T[::-1])
    np.testing.assert_array_equal(got[o_got], exp_xyz[o_exp])
    np.testing.assert_array_equal(rows["state"][o_got], (exp_lo[o_exp] > 0).astype(np.uint8))
    want_p = np.array([probability(int(v)) for v in exp_lo[o_exp]], dtype=np.float32)
    np.testing.assert_allclose(rows["probability"][o_got], want_p, atol=2e-6)
    # the package's own PCD reader (used by replay) reads the file too
    fields_read = read_pcd_fields(out)
    assert set(fields_read) == {"x", "y", "z", "probability", "state"}
    np.testing.assert_array_equal(fields_read["state"], rows["state"])


def test_ascii_ply_and_pcd(tmp_path: Path, store: tuple[Path, np.ndarray, np.ndarray]) -> None:
    root, vox, lo = store
    expected = sorted_rows(_centres(vox[lo > 0]))
    _, ply = read_ply(_export(root, tmp_path / "a.ply", "ply"))
    _, pcd = read_pcd(_export(root, tmp_path / "a.pcd", "pcd"))
    np.testing.assert_allclose(sorted_rows(_xyz(ply)), expected, atol=1e-6)
    np.testing.assert_allclose(sorted_rows(_xyz(pcd)), expected, atol=1e-6)


def _export(root: Path, out: Path, fmt: str) -> Path:
    export_store(root, out, fmt=fmt, binary=False)  # type: ignore[arg-type]
    return out


@pytest.mark.parametrize("chunk_size_from", ["nowhere", "manifest", "argument"])
def test_bbox_filter(tmp_path: Path, chunk_size_from: str) -> None:
    vox, lo = random_cells(4000, 40, seed=2)
    root = tmp_path / "store"
    manifest = chunk_size_from == "manifest"
    chunks = write_store(root, vox, lo, resolution=RES, chunk_size=CHUNK, manifest=manifest)
    box = (-0.75, -1.0, -0.5, 0.85, 0.3, 2.0)
    size = CHUNK if chunk_size_from == "argument" else None
    report = export_store(root, tmp_path / "box.ply", bbox_m=box, chunk_size=size)
    _, rows = read_ply(tmp_path / "box.ply")
    centres = (vox.astype(np.float64) + 0.5) * RES
    inside = np.all((centres >= box[:3]) & (centres <= box[3:]), axis=1)
    expected = _centres(vox[inside & (lo > 0)])
    assert rows.shape[0] == report.points == expected.shape[0] > 0
    np.testing.assert_array_equal(sorted_rows(_xyz(rows)), sorted_rows(expected))
    if chunk_size_from != "nowhere":  # chunks outside the box are not even read
        assert report.chunks_outside_bbox > 0
        assert report.chunks_read + report.chunks_outside_bbox == len(chunks)
    else:
        assert report.chunks_outside_bbox == 0 and report.chunks_read == len(chunks)


def test_foreign_cells_dropped_when_chunk_size_known(tmp_path: Path) -> None:
    root = tmp_path / "cpp"
    # voxel 5 belongs to chunk 1 (chunk 1.0 m, 10 voxels); this file is chunk 0
    write_cpp_folder(root, {(0, 0, 0): [((4, 0, 0), 847325), ((5, 0, 0), 847325)]}, RES)
    assert export_store(root, tmp_path / "a.ply").points == 2
    report = export_store(root, tmp_path / "b.ply", chunk_size=1.0)
    assert (report.points, report.foreign_cells) == (1, 1)
    write_manifest(root, 0.2, 1.0)  # a manifest that disagrees with the chunk headers
    with pytest.raises(StorageError, match=r"resolution 0\.1 m but other chunks have 0\.2 m"):
        export_store(root, tmp_path / "c.ply")


def test_bad_bbox_and_format(tmp_path: Path, store: tuple[Path, np.ndarray, np.ndarray]) -> None:
    root, _, _ = store
    with pytest.raises(ValueError, match="x0,y0,z0 must be <= x1,y1,z1"):
        export_store(root, tmp_path / "x.ply", bbox_m=(1, 0, 0, 0, 1, 1))
    with pytest.raises(ValueError, match="fmt must be one of ply, pcd"):
        export_store(root, tmp_path / "x.ply", fmt="las")  # type: ignore[arg-type]
    assert not (tmp_path / "x.ply").exists()


def test_corrupt_chunks_reported_not_exported(
    tmp_path: Path, store: tuple[Path, np.ndarray, np.ndarray]
) -> None:
    root, vox, lo = store
    keys = chunk_dirs(root)
    flipped, truncated = keys[0], keys[1]
    f1 = chunk_path(root, flipped)
    data = bytearray(f1.read_bytes())
    data[-3] ^= 0x55  # a cell value changes: only the checksum can tell
    f1.write_bytes(bytes(data))
    f2 = chunk_path(root, truncated)
    f2.write_bytes(f2.read_bytes()[:-5])
    f2.with_suffix(".timestamp").unlink()  # C++ style: no stamp
    before = snapshot(root)

    report = export_store(root, tmp_path / "map.ply")
    bad = {b.key: b.reason for b in report.bad_chunks}
    assert set(bad) == {flipped, truncated}
    assert "checksum mismatch" in bad[flipped]
    assert "truncated" in bad[truncated]
    _, rows = read_ply(tmp_path / "map.ply")
    from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem

    owner = ChunkCoordinateSystem(RES, CHUNK).chunk_from_voxel(vox)
    good = ~(np.all(owner == flipped, axis=1) | np.all(owner == truncated, axis=1))
    expected = _centres(vox[good & (lo > 0)])
    np.testing.assert_array_equal(sorted_rows(_xyz(rows)), sorted_rows(expected))
    assert snapshot(root) == before, "bad files stay untouched"
    assert not (root / "_quarantine").exists()
    assert export_ply(root, tmp_path / "old.ply") == (expected.shape[0], 2)


def test_at_most_one_chunk_decoded_at_a_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    vox, lo = random_cells(6000, 48, seed=3)
    root = tmp_path / "store"
    chunks = write_store(root, vox, lo, resolution=RES, chunk_size=CHUNK)
    assert len(chunks) >= 40
    live = {"now": 0, "peak": 0, "calls": 0}
    real = read_verified

    def counted(key: tuple[int, int, int], path: Path) -> DecodedCells:
        cells = real(key, path)
        live["calls"] += 1
        live["now"] += 1
        live["peak"] = max(live["peak"], live["now"])
        weakref.finalize(cells, lambda: live.__setitem__("now", live["now"] - 1))
        return cells

    monkeypatch.setattr(pointcloud_files, "read_verified", counted)
    report = export_store(root, tmp_path / "map.pcd", fmt="pcd", include_free=True)
    assert live["calls"] == len(chunks) == report.chunks_read
    assert live["peak"] == 1, "a second chunk was decoded while one was still alive"
    assert live["now"] == 0
    assert report.points == int(np.count_nonzero(lo != 0))


def test_failed_export_leaves_old_output(
    tmp_path: Path, store: tuple[Path, np.ndarray, np.ndarray]
) -> None:
    root, _, _ = store
    out = tmp_path / "map.ply"
    out.write_bytes(b"previous export")
    # a chunk at another resolution makes the export fail half-way
    other = np.array([[900, 0, 0]], dtype=np.int32)
    with open_store(root) as writer:
        writer.write((99, 0, 0), encode_cells(other, np.array([5], np.int32), 0.2), 1)
    with pytest.raises(StorageError, match="export one map at a time"):
        export_store(root, out)
    assert out.read_bytes() == b"previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.ply", "store"]
    with pytest.raises(StorageError, match="cannot write"):
        export_store(tmp_path / "store", tmp_path / "missing" / "x.ply", bbox_m=(0, 0, 0, 0, 0, 0))


def test_cpp_folder_without_stamps_exports(tmp_path: Path) -> None:
    root = tmp_path / "cpp"
    write_cpp_folder(root, {(0, 0, 0): [((1, 2, 3), 847325), ((2, 2, 3), -405437)]}, RES)
    report = export_store(root, tmp_path / "m.ply", include_free=True)
    _, rows = read_ply(tmp_path / "m.ply")
    assert report.points == 2 and list(rows["state"]) == [1, 0]
    with pytest.raises(StorageError, match="not a folder"):
        export_store(tmp_path / "nope", tmp_path / "m.ply")
