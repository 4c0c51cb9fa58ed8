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
    if k == 0:
        return header + b"\x00\x00\x00\x00"
    v = vox.astype(np.int64)
    root = v >> _ROOT_BITS
    ii = (v >> _LEAF_BITS) & ((1 << _INNER_BITS) - 1)
    inner = ii[:, 0] | (ii[:, 1] << _INNER_BITS) | (ii[:, 2] << (2 * _INNER_BITS))
    ll = v & ((1 << _LEAF_BITS) - 1)
    leaf = ll[:, 0] | (ll[:, 1] << _LEAF_BITS) | (ll[:, 2] << (2 * _LEAF_BITS))
    order = np.lexsort((leaf, inner, root[:, 2], root[:, 1], root[:, 0]))
    root, inner, leaf, raw = root[order], inner[order], leaf[order], raw[order]

    new_root = np.ones(k, dtype=bool)
    new_root[1:] = np.any(root[1:] != root[:-1], axis=1)
    new_leaf = new_root.copy()
    new_leaf[1:] |= inner[1:] != inner[:-1]
    same = ~new_leaf
    same[0] = False
    if np.any(same[1:] & (leaf[1:] == leaf[:-1])):
        first = int(np.flatnonzero(same[1:] & (leaf[1:] == leaf[:-1]))[0]) + 1
        raise ValueError(f"duplicate voxel {tuple(int(c) for c in vox[order][first])} in voxels")
    root_id = np.cumsum(new_root) - 1  # per cell
    leaf_id = np.cumsum(new_leaf) - 1  # per cell
    n_roots, n_leaves = int(root_id[-1]) + 1, int(leaf_id[-1]) + 1
    leaf_first = np.flatnonzero(new_leaf)
    leaf_root = root_id[leaf_first]
    leaf_count = np.bincount(leaf_id, minlength=n_leaves)
    rank_in_leaf = np.arange(k) - leaf_first[leaf_id]

    # Element sizes in file order: each root header followed by its leaves.
    leaf_elem = leaf_root + np.arange(n_leaves) + 1
    first_leaf_of_root = np.searchsorted(leaf_root, np.arange(n_roots))
    root_elem = np.arange(n_roots) + first_leaf_of_root
    sizes = np.zeros(n_roots + n_leaves, dtype=np.int64)
    sizes[root_elem] = _ROOT_HEAD
    sizes[leaf_elem] = _LEAF_HEAD + cell_bytes * leaf_count
    offsets = 4 + np.concatenate(([0], np.cumsum(sizes)[:-1]))
    body = np.zeros(4 + int(sizes.sum()), dtype=np.uint8)
    body[:4] = np.frombuffer(np.uint32(n_roots).astype("<u4").tobytes(), dtype=np.uint8)

    root_rec = np.zeros(n_roots, dtype=np.dtype([("key", "<i4", 3), ("mask", "<u8")]))
    root_rec["key"] = (root[np.flatnonzero(new_root)] << _ROOT_BITS).astype(np.int32)
    inner_bits = np.left_shift(np.uint64(1), inner[leaf_first].astype(np.uint64))
    np.bitwise_or.at(root_rec["mask"], leaf_root, inner_bits)
    _scatter(body, offsets[root_elem], root_rec.view(np.uint8).reshape(n_roots, _ROOT_HEAD))

    leaf_masks = np.zeros((n_leaves, 8), dtype="<u8")
    np.bitwise_or.at(
        leaf_masks,
        (leaf_id, leaf >> 6),
        np.left_shift(np.uint64(1), (leaf & 63).astype(np.uint64)),
    )
    _scatter(body, offsets[leaf_elem], leaf_masks.view(np.uint8).reshape(n_leaves, _LEAF_HEAD))
    cell_offsets = offsets[leaf_elem][leaf_id] + _LEAF_HEAD + cell_bytes * rank_in_leaf
    _scatter(body, cell_offsets, raw)
    return header + body.tobytes()


def _scatter(body: NDArray[np.uint8], starts: NDArray[np.int64], rows: NDArray[np.uint8]) -> None:
    """``body[starts[i] : starts[i] + w] = rows[i]`` for every row (w = row width)."""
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
