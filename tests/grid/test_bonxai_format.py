"""Bonxai CellOcc binary format: golden bytes from SPEC C §1.3, round trips, rejections."""

from __future__ import annotations

import contextlib
import struct
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rolling_bonxai.errors import ChunkFormatError
from rolling_bonxai.grid import _kernels
from rolling_bonxai.grid.bonxai_format import (
    CELL_DTYPE,
    DecodedCells,
    decode_cells,
    encode_cells,
    format_header,
)

HEADER_01 = b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(0.100000)\n"

# The worked example of C §1.3.
EX_VOXELS = np.array([[0, 0, 0], [1, 2, 3], [-5, 10, -3]], dtype=np.int32)
EX_LOGODDS = np.array([847297, -405465, 28], dtype=np.int32)
EX_IDS = np.array([2, 1, 4], dtype=np.int32)


def _leaf_words(bits: dict[int, int]) -> bytes:
    """Eight little-endian uint64 words with ``bits[word] = bit index``."""
    words = [0] * 8
    for word, bit in bits.items():
        words[word] |= 1 << bit
    return struct.pack("<8Q", *words)


# Root (-32, 0, -32): inner slot 55, leaf index 339 -> word 5 bit 19, one cell {4, 28}.
ROOT_A = (
    struct.pack("<3i", -32, 0, -32)
    + struct.pack("<Q", 1 << 55)
    + _leaf_words({5: 19})
    + bytes.fromhex("04000000 1c000000")
)
# Root (0, 0, 0): inner slot 0, leaf bits 0 and 209 -> word 0 bit 0, word 3 bit 17.
ROOT_B = (
    struct.pack("<3i", 0, 0, 0)
    + struct.pack("<Q", 1 << 0)
    + _leaf_words({0: 0, 3: 17})
    + bytes.fromhex("02000000 c1ed0c00")
    + bytes.fromhex("01000000 27d0f9ff")
)
GOLDEN_CPP_ORDER = HEADER_01 + struct.pack("<I", 2) + ROOT_A + ROOT_B


def _root_blocks(data: bytes) -> dict[tuple[int, int, int], bytes]:
    """Split a serialized grid into per-root byte blocks keyed by root key."""
    pos = data.index(b"\n") + 1
    (n_roots,) = struct.unpack_from("<I", data, pos)
    pos += 4
    blocks: dict[tuple[int, int, int], bytes] = {}
    for _ in range(n_roots):
        start = pos
        key = struct.unpack_from("<3i", data, pos)
        (inner,) = struct.unpack_from("<Q", data, pos + 12)
        pos += 20
        for _leaf in range(bin(inner).count("1")):
            words = struct.unpack_from("<8Q", data, pos)
            pos += 64 + 8 * sum(bin(w).count("1") for w in words)
        blocks[(key[0], key[1], key[2])] = data[start:pos]
    assert pos == len(data)
    return blocks


def _sorted_cells(d: DecodedCells) -> list[tuple[int, int, int, int, int]]:
    return sorted(
        (int(v[0]), int(v[1]), int(v[2]), int(lo), int(i))
        for v, lo, i in zip(d.voxels, d.logodds, d.update_ids, strict=True)
    )


def test_golden_worked_example() -> None:
    assert len(GOLDEN_CPP_ORDER) == 256
    assert len(HEADER_01) == 60
    ours = encode_cells(EX_VOXELS, EX_LOGODDS, 0.1, update_ids=EX_IDS)
    assert len(ours) == 256
    assert ours[:64] == GOLDEN_CPP_ORDER[:64]
    # Root order is free; our writer sorts (x, y, z) which happens to match the C++ output.
    assert _root_blocks(ours) == {(-32, 0, -32): ROOT_A, (0, 0, 0): ROOT_B}
    assert ours == GOLDEN_CPP_ORDER
    want = _sorted_cells(decode_cells(GOLDEN_CPP_ORDER))
    assert _sorted_cells(decode_cells(ours)) == want
    assert want == [(-5, 10, -3, 28, 4), (0, 0, 0, 847297, 2), (1, 2, 3, -405465, 1)]


