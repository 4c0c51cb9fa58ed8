"""Upstream Bonxai ProbabilisticMap files: golden bytes built by hand from the upstream layout."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.errors import ChunkFormatError, StorageError
from rolling_bonxai.export import (
    UPSTREAM_CELL_TYPE_NAME,
    export_upstream,
    import_upstream,
    import_upstream_to_store,
)
from rolling_bonxai.export.upstream_bonxai import decode_upstream, encode_upstream
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.grid.occupancy import OccupancyMap
from tests.export.helpers import (
    mapped_room,
    random_cells,
    read_chunks,
    sorted_rows,
    write_store,
)


def _word(update_id: int, probability_log: int) -> bytes:
    """One CellT as GCC lays it out: update_id in bits 0..3, probability_log in bits 4..31."""
    return struct.pack("<I", ((probability_log << 4) | (update_id & 0xF)) & 0xFFFFFFFF)


def _golden(update_ids: tuple[int, int, int] = (0, 0, 0)) -> bytes:
    """SPEC C §1.3's worked example (3 cells, 2 roots) with 4-byte upstream cells."""
    header = b"Bonxai::VoxelGrid<Bonxai::ProbabilisticMap::CellT,2,3>(0.100000)\n"
    body = struct.pack("<I", 2)
    # root (-32, 0, -32): inner slot 55, leaf index 339 -> word 5, bit 19
    body += struct.pack("<3iQ", -32, 0, -32, 1 << 55)
    leaf = [0] * 8
    leaf[5] = 1 << 19
    body += struct.pack("<8Q", *leaf) + _word(update_ids[2], 28)
    # root (0, 0, 0): inner slot 0, leaf bits 0 and 209 (word 3, bit 17)
    body += struct.pack("<3iQ", 0, 0, 0, 1)
    leaf = [0] * 8
    leaf[0], leaf[3] = 1, 1 << 17
    body += struct.pack("<8Q", *leaf) + _word(update_ids[0], 847297)
    body += _word(update_ids[1], -405465)
    return header + body


VOX = np.array([[0, 0, 0], [1, 2, 3], [-5, 10, -3]], dtype=np.int32)
LOGODDS = np.array([847297, -405465, 28], dtype=np.int32)


def test_encode_matches_golden_bytes() -> None:
    data, clamped = encode_upstream(VOX, LOGODDS, 0.1)
    assert clamped == 0
    assert data == _golden()
    assert UPSTREAM_CELL_TYPE_NAME == "Bonxai::ProbabilisticMap::CellT"
    # same container as our CellOcc files, 4 bytes per cell less: 256 - 3 * 4
    assert len(data) == 256 - 3 * 4 + len("ProbabilisticMap::CellT") - len("Occupancy::CellOcc")


def test_decode_golden_ignores_update_id_and_sign_extends() -> None:
    voxels, logodds, res = decode_upstream(_golden(update_ids=(3, -1, 7)))
    assert res == 0.1
    order = np.lexsort(voxels.T[::-1])
    want = np.lexsort(VOX.T[::-1])
    np.testing.assert_array_equal(voxels[order], VOX[want])
    np.testing.assert_array_equal(logodds[order], LOGODDS[want])


def test_28_bit_range_is_clamped() -> None:
    vox = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=np.int32)
    lo = np.array([2**27, -(2**27) - 5, 2**27 - 1], dtype=np.int32)
    data, clamped = encode_upstream(vox, lo, 0.05)
    assert clamped == 2
    _, back, _ = decode_upstream(data)
    assert back.tolist() == [2**27 - 1, -(2**27), 2**27 - 1]


def test_files_are_not_interchangeable(tmp_path: Path) -> None:
    m = OccupancyMap(0.1)
    m.set_cells(VOX, LOGODDS)
    ours = tmp_path / "ours.bonxai"
    m.save(ours)
    with pytest.raises(ChunkFormatError, match="Rolling-Bonxai chunk file"):
        import_upstream(ours)
    with pytest.raises(ChunkFormatError, match="DataT does not match"):
        decode_cells(_golden())


def test_map_round_trip(tmp_path: Path) -> None:
    m = mapped_room()
    report = export_upstream(m, tmp_path / "room.bonxai")
    voxels, logodds, res = import_upstream(tmp_path / "room.bonxai")
    assert res == m.resolution and report.cells == m.active_cell_count == voxels.shape[0]
    assert report.clamped == 0
    np.testing.assert_array_equal(m.logodds_at(voxels), logodds)


def test_store_round_trip_and_import_to_store(tmp_path: Path) -> None:
    vox, lo = random_cells(2500, 30, seed=5)
    src = tmp_path / "src"
    write_store(src, vox, lo, resolution=0.05, chunk_size=0.8)
    up = tmp_path / "map.bonxai"
    report = export_upstream(src, up)
    assert report.cells == vox.shape[0] and report.bad_chunks == ()
    voxels, logodds, res = import_upstream(up)
    assert res == 0.05
    got = np.column_stack([voxels, logodds])
    want = np.column_stack([vox, lo])
    np.testing.assert_array_equal(sorted_rows(got), sorted_rows(want))

    dst = tmp_path / "dst"
    imported = import_upstream_to_store(up, dst, chunk_size=1.0, now_ns=7)
    assert imported.cells == vox.shape[0]
    cs = ChunkCoordinateSystem(0.05, 1.0)
    chunks = read_chunks(dst)
    assert imported.chunks_written == len(chunks)
    parts = []
    for key, cells in chunks.items():
        lo_b, hi_b = cs.chunk_voxel_bounds(key)
        assert np.all((cells.voxels >= lo_b) & (cells.voxels < hi_b)), "cells in their A6 chunk"
        parts.append(np.column_stack([cells.voxels, cells.logodds]))
    np.testing.assert_array_equal(sorted_rows(np.concatenate(parts)), sorted_rows(want))
    with pytest.raises(StorageError, match="already holds chunks"):
        import_upstream_to_store(up, dst, chunk_size=1.0)


def test_truncated_upstream_file(tmp_path: Path) -> None:
    data = _golden()
    for cut in (10, 70, len(data) - 1):
        with pytest.raises(ChunkFormatError, match=r"truncated|no header|root count"):
            decode_upstream(data[:cut])
    with pytest.raises(StorageError, match="cannot read"):
        import_upstream(tmp_path / "missing.bonxai")
