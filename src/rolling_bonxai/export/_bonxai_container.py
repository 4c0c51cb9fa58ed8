r"""Bonxai's grid container for any fixed-size cell, in NumPy (SPEC C §1.3).

The container is the one of ``Bonxai::Serialize`` with inner bits 2 and leaf bits 3; only the
cell bytes differ between cell types::

    "Bonxai::VoxelGrid<TYPE,2,3>(%lf)\n"
    uint32 root_count
    per root:  int32 x, y, z; uint64 inner mask
               per set inner bit, ascending: uint64 leaf mask x 8,
                   per set leaf bit, ascending: the cell's raw bytes

``grid/bonxai_format.py`` has the fast numba codec for our 8-byte ``CellOcc``; this module
serves the other cell layouts (upstream ``ProbabilisticMap::CellT``: 4 bytes) and is vectorised
for writing. Roots are written sorted by (x, y, z).
"""

from __future__ import annotations

import logging
import math
from typing import Final

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.errors import ChunkFormatError

__all__ = ["pack_grid", "parse_header", "unpack_grid"]

log = logging.getLogger(__name__)

_PREFIX: Final = b"Bonxai::VoxelGrid<"
_INNER_BITS: Final = 2
_LEAF_BITS: Final = 3
_ROOT_BITS: Final = _INNER_BITS + _LEAF_BITS
_ROOT_HEAD: Final = 12 + 8
_LEAF_HEAD: Final = 64
_MAX_HEADER: Final = 256


def _header(type_name: str, resolution: float) -> bytes:
    res = float(resolution)
    if not math.isfinite(res) or res <= 0.0:
        raise ValueError(f"resolution must be finite and > 0, got {resolution!r}")
    text = "%f" % res  # noqa: UP031 - printf %lf semantics are the point
    if float(text) <= 0.0:
        raise ValueError(f"resolution {resolution!r} prints as {text} (six decimals)")
    return f"Bonxai::VoxelGrid<{type_name},{_INNER_BITS},{_LEAF_BITS}>({text})\n".encode("ascii")