def test_golden_other_root_order_decodes() -> None:
    swapped = HEADER_01 + struct.pack("<I", 2) + ROOT_B + ROOT_A
    d = decode_cells(swapped)
    assert d.resolution == 0.1 and d.inner_bits == 2 and d.leaf_bits == 3
    assert _sorted_cells(d) == _sorted_cells(decode_cells(GOLDEN_CPP_ORDER))
    # File order: root by root, ascending inner then leaf index.
    assert d.voxels.tolist() == [[0, 0, 0], [1, 2, 3], [-5, 10, -3]]
    assert d.voxels.dtype == np.int32 and d.logodds.dtype == np.int32
    assert d.update_ids.dtype == np.int32


def test_sizes() -> None:
    empty = encode_cells(np.zeros((0, 3), np.int32), np.zeros(0, np.int32), 0.1)
    assert empty == HEADER_01 + b"\x00\x00\x00\x00"
    assert len(empty) == 64
    for res in (0.1, 0.2):
        assert len(encode_cells(EX_VOXELS, EX_LOGODDS, res)) == 256
    d = decode_cells(empty)
    assert d.voxels.shape == (0, 3) and d.logodds.shape == (0,)


def test_update_ids_default_zero() -> None:
    d = decode_cells(encode_cells(EX_VOXELS, EX_LOGODDS, 0.1))
    assert d.update_ids.tolist() == [0, 0, 0]


def test_cell_dtype() -> None:
    assert CELL_DTYPE.itemsize == 8
    assert CELL_DTYPE.names == ("update_id", "logodds")


@pytest.mark.parametrize(
    ("res", "text"),
    [(0.1, "0.100000"), (0.05, "0.050000"), (0.123456789, "0.123457"), (2.0, "2.000000")],
)
def test_header_format(res: float, text: str) -> None:
    expected = f"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>({text})\n".encode()
    assert format_header(res) == expected


@pytest.mark.parametrize("res", [0.0, -0.1, float("nan"), float("inf"), 1e-7, 5e-5, 2e4])
def test_header_rejects_bad_resolution(res: float) -> None:
    with pytest.raises(ValueError, match="resolution"):
        format_header(res)


