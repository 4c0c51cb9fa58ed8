r"""Bonxai's binary grid format for ``Bonxai::Occupancy::CellOcc`` (SPEC C §1.3, A9).

Byte-compatible with C++ ``Bonxai::Serialize`` / ``Bonxai::Deserialize`` for a
``VoxelGrid<CellOcc>`` with inner bits 2 and leaf bits 3::

    "Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(%lf)\n"   ASCII header line
    uint32 root_count                                            little-endian
    per root:  int32 x, y, z (root key, low 5 bits zero)
               uint64 inner mask (1 word, bit n = inner slot n)
               per set inner bit, ascending:
                   uint64 leaf mask x 8 (bit n in word n >> 6, bit n & 63)
                   per set leaf bit, ascending: int32 update_id, int32 logodds

Root order is not significant to C++; we write roots sorted by (x, y, z) so the output is
deterministic. The reader is strict where C++ is not: it raises
:class:`~rolling_bonxai.errors.ChunkFormatError` on truncation, bad headers and absurd sizes,
and bounds every count by the bytes that remain before allocating anything.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.errors import ChunkFormatError
from rolling_bonxai.grid import _kernels

__all__ = [
    "CELL_DTYPE",
    "CELL_TYPE_NAME",
    "INNER_BITS",
    "LEAF_BITS",
    "MAX_HEADER_BYTES",
    "MAX_RESOLUTION_M",
    "MIN_RESOLUTION_M",
    "DecodedCells",
    "decode_cells",
    "encode_blocks",
    "encode_cells",
    "format_header",
]

log = logging.getLogger(__name__)

CELL_TYPE_NAME: Final = "Bonxai::Occupancy::CellOcc"
"""Demangled C++ type name written by GCC/Clang."""
_ACCEPTED_TYPE_NAMES: Final = frozenset({CELL_TYPE_NAME, "struct " + CELL_TYPE_NAME})
INNER_BITS: Final = 2
LEAF_BITS: Final = 3
CELL_DTYPE: Final = np.dtype([("update_id", "<i4"), ("logodds", "<i4")])
"""One serialized ``CellOcc``: 8 bytes, ``int32 update_id`` then ``int32 logodds``, LE."""

MIN_RESOLUTION_M: Final = 1e-4
"""Smallest voxel edge a header may declare (and a parameter file may ask for), metres."""
MAX_RESOLUTION_M: Final = 1e4
"""Largest voxel edge a header may declare, metres."""
MAX_HEADER_BYTES: Final = 256
"""A header line longer than this (newline included) is refused before it is parsed."""

_PREFIX: Final = b"Bonxai::VoxelGrid<"
_BITS_RE: Final = re.compile(r"[0-9]{1,3}")
_DECIMAL_RE: Final = re.compile(
    r"(?:[0-9]{1,20}(?:\.[0-9]{0,20})?|\.[0-9]{1,20})(?:[eE][-+]?[0-9]{1,3})?"
)
_ROOT_BITS: Final = INNER_BITS + LEAF_BITS  # 5: a root block spans 32 voxels per axis
_ROOT_ALIGN_MASK: Final = (1 << _ROOT_BITS) - 1
_INNER_MASK: Final = (1 << INNER_BITS) - 1
_LEAF_MASK: Final = (1 << LEAF_BITS) - 1
_INNER_WORDS: Final = 1  # max(1, 2**(3*2) / 64)
_LEAF_WORDS: Final = 8  # 2**(3*3) / 64
_ROOT_HEAD_BYTES: Final = 12 + 8 * _INNER_WORDS  # key + inner mask = 20
_LEAF_HEAD_BYTES: Final = 8 * _LEAF_WORDS  # 64
_CELL_BYTES: Final = CELL_DTYPE.itemsize  # 8
_INT32_MIN: Final = -(2**31)
_INT32_MAX: Final = 2**31 - 1


@dataclass(frozen=True)
class DecodedCells:
    """The content of a decoded Bonxai ``CellOcc`` grid.

    Attributes:
        resolution: Voxel edge length in metres, as parsed from the header text (six decimals
            when written by C++ or by :func:`encode_cells`).
        inner_bits: Inner-grid bits from the header (always 2 here).
        leaf_bits: Leaf-grid bits from the header (always 3 here).
        voxels: (K, 3) int32 global voxel indices, in file order (root by root, ascending
            inner then leaf index).
        logodds: (K,) int32 fixed-point log-odds (scale 1e6), aligned with ``voxels``.
        update_ids: (K,) int32 update ids as stored (we write 0; A9 says ignore on read).
    """

    resolution: float
    inner_bits: int
    leaf_bits: int
    voxels: NDArray[np.int32]
    logodds: NDArray[np.int32]
    update_ids: NDArray[np.int32]


def format_header(resolution: float) -> bytes:
    r"""Build the ASCII header line exactly as C++ ``sprintf("%lf")`` writes it.

    Args:
        resolution: Voxel edge length in metres, in [``MIN_RESOLUTION_M``,
            ``MAX_RESOLUTION_M``] (what :func:`decode_cells` accepts back).

    Returns:
        e.g. ``b"Bonxai::VoxelGrid<Bonxai::Occupancy::CellOcc,2,3>(0.100000)\n"``.

    Raises:
        ValueError: If the resolution is not finite or outside that range.
    """
    res = float(resolution)
    if not math.isfinite(res) or not MIN_RESOLUTION_M <= res <= MAX_RESOLUTION_M:
        raise ValueError(
            f"resolution must be finite and in [{MIN_RESOLUTION_M}, {MAX_RESOLUTION_M}] m, "
            f"got {resolution!r}"
        )
    text = "%f" % res  # noqa: UP031 - printf %lf semantics are the point
    return f"Bonxai::VoxelGrid<{CELL_TYPE_NAME},{INNER_BITS},{LEAF_BITS}>({text})\n".encode("ascii")


def _as_int32(name: str, values: object, ndim_shape: tuple[int, ...] | None) -> NDArray[np.int32]:
    """Check an integer array fits int32 and return it as a C-contiguous int32 array."""
    arr = np.asarray(values)
    if arr.size == 0:
        arr = arr.astype(np.int64)
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must be an integer array, got dtype {arr.dtype}")
    if ndim_shape is not None and (
        arr.ndim != len(ndim_shape)
        or any(want != -1 and got != want for got, want in zip(arr.shape, ndim_shape, strict=True))
    ):
        raise ValueError(f"{name} must have shape {ndim_shape} (-1 = any), got {arr.shape}")
    if arr.size and arr.dtype != np.int32:
        lo, hi = int(arr.min()), int(arr.max())
        if lo < _INT32_MIN or hi > _INT32_MAX:
            raise ValueError(f"{name} must fit int32, got values in [{lo}, {hi}]")
    return np.ascontiguousarray(arr, dtype=np.int32)


def encode_cells(
    voxels: NDArray[np.int32],
    logodds: NDArray[np.int32],
    resolution: float,
    update_ids: NDArray[np.int32] | None = None,
) -> bytes:
    """Serialize cells to the Bonxai ``CellOcc`` format, byte-compatible with C++.

    Args:
        voxels: (K, 3) integer global voxel indices (values must fit int32); unique.
        logodds: (K,) integer fixed-point log-odds (scale 1e6) of each voxel.
        resolution: Voxel edge length in metres (written with six decimals).
        update_ids: (K,) integer update ids; ``None`` writes 0 for every cell (A9).

    Returns:
        The serialized grid: header, root count, roots sorted by (x, y, z), leaves in
        ascending inner index, cells in ascending leaf index.

    Raises:
        ValueError: On bad shapes or dtypes, values outside int32, duplicate voxels or a bad
            resolution.
    """
    header = format_header(resolution)
    vox = _as_int32("voxels", voxels, (-1, 3))
    k = vox.shape[0]
    lo = _as_int32("logodds", logodds, (k,))
    ids = (
        np.zeros(k, dtype=np.int32)
        if update_ids is None
        else _as_int32("update_ids", update_ids, (k,))
    )
    if k == 0:
        return header + b"\x00\x00\x00\x00"

    roots, leaves, in_order = _kernels.bonxai_layout(vox)
    if not in_order:
        order = _file_order(vox)
        vox, lo, ids = vox[order], lo[order], ids[order]
        roots, leaves, in_order = _kernels.bonxai_layout(vox)
        if not in_order:
            raise ValueError(f"duplicate voxel {_first_duplicate(vox)} in voxels")
    words = np.zeros(_body_words(roots, leaves, k), np.int32)
    return _with_header(header, words, _kernels.bonxai_pack(vox, lo, ids, words))


def encode_blocks(
    block_coords: NDArray[np.int32],
    logodds: NDArray[np.int32],
    mask: NDArray[np.uint64],
    resolution: float,
) -> bytes | None:
    """Serialize block rows to the Bonxai ``CellOcc`` format, with no per-cell coordinates.

    The bytes are :func:`encode_cells`' for the rows' cells (each row's set mask bits,
    ascending), with update ids 0. Rows with an empty mask are skipped.

    Args:
        block_coords: (B, 3) int32 block coordinates (voxel index >> 3), in Bonxai file
            order: roots by (x, y, z), then inner index (what ``VoxelGrid.copy_box`` gives).
        logodds: (B, 512) int32 log-odds rows.
        mask: (B, 8) uint64 existence masks.
        resolution: Voxel edge length in metres.

    Returns:
        The serialized grid, or None if the rows are out of file order or repeat a block
        (then encode their cells instead).

    Raises:
        ValueError: On a bad resolution.
    """
    header = format_header(resolution)
    roots, leaves, cells, in_order = _kernels.bonxai_blocks_layout(block_coords, mask)
    if not in_order:
        return None
    words = np.zeros(_body_words(roots, leaves, cells), np.int32)
    return _with_header(
        header, words, _kernels.bonxai_pack_blocks(block_coords, logodds, mask, words)
    )


def _body_words(roots: _kernels.Int, leaves: _kernels.Int, cells: _kernels.Int) -> int:
    """32-bit words of a body: root count, roots, leaf masks, cells (all 4-byte aligned)."""
    size = 4 + _ROOT_HEAD_BYTES * int(roots) + _LEAF_HEAD_BYTES * int(leaves)
    return (size + _CELL_BYTES * int(cells)) // 4


def _with_header(header: bytes, words: NDArray[np.int32], written: _kernels.Int) -> bytes:
    """The header line, then ``words`` as little-endian bytes (one copy).

    Raises:
        RuntimeError: if the packer wrote other than the whole body it was sized for (a
            bug: the layout count and the packer disagree), so no such file is written.
    """
    if int(written) != words.nbytes:
        raise RuntimeError(
            f"Bonxai packer wrote {int(written)} bytes into a {words.nbytes}-byte body"
        )
    return b"".join((header, words.astype("<i4", copy=False).data))


def _file_order(vox: NDArray[np.int32]) -> NDArray[np.intp]:
    """Permutation putting cells in Bonxai file order: root (x, y, z), inner, leaf index."""
    v = vox.astype(np.int64)
    root = v >> (INNER_BITS + LEAF_BITS)
    ii = (v >> LEAF_BITS) & _INNER_MASK
    inner = ii[:, 0] | (ii[:, 1] << INNER_BITS) | (ii[:, 2] << (2 * INNER_BITS))
    ll = v & _LEAF_MASK
    leaf = ll[:, 0] | (ll[:, 1] << LEAF_BITS) | (ll[:, 2] << (2 * LEAF_BITS))
    within = (inner << (3 * LEAF_BITS)) | leaf
    order: NDArray[np.intp] = np.lexsort((within, root[:, 2], root[:, 1], root[:, 0]))
    return order


def _first_duplicate(sorted_vox: NDArray[np.int32]) -> tuple[int, ...]:
    same = np.all(sorted_vox[1:] == sorted_vox[:-1], axis=1)
    return tuple(int(c) for c in sorted_vox[int(np.flatnonzero(same)[0])])


def _unpack_error(
    source: str, status: NDArray[np.int64], root_keys: NDArray[np.int64], size: int
) -> ChunkFormatError:
    code, offset, needed, root, slot, n_cells = (int(v) for v in status)
    remain = f"but only {size - offset} remain (file is {size} bytes)"
    if code == _kernels.UNPACK_MISALIGNED_ROOT:
        key = tuple(int(c) for c in root_keys[root])
        return _fail(source, offset, f"root {root} key {key} is not a multiple of 32")
    if code == _kernels.UNPACK_TRUNCATED_ROOT:
        return _fail(
            source,
            offset,
            f"truncated: root {root} key and inner mask needs {needed} bytes {remain}",
        )
    key = tuple(int(c) for c in root_keys[root])
    if code == _kernels.UNPACK_TRUNCATED_LEAF:
        what = f"leaf mask of root {key} inner slot {slot}"
    else:
        what = f"{n_cells} cells of root {key} inner slot {slot}"
    return _fail(source, offset, f"truncated: {what} needs {needed} bytes {remain}")


def _check_unique_roots(source: str, root_keys: NDArray[np.int64], start: int) -> None:
    """Reject a body that lists the same root block twice."""
    if root_keys.shape[0] < 2:
        return
    order = np.lexsort((root_keys[:, 2], root_keys[:, 1], root_keys[:, 0]))
    ordered = root_keys[order]
    same = np.flatnonzero((ordered[1:] == ordered[:-1]).all(axis=1))
    if same.size:
        r = int(max(order[same[0]], order[same[0] + 1]))
        key = tuple(int(c) for c in root_keys[r])
        raise _fail(source, start, f"root {r} key {key} appears twice")


def _fail(source: str, offset: int, message: str) -> ChunkFormatError:
    return ChunkFormatError(f"{source}: byte {offset}: {message}")


def _parse_header(line: bytes, source: str) -> tuple[float, int, int]:
    """Parse the header line (without its newline) like C++ ``GetHeaderInfo``, but strictly.

    Bit counts must be plain decimal digits and the resolution a plain decimal number
    (digits, one optional point, an optional exponent: no sign, ``_``, ``inf`` or spaces)
    in [``MIN_RESOLUTION_M``, ``MAX_RESOLUTION_M``]; refused text is quoted truncated.
    """
    if not line.startswith(_PREFIX):
        raise _fail(
            source, 0, f"not a Bonxai grid: header must start with {_PREFIX!r}, got {line[:40]!r}"
        )
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError as err:
        raise _fail(source, err.start, "header line is not ASCII") from err
    start = len(_PREFIX)
    c1 = text.find(",", start)
    c2 = text.find(",", c1 + 1) if c1 >= 0 else -1
    gt = text.find(">", c2 + 1) if c2 >= 0 else -1
    op = text.find("(", gt + 1) if gt >= 0 else -1
    cp = text.find(")", op + 1) if op >= 0 else -1
    if min(c1, c2, gt, op, cp) < 0 or op != gt + 1:
        raise _fail(
            source, 0, f"malformed header {text!r}: expected 'Bonxai::VoxelGrid<TYPE,IB,LB>(RES)'"
        )
    type_name = text[start:c1]
    if type_name not in _ACCEPTED_TYPE_NAMES:
        raise _fail(
            source,
            start,
            f"cell type {type_name!r} is not {CELL_TYPE_NAME!r} (DataT does not match)",
        )
    if text[cp + 1 :].strip():
        raise _fail(source, cp + 1, f"unexpected text after the resolution: {text[cp + 1 :]!r}")
    bits: list[int] = []
    for lo, hi, name, want in ((c1 + 1, c2, "inner", INNER_BITS), (c2 + 1, gt, "leaf", LEAF_BITS)):
        field_text = text[lo:hi]
        if _BITS_RE.fullmatch(field_text) is None:
            raise _fail(source, lo, f"{name} bits {field_text[:20]!r} is not a decimal integer")
        value = int(field_text)
        if value != want:
            raise _fail(source, lo, f"{name} bits {value} unsupported: only {want} is supported")
        bits.append(value)
    res_text = text[op + 1 : cp]
    if _DECIMAL_RE.fullmatch(res_text) is None:
        raise _fail(
            source,
            op + 1,
            f"resolution {res_text[:40]!r} is not a plain decimal number (e.g. 0.050000)",
        )
    resolution = float(res_text)
    if not MIN_RESOLUTION_M <= resolution <= MAX_RESOLUTION_M:
        raise _fail(
            source,
            op + 1,
            f"resolution {res_text[:40]} m is outside [{MIN_RESOLUTION_M}, {MAX_RESOLUTION_M}] m",
        )
    return resolution, bits[0], bits[1]


def decode_cells(data: bytes | bytearray | memoryview, *, source: str = "<buffer>") -> DecodedCells:
    """Parse a Bonxai ``CellOcc`` grid written by C++ Bonxai or by :func:`encode_cells`.

    Args:
        data: The serialized grid. Trailing bytes after the body are ignored (as C++ does)
            and logged at debug level.
        source: Name of the buffer's origin (a file path) used in error messages.

    Returns:
        The resolution, bit counts and every cell (see :class:`DecodedCells`).

    Raises:
        ChunkFormatError: With ``source`` and the byte offset, on a missing newline, wrong
            prefix or type name, bits other than 2/3, a non-finite or non-positive
            resolution, a truncated body, a root count the remaining bytes cannot hold,
            a misaligned or repeated root key.
    """
    buf = bytes(data) if isinstance(data, memoryview) else data
    nl = buf.find(b"\n", 0, MAX_HEADER_BYTES)
    if nl < 0:
        if len(buf) >= MAX_HEADER_BYTES:
            raise _fail(source, 0, f"no header line within the first {MAX_HEADER_BYTES} bytes")
        raise _fail(source, len(buf), "header line has no terminating newline")
    resolution, inner_bits, leaf_bits = _parse_header(bytes(buf[:nl]), source)
    size = len(buf)
    pos = nl + 1

    def need(n: int, what: str) -> None:
        if pos + n > size:
            raise _fail(
                source,
                pos,
                f"truncated: {what} needs {n} bytes but only {size - pos} remain "
                f"(file is {size} bytes)",
            )

    need(4, "root count")
    n_roots = int(np.frombuffer(buf, dtype="<u4", count=1, offset=pos)[0])
    pos += 4
    if n_roots * _ROOT_HEAD_BYTES > size - pos:
        raise _fail(
            source,
            pos - 4,
            f"root count {n_roots} needs at least {n_roots * _ROOT_HEAD_BYTES} bytes but only "
            f"{size - pos} remain",
        )

    body = np.frombuffer(buf, dtype=np.uint8)
    root_keys = np.zeros((n_roots, 3), dtype=np.int64)
    status = np.zeros(6, dtype=np.int64)
    empty_voxels = np.zeros((0, 3), dtype=np.int32)
    empty_values = np.zeros(0, dtype=np.int32)
    n_cells = _kernels.bonxai_unpack(
        body, pos, n_roots, empty_voxels, empty_values, empty_values, root_keys, status
    )
    if n_cells < 0:
        raise _unpack_error(source, status, root_keys, size)
    _check_unique_roots(source, root_keys, pos)
    voxels = np.zeros((n_cells, 3), dtype=np.int32)
    logodds = np.zeros(n_cells, dtype=np.int32)
    update_ids = np.zeros(n_cells, dtype=np.int32)
    _kernels.bonxai_unpack(body, pos, n_roots, voxels, logodds, update_ids, root_keys, status)
    if int(status[1]) < size:
        log.debug("%s: ignoring %d trailing bytes after the grid body", source, size - status[1])
    return DecodedCells(
        resolution=resolution,
        inner_bits=inner_bits,
        leaf_bits=leaf_bits,
        voxels=voxels,
        logodds=logodds,
        update_ids=update_ids,
    )