def pack_grid(
    type_name: str, resolution: float, voxels: NDArray[np.int32], cells: NDArray[np.uint8]
) -> bytes:
    """Serialize cells into the Bonxai container.

    Args:
        type_name: The demangled C++ cell type written in the header.
        resolution: Voxel edge in metres (written with six decimals).
        voxels: (K, 3) int32 unique global voxel indices.
        cells: (K, S) uint8 raw bytes of each cell, S bytes per cell.

    Returns:
        The serialized grid.

    Raises:
        ValueError: On shape mismatches or duplicate voxels.
    """
    header = _header(type_name, resolution)
    vox = np.ascontiguousarray(voxels, dtype=np.int32).reshape(-1, 3)
    k = vox.shape[0]
    raw = np.ascontiguousarray(cells, dtype=np.uint8)
    if raw.ndim != 2 or raw.shape[0] != k:
        raise ValueError(f"cells must have shape ({k}, S), got {raw.shape}")
    cell_bytes = raw.shape[1]
    if cell_bytes % 4:
        raise ValueError(f"cells must be a whole number of 4-byte words, got {cell_bytes} bytes")
    if k == 0:
        return header + b"\x00\x00\x00\x00"
    # int32 arithmetic keeps the temporaries small (the map is held whole here).
    root = vox >> _ROOT_BITS
    inner = np.zeros(k, dtype=np.int32)
    leaf = np.zeros(k, dtype=np.int32)
    for axis in range(3):
        inner |= ((vox[:, axis] >> _LEAF_BITS) & ((1 << _INNER_BITS) - 1)) << (axis * _INNER_BITS)
        leaf |= (vox[:, axis] & ((1 << _LEAF_BITS) - 1)) << (axis * _LEAF_BITS)
    order = np.lexsort((leaf, inner, root[:, 2], root[:, 1], root[:, 0]))
    root, inner, leaf = root[order], inner[order], leaf[order]
    words = raw.view("<u4")[order]  # (K, cell_bytes / 4)
    del order

    new_root = np.ones(k, dtype=bool)
    new_root[1:] = np.any(root[1:] != root[:-1], axis=1)
    new_leaf = new_root.copy()
    new_leaf[1:] |= inner[1:] != inner[:-1]
    repeated = ~new_leaf[1:] & (leaf[1:] == leaf[:-1])
    if repeated.any():
        first = int(np.flatnonzero(repeated)[0]) + 1
        r, i, lf = root[first], int(inner[first]), int(leaf[first])
        voxel = tuple(
            int(r[a]) * 32 + ((i >> (2 * a)) & 3) * 8 + ((lf >> (3 * a)) & 7) for a in range(3)
        )
        raise ValueError(f"duplicate voxel {voxel} in voxels")
    root_starts = np.flatnonzero(new_root)
    leaf_first = np.flatnonzero(new_leaf)
    n_roots, n_leaves = root_starts.shape[0], leaf_first.shape[0]
    leaf_id = np.cumsum(new_leaf, dtype=np.int64) - 1  # per cell
    leaf_root = np.cumsum(new_root, dtype=np.int64)[leaf_first] - 1  # per leaf
    leaf_count = np.diff(np.r_[leaf_first, k])

    # Everything is a whole number of 4-byte words: the root count (1), a root head (5), a
    # leaf head (16) and each cell (w); so the body is built as little-endian uint32 words.
    w = cell_bytes // 4
    root_head, leaf_head = _ROOT_HEAD // 4, _LEAF_HEAD // 4
    leaf_elem = leaf_root + np.arange(n_leaves) + 1  # file order: root head, its leaves
    root_elem = np.arange(n_roots) + np.searchsorted(leaf_root, np.arange(n_roots))
    sizes = np.zeros(n_roots + n_leaves, dtype=np.int64)
    sizes[root_elem] = root_head
    sizes[leaf_elem] = leaf_head + w * leaf_count
    offsets = 1 + np.concatenate(([0], np.cumsum(sizes)[:-1]))
    body = np.zeros(1 + int(sizes.sum()), dtype="<u4")
    body[0] = n_roots

    root_rec = np.zeros(n_roots, dtype=np.dtype([("key", "<i4", 3), ("mask", "<u8")]))
    root_rec["key"] = root[root_starts] << _ROOT_BITS
    inner_bits = np.left_shift(np.uint64(1), inner[leaf_first].astype(np.uint64))
    np.bitwise_or.at(root_rec["mask"], leaf_root, inner_bits)
    _scatter(body, offsets[root_elem], root_rec.view("<u4").reshape(n_roots, root_head))

    leaf_masks = np.zeros((n_leaves, 8), dtype="<u8")
    np.bitwise_or.at(
        leaf_masks,
        (leaf_id, leaf >> 6),
        np.left_shift(np.uint64(1), (leaf & 63).astype(np.uint64)),
    )
    _scatter(body, offsets[leaf_elem], leaf_masks.view("<u4").reshape(n_leaves, leaf_head))
    del root, inner, leaf
    cell_start = offsets[leaf_elem][leaf_id] + leaf_head
    cell_start += w * (np.arange(k) - leaf_first[leaf_id])
    for j in range(w):
        body[cell_start + j] = words[:, j]
    return header + body.tobytes()


def _scatter(body: NDArray[np.uint32], starts: NDArray[np.int64], rows: NDArray[np.uint32]) -> None:
    """``body[starts[i] : starts[i] + width] = rows[i]`` for every row."""
    width = rows.shape[1]
    body[starts[:, None] + np.arange(width)] = rows


def parse_header(data: bytes, source: str) -> tuple[str, float, int]:
    """Read the header line: ``(type name, resolution, offset of the body)``.

    Raises:
        ChunkFormatError: On a missing newline, wrong prefix, bits other than 2/3 or a bad
            resolution.
    """
    nl = data.find(b"\n", 0, _MAX_HEADER)
    if nl < 0:
        raise ChunkFormatError(f"{source}: no header line in the first {_MAX_HEADER} bytes")
    line = data[:nl]
    if not line.startswith(_PREFIX):
        raise ChunkFormatError(
            f"{source}: not a Bonxai grid: header must start with {_PREFIX!r}, got {line[:40]!r}"
        )
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError as err:
        raise ChunkFormatError(f"{source}: header line is not ASCII") from err
    body = text[len(_PREFIX) :]
    gt, op, cp = body.rfind(">"), body.rfind("("), body.rfind(")")
    parts = body[:gt].rsplit(",", 2) if gt >= 0 else []
    if len(parts) != 3 or op != gt + 1 or cp < op or body[cp + 1 :].strip():
        raise ChunkFormatError(
            f"{source}: malformed header {text!r}: expected 'Bonxai::VoxelGrid<TYPE,IB,LB>(RES)'"
        )
    type_name, ib, lb = parts
    if ib.strip() != str(_INNER_BITS) or lb.strip() != str(_LEAF_BITS):
        raise ChunkFormatError(
            f"{source}: inner/leaf bits {ib.strip()}/{lb.strip()} unsupported: only "
            f"{_INNER_BITS}/{_LEAF_BITS} (Bonxai's defaults) are supported"
        )
    try:
        resolution = float(body[op + 1 : cp])
    except ValueError as err:
        raise ChunkFormatError(
            f"{source}: resolution {body[op + 1 : cp]!r} is not a number"
        ) from err
    if not math.isfinite(resolution) or resolution <= 0.0:
        raise ChunkFormatError(f"{source}: resolution {resolution!r} must be finite and > 0")
    return type_name, resolution, nl + 1


