"""Import of C++ Rolling-Bonxai folders: misplaced and duplicated voxels land in their A6 chunk."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.errors import StorageError
from rolling_bonxai.export import StoreView, import_cpp_folder
from rolling_bonxai.storage.timestamp_file import read_timestamp_file
from tests.export.helpers import read_chunks, snapshot, write_cpp_folder

RES = 0.1
CHUNK = 1.0  # 10 voxels: chunk 0 owns voxels [-5, 5), chunk 1 [5, 15), chunk -1 [-15, -5)
HIT, MISS = 847325, -405437  # C++ first hit / first miss (start value 28)

CPP_FILES: dict[tuple[int, int, int], list[tuple[tuple[int, int, int], int]]] = {
    (0, 0, 0): [
        ((0, 0, 0), HIT),
        ((1, 1, 1), MISS),
        ((4, 0, 0), MISS),  # duplicate: the copy in chunk 1 is stronger and wins
        ((5, 0, 0), HIT),  # owned by chunk 1, stored only here (positive boundary)
        ((2, 2, 2), 500_000),  # duplicate with a tie in |logodds|: this in-place copy wins
        ((-5, 1, 0), MISS),  # duplicate: the copy in chunk -1 is stronger
        ((5, 5, 0), 300_000),  # owned by chunk (1, 1, 0), which has no file
    ],
    (1, 0, 0): [
        ((6, 0, 0), HIT),
        ((4, 0, 0), HIT),
        ((2, 2, 2), -500_000),
        ((5, 1, 0), MISS),
        ((5, 5, 0), -400_000),  # both copies misplaced: the stronger one wins
    ],
    (-1, 0, 0): [
        ((-6, 0, 0), MISS),
        ((-5, 0, 0), HIT),  # the C++ corner rule puts voxel -5 (corner -0.5 m) in chunk -1
        ((-5, 1, 0), HIT),
    ],
}
EXPECTED = {
    (0, 0, 0): {
        (0, 0, 0): HIT,
        (1, 1, 1): MISS,
        (4, 0, 0): HIT,
        (2, 2, 2): 500_000,
        (-5, 1, 0): HIT,
        (-5, 0, 0): HIT,
    },
    (1, 0, 0): {(5, 0, 0): HIT, (6, 0, 0): HIT, (5, 1, 0): MISS},
    (-1, 0, 0): {(-6, 0, 0): MISS},
    (1, 1, 0): {(5, 5, 0): -400_000},
}


def _read_store(root: Path) -> dict[tuple[int, int, int], dict[tuple[int, int, int], int]]:
    out: dict[tuple[int, int, int], dict[tuple[int, int, int], int]] = {}
    for key, cells in read_chunks(root).items():
        out[key] = {
            (int(v[0]), int(v[1]), int(v[2])): int(lo)
            for v, lo in zip(cells.voxels, cells.logodds, strict=True)
        }
    return out


def test_exact_counts_and_placement(tmp_path: Path) -> None:
    src, dst = tmp_path / "cpp", tmp_path / "ours"
    write_cpp_folder(src, CPP_FILES, RES)
    before = snapshot(src)
    report = import_cpp_folder(src, dst, resolution=RES, chunk_size=CHUNK, now_ns=42)
    assert (report.chunks_read, report.chunks_written) == (3, 4)
    assert report.cells_read == 15
    assert report.cells_in_place == 8
    assert report.cells_foreign == 7
    assert report.cells_moved == 5  # (4,0,0), (5,0,0), (-5,1,0), (5,5,0), (-5,0,0)
    assert report.duplicate_voxels == 4
    assert report.duplicate_copies_dropped == 4
    assert report.cells_written == 11
    assert report.bad_chunks == ()
    assert _read_store(dst) == EXPECTED
    assert snapshot(src) == before, "the C++ folder is only read"
    stamp = read_timestamp_file(dst / "0_0_0" / "0_0_0.timestamp")
    assert stamp.integrity is not None and stamp.stamp.modified_ns == 42


def test_naive_reading_drops_misplaced_voxels(tmp_path: Path) -> None:
    src, dst = tmp_path / "cpp", tmp_path / "ours"
    write_cpp_folder(src, CPP_FILES, RES)
    import_cpp_folder(src, dst, resolution=RES, chunk_size=CHUNK)
    lost = np.array([[5, 0, 0], [5, 5, 0], [-5, 0, 0]])
    weaker = np.array([[4, 0, 0], [-5, 1, 0]])
    # before: reading the C++ folder as a store keeps only the cells each file owns
    naive = StoreView(src, chunk_size=CHUNK)
    assert naive.logodds_at(lost).tolist() == [0, 0, 0]
    assert naive.logodds_at(weaker).tolist() == [MISS, MISS]
    assert naive.occupied_voxels().shape[0] == 3  # (0,0,0), (2,2,2), (6,0,0)
    assert naive.foreign_cells == 7
    # after the import every voxel is found, with the duplicate rule's value
    view = StoreView(dst, chunk_size=CHUNK)
    assert view.logodds_at(lost).tolist() == [HIT, -400_000, HIT]
    assert view.logodds_at(weaker).tolist() == [HIT, HIT]
    assert view.occupied_voxels().shape[0] == 7
    assert view.foreign_cells == 0


def _cpp_chunk_of_corner(v: int) -> int:
    """C++ voxel -> chunk rule: roundToInt(corner / chunk_size), half away from zero."""
    x = (v * RES) / CHUNK
    return math.trunc(x + 0.5) if x >= 0 else math.trunc(x - 0.5)


def test_random_cpp_style_folder(tmp_path: Path) -> None:
    """Cells placed by the C++ corner rule, boundary voxels duplicated into the neighbour."""
    rng = np.random.default_rng(11)
    vox = np.unique(rng.integers(-25, 25, (4000, 3)), axis=0)
    lo = np.asarray(rng.integers(-2_000_000, 3_000_000, (vox.shape[0],)))
    files: dict[tuple[int, int, int], list[tuple[tuple[int, int, int], int]]] = {}
    truth: dict[tuple[int, int, int], int] = {}
    n_dups = 0
    vox_list: list[list[int]] = vox.tolist()
    lo_list: list[int] = lo.tolist()
    for v, lo_value in zip(vox_list, lo_list, strict=True):
        value = int(lo_value)
        key = (_cpp_chunk_of_corner(v[0]), _cpp_chunk_of_corner(v[1]), _cpp_chunk_of_corner(v[2]))
        files.setdefault(key, []).append(((v[0], v[1], v[2]), value))
        best = value
        if v[0] % 10 in (4, 5) and rng.random() < 0.5:  # a second, weaker copy next door
            other = (key[0] + (1 if v[0] % 10 == 4 else -1), key[1], key[2])
            weak = int(np.sign(value)) * max(abs(value) // 2, 0)
            files.setdefault(other, []).append(((v[0], v[1], v[2]), weak))
            n_dups += 1
        truth[(v[0], v[1], v[2])] = best
    src, dst = tmp_path / "cpp", tmp_path / "ours"
    write_cpp_folder(src, files, RES)
    report = import_cpp_folder(src, dst, resolution=RES, chunk_size=CHUNK)
    cs = ChunkCoordinateSystem(RES, CHUNK)
    owners = cs.chunk_from_voxel(vox)
    in_place = sum(
        1 for key, cells in files.items() for v, _ in cells if tuple(cs.chunk_from_voxel(v)) == key
    )
    assert report.cells_read == vox.shape[0] + n_dups
    assert report.cells_in_place == in_place
    assert report.cells_foreign == report.cells_read - in_place > 0
    assert report.cells_written == vox.shape[0]
    assert report.duplicate_voxels == n_dups > 0
    got = _read_store(dst)
    for key, cells in got.items():
        for voxel in cells:
            assert tuple(int(c) for c in cs.chunk_from_voxel(voxel)) == key
    flat = {voxel: value for cells in got.values() for voxel, value in cells.items()}
    assert flat == truth
    assert len(got) == len(np.unique(owners, axis=0))


def test_refusals(tmp_path: Path) -> None:
    src = tmp_path / "cpp"
    write_cpp_folder(src, CPP_FILES, RES)
    with pytest.raises(StorageError, match="is the source folder"):
        import_cpp_folder(src, src, resolution=RES, chunk_size=CHUNK)
    with pytest.raises(StorageError, match=r"resolution 0.1 m, not 0.2 m.*nothing was written"):
        import_cpp_folder(src, tmp_path / "a", resolution=0.2, chunk_size=1.0)
    assert not any((tmp_path / "a").glob("*_*_*"))
    import_cpp_folder(src, tmp_path / "b", resolution=RES, chunk_size=CHUNK)
    with pytest.raises(StorageError, match="already holds 4 chunks"):
        import_cpp_folder(src, tmp_path / "b", resolution=RES, chunk_size=CHUNK)
    with pytest.raises(StorageError, match="not a folder"):
        import_cpp_folder(tmp_path / "none", tmp_path / "c", resolution=RES, chunk_size=CHUNK)


def test_corrupt_source_chunk_is_listed(tmp_path: Path) -> None:
    src = tmp_path / "cpp"
    write_cpp_folder(src, CPP_FILES, RES)
    bad = src / "-1_0_0" / "-1_0_0.chunk"
    bad.write_bytes(bad.read_bytes()[:-3])
    report = import_cpp_folder(src, tmp_path / "ours", resolution=RES, chunk_size=CHUNK)
    assert [b.key for b in report.bad_chunks] == [(-1, 0, 0)]
    assert "truncated" in report.bad_chunks[0].reason
    assert report.cells_read == 12
    got = _read_store(tmp_path / "ours")
    assert (-1, 0, 0) not in got and got[(0, 0, 0)][(-5, 1, 0)] == MISS