def test_a_packer_that_misses_its_body_raises_instead_of_returning_bytes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A packer disagreeing with the layout count (a bug) never yields a file."""
    real = _kernels.bonxai_pack
    monkeypatch.setattr(_kernels, "bonxai_pack", lambda *args: real(*args) - 8)
    with pytest.raises(RuntimeError, match="packer wrote"):
        encode_cells(EX_VOXELS, EX_LOGODDS, 0.1)


def test_encode_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="duplicate voxel"):
        encode_cells(np.array([[1, 2, 3], [0, 0, 0], [1, 2, 3]]), np.zeros(3, np.int32), 0.1)
    with pytest.raises(ValueError, match="shape"):
        encode_cells(np.zeros((3, 2), np.int32), np.zeros(3, np.int32), 0.1)
    with pytest.raises(ValueError, match="shape"):
        encode_cells(EX_VOXELS, np.zeros(2, np.int32), 0.1)
    with pytest.raises(ValueError, match="int32"):
        encode_cells(np.array([[2**31, 0, 0]], np.int64), np.zeros(1, np.int32), 0.1)
    with pytest.raises(ValueError, match="integer"):
        encode_cells(EX_VOXELS.astype(np.float64), EX_LOGODDS, 0.1)


def test_header_accepts_cpp_variants() -> None:
    body = GOLDEN_CPP_ORDER[len(HEADER_01) :]
    for header in (
        b"Bonxai::VoxelGrid<struct Bonxai::Occupancy::CellOcc,2,3>(0.100000)\n",
        b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(0.1)\n",
        b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(1e-1)\r\n",
    ):
        d = decode_cells(header + body)
        assert d.resolution == pytest.approx(0.1)
        assert len(d.voxels) == 3


def test_trailing_bytes_accepted(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("DEBUG", logger="rolling_bonxai.grid.bonxai_format"):
        d = decode_cells(GOLDEN_CPP_ORDER + b"junk", source="x.chunk")
    assert len(d.voxels) == 3
    assert "trailing" in caplog.text


def test_accepts_bytearray_and_memoryview() -> None:
    for buf in (bytearray(GOLDEN_CPP_ORDER), memoryview(GOLDEN_CPP_ORDER)):
        assert _sorted_cells(decode_cells(buf)) == _sorted_cells(decode_cells(GOLDEN_CPP_ORDER))


_INT32 = st.integers(-(2**31), 2**31 - 1)
_NEAR_EDGE = st.one_of(
    st.integers(-(2**31), -(2**31) + 70),
    st.integers(2**31 - 70, 2**31 - 1),
    st.integers(-70, 70),
    _INT32,
)


@settings(max_examples=150, deadline=None)
@given(
    cells=st.dictionaries(
        st.tuples(_NEAR_EDGE, _NEAR_EDGE, _NEAR_EDGE),
        st.tuples(_INT32, _INT32),
        max_size=60,
    ),
    res=st.sampled_from([0.05, 0.1, 0.2, 1.0]),
)
def test_round_trip(cells: dict[tuple[int, int, int], tuple[int, int]], res: float) -> None:
    keys = list(cells)
    voxels = np.array(keys, dtype=np.int32).reshape(-1, 3)
    logodds = np.array([cells[k][0] for k in keys], dtype=np.int32)
    ids = np.array([cells[k][1] for k in keys], dtype=np.int32)
    data = encode_cells(voxels, logodds, res, update_ids=ids)
    d = decode_cells(data)
    assert d.resolution == float(f"{res:f}")
    got = {
        (int(v[0]), int(v[1]), int(v[2])): (int(lo), int(i))
        for v, lo, i in zip(d.voxels, d.logodds, d.update_ids, strict=True)
    }
    assert got == cells
    # Deterministic: the input order does not matter.
    perm = np.arange(len(keys))[::-1]
    assert encode_cells(voxels[perm], logodds[perm], res, update_ids=ids[perm]) == data


def test_round_trip_dense_block() -> None:
    rng = np.random.default_rng(7)
    full = np.stack(np.meshgrid(*[np.arange(-40, 40)] * 3, indexing="ij"), -1).reshape(-1, 3)
    grid = full[rng.random(len(full)) < 0.3].astype(np.int32)
    logodds = rng.integers(-(2**31), 2**31, len(grid)).astype(np.int32)
    d = decode_cells(encode_cells(grid, logodds, 0.1))
    order_in = np.lexsort(grid.T[::-1])
    order_out = np.lexsort(d.voxels.T[::-1])
    np.testing.assert_array_equal(d.voxels[order_out], grid[order_in])
    np.testing.assert_array_equal(d.logodds[order_out], logodds[order_in])


def test_every_truncation_raises() -> None:
    data = encode_cells(EX_VOXELS, EX_LOGODDS, 0.1)
    for n in range(len(data)):
        with pytest.raises(ChunkFormatError, match=r"t\.chunk: byte \d+"):
            decode_cells(data[:n], source="t.chunk")


def test_truncation_message_names_offset_and_need() -> None:
    with pytest.raises(ChunkFormatError) as info:
        decode_cells(GOLDEN_CPP_ORDER[:255], source="a/b.chunk")
    msg = str(info.value)
    assert msg.startswith("a/b.chunk: byte 240:")
    assert "2 cells of root (0, 0, 0) inner slot 0 needs 16 bytes but only 15 remain" in msg


@pytest.mark.parametrize(
    ("header", "what"),
    [
        (b"Bonxai::VoxelGrod<Bonxai::Occupancy::CellOcc,2,3>(0.100000)\n", "must start"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcX,2,3>(0.100000)\n", "cell type"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,3,3>(0.100000)\n", "inner bits 3"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,4>(0.100000)\n", "leaf bits 4"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,x,3>(0.100000)\n", "not a decimal integer"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,+2,3>(0.100000)\n", "not a decimal"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,0_2,3>(0.100000)\n", "not a decimal"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(1_0)\n", "not a plain decimal"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(1e-320)\n", "outside [0.0001"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(0.000010)\n", "outside [0.0001"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(1e5)\n", "outside [0.0001"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>( 0.1)\n", "not a plain decimal"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(0x1p-3)\n", "not a plain decimal"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(0.000000)\n", "outside [0.0001"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(-0.10000)\n", "not a plain decimal"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(nan)\n", "not a plain decimal"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(inf)\n", "not a plain decimal"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(0.1x0000)\n", "not a plain decimal"),
        (
            b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(" + b"9" * 300 + b")\n",
            "no header line",
        ),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>[0.100000]\n", "malformed"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(0.100000)x\n", "after the resol"),
        (b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc\xff,2,3>(0.1)\n", "not ASCII"),
    ],
)
def test_bad_header_rejected(header: bytes, what: str) -> None:
    body = GOLDEN_CPP_ORDER[len(HEADER_01) :]
    with pytest.raises(ChunkFormatError, match=r"^h\.chunk: byte \d+: ") as info:
        decode_cells(header + body, source="h.chunk")
    assert what in str(info.value)


def test_missing_newline() -> None:
    with pytest.raises(ChunkFormatError, match="no terminating newline"):
        decode_cells(HEADER_01[:-1])


def test_header_byte_flips_never_crash() -> None:
    """Flip every bit of the header: each result is a ChunkFormatError or a valid grid."""
    for i in range(len(HEADER_01)):
        for bit in range(8):
            buf = bytearray(GOLDEN_CPP_ORDER)
            buf[i] ^= 1 << bit
            try:
                d = decode_cells(bytes(buf))
            except ChunkFormatError:
                continue
            assert d.resolution > 0 and len(d.voxels) == 3  # e.g. a digit of the resolution


def test_absurd_root_count_fails_fast() -> None:
    data = HEADER_01 + struct.pack("<I", 0xFFFFFFFF) + b"\x00" * 100
    tracemalloc.start()
    try:
        with pytest.raises(ChunkFormatError, match="root count 4294967295 needs at least"):
            decode_cells(data, source="big.chunk")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000


def test_missing_cell_bytes_for_set_leaf_bit() -> None:
    # A leaf mask with all 512 bits set but only one cell present.
    data = (
        HEADER_01 + struct.pack("<I", 1) + struct.pack("<3iQ", 0, 0, 0, 1) + b"\xff" * 64 + bytes(8)
    )
    with pytest.raises(ChunkFormatError, match=r"512 cells .* needs 4096 bytes but only 8"):
        decode_cells(data)


def test_misaligned_and_repeated_root_rejected() -> None:
    misaligned = HEADER_01 + struct.pack("<I", 1) + struct.pack("<3iQ", 3, 0, 0, 0)
    with pytest.raises(ChunkFormatError, match="not a multiple of 32"):
        decode_cells(misaligned)
    twice = HEADER_01 + struct.pack("<I", 2) + ROOT_B + ROOT_B
    with pytest.raises(ChunkFormatError, match="appears twice"):
        decode_cells(twice)


def test_random_corruption_never_raises_other_errors() -> None:
    rng = np.random.default_rng(1)
    vox = rng.integers(-100, 100, (200, 3)).astype(np.int32)
    vox = np.unique(vox, axis=0)
    data = encode_cells(vox, np.arange(len(vox), dtype=np.int32), 0.1)
    for _ in range(300):
        buf = bytearray(data)
        for pos in rng.integers(len(HEADER_01), len(buf), 3):
            buf[int(pos)] = int(rng.integers(0, 256))
        with contextlib.suppress(ChunkFormatError):
            decode_cells(bytes(buf))