def unpack_grid(
    data: bytes, start: int, cell_bytes: int, source: str
) -> tuple[NDArray[np.int32], NDArray[np.uint8]]:
    """Parse the body after the header: every cell's voxel and raw bytes.

    Every count is checked against the bytes that remain before anything is read.

    Args:
        data: The whole file.
        start: Offset of the body (after the header newline).
        cell_bytes: Bytes per cell.
        source: Name for messages.

    Returns:
        (K, 3) int32 voxels and (K, cell_bytes) uint8 cell bytes, in file order.

    Raises:
        ChunkFormatError: On truncation, misaligned or repeated roots.
    """
    size = len(data)
    pos = start

    def need(n: int, what: str) -> None:
        if pos + n > size:
            raise ChunkFormatError(
                f"{source}: byte {pos}: truncated: {what} needs {n} bytes but only "
                f"{size - pos} remain"
            )

    need(4, "root count")
    n_roots = int(np.frombuffer(data, "<u4", 1, pos)[0])
    pos += 4
    if n_roots * _ROOT_HEAD > size - pos:
        raise ChunkFormatError(
            f"{source}: byte {pos - 4}: root count {n_roots} needs at least "
            f"{n_roots * _ROOT_HEAD} bytes but only {size - pos} remain"
        )
    voxel_parts: list[NDArray[np.int32]] = []
    cell_parts: list[NDArray[np.uint8]] = []
    seen: set[tuple[int, int, int]] = set()
    for r in range(n_roots):
        need(_ROOT_HEAD, f"root {r} key and inner mask")
        key = tuple(int(c) for c in np.frombuffer(data, "<i4", 3, pos))
        mask = int(np.frombuffer(data, "<u8", 1, pos + 12)[0])
        pos += _ROOT_HEAD
        if any(c & ((1 << _ROOT_BITS) - 1) for c in key):
            raise ChunkFormatError(f"{source}: root {r} key {key} is not a multiple of 32")
        if key in seen:
            raise ChunkFormatError(f"{source}: root {r} key {key} appears twice")
        seen.add((key[0], key[1], key[2]))
        for inner in range(64):
            if not (mask >> inner) & 1:
                continue
            need(_LEAF_HEAD, f"leaf mask of root {key} inner slot {inner}")
            words = np.frombuffer(data, "<u8", 8, pos)
            pos += _LEAF_HEAD
            bits = np.unpackbits(words.view(np.uint8), bitorder="little")
            leaves = np.flatnonzero(bits)
            n = int(leaves.shape[0])
            need(n * cell_bytes, f"{n} cells of root {key} inner slot {inner}")
            raw = np.frombuffer(data, np.uint8, n * cell_bytes, pos).reshape(n, cell_bytes)
            pos += n * cell_bytes
            ix, iy, iz = inner & 3, (inner >> 2) & 3, (inner >> 4) & 3
            lx, ly, lz = leaves & 7, (leaves >> 3) & 7, (leaves >> 6) & 7
            vox = np.stack(
                (key[0] + ix * 8 + lx, key[1] + iy * 8 + ly, key[2] + iz * 8 + lz), axis=1
            ).astype(np.int32)
            voxel_parts.append(vox)
            cell_parts.append(raw.copy())
    if pos < size:
        log.debug("%s: ignoring %d trailing bytes after the grid body", source, size - pos)
    if not voxel_parts:
        return np.zeros((0, 3), np.int32), np.zeros((0, cell_bytes), np.uint8)
    return np.concatenate(voxel_parts), np.concatenate(cell_parts)
