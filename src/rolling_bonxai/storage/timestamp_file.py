"""Text format of a chunk's ``.timestamp`` YAML file (SPEC C §8.1, A9).

C++ Rolling-Bonxai writes exactly four lines with no trailing newline::

    creation: <int64 ns>
    modified: <int64 ns>
    accessed: <int64 ns>
    count: <uint64>

and reads any YAML mapping holding those keys. We append integrity keys that the C++ reader
ignores: ``bytes`` and ``crc32`` (size and ``zlib.crc32`` of the ``.chunk`` this stamp
describes) and, when a chunk was on disk before the write, ``prev_bytes`` and ``prev_crc32``
(the chunk being replaced). The store writes the stamp before the chunk, so after a crash the
chunk on disk matches one of the two pairs.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from rolling_bonxai._safe_yaml import load_bounded_yaml, short_repr
from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.errors import ChunkFormatError

__all__ = [
    "MAX_TIMESTAMP_FILE_BYTES",
    "ChunkIntegrity",
    "TimestampRecord",
    "format_timestamp",
    "parse_timestamp",
    "read_timestamp_file",
]

MAX_TIMESTAMP_FILE_BYTES: Final = 4096
"""Larger ``.timestamp`` files are rejected before parsing (they hold a handful of ints)."""
_MAX_DEPTH: Final = 3  # a mapping of scalars is depth 2
_MAX_NODES: Final = 64
_LINE_RE: Final = re.compile(r"([a-z][a-z0-9_]{0,31}): ?(-?[0-9]{1,20})")

_STAMP_KEYS: Final = ("creation", "modified", "accessed", "count")
_INT64_MIN: Final = -(2**63)
_INT64_MAX: Final = 2**63 - 1
_UINT64_MAX: Final = 2**64 - 1
_UINT32_MAX: Final = 2**32 - 1


@dataclass(frozen=True, slots=True)
class ChunkIntegrity:
    """Size and CRC32 of the ``.chunk`` a stamp describes, and of the one it replaced.

    Attributes:
        size_bytes: Size of the new ``.chunk`` in bytes (YAML key ``bytes``).
        crc32: ``zlib.crc32`` of the new ``.chunk`` (YAML key ``crc32``).
        prev_size_bytes: Size of the replaced ``.chunk``, or ``None`` if there was none.
        prev_crc32: ``zlib.crc32`` of the replaced ``.chunk``, or ``None``.
    """

    size_bytes: int
    crc32: int
    prev_size_bytes: int | None = None
    prev_crc32: int | None = None

    def matches(self, size_bytes: int, crc32: int) -> bool:
        """Whether a chunk of this size and CRC is the new or the replaced version."""
        if size_bytes == self.size_bytes and crc32 == self.crc32:
            return True
        return size_bytes == self.prev_size_bytes and crc32 == self.prev_crc32


@dataclass(frozen=True, slots=True)
class TimestampRecord:
    """Everything a ``.timestamp`` file holds.

    Attributes:
        stamp: The four C++ fields.
        integrity: Our integrity keys, or ``None`` for a stamp written by C++.
    """

    stamp: ChunkTimestamp
    integrity: ChunkIntegrity | None = None


def format_timestamp(stamp: ChunkTimestamp, integrity: ChunkIntegrity | None = None) -> bytes:
    """Render a ``.timestamp`` file, byte-exact with C++ for the four standard keys.

    Args:
        stamp: Creation/modified/accessed times (ns since the Unix epoch) and count.
        integrity: Integrity keys to append, or ``None`` for the plain C++ text.

    Returns:
        UTF-8 (ASCII) YAML without a trailing newline.
    """
    lines = [
        f"creation: {int(stamp.creation_ns)}",
        f"modified: {int(stamp.modified_ns)}",
        f"accessed: {int(stamp.accessed_ns)}",
        f"count: {int(stamp.count)}",
    ]
    if integrity is not None:
        lines.append(f"bytes: {int(integrity.size_bytes)}")
        lines.append(f"crc32: {int(integrity.crc32)}")
        if integrity.prev_size_bytes is not None and integrity.prev_crc32 is not None:
            lines.append(f"prev_bytes: {int(integrity.prev_size_bytes)}")
            lines.append(f"prev_crc32: {int(integrity.prev_crc32)}")
    return "\n".join(lines).encode("ascii")


def _get_int(doc: dict[object, object], key: str, lo: int, hi: int, source: str) -> int:
    if key not in doc:
        raise ChunkFormatError(f"{source}: timestamp key {key!r} is missing")
    value = doc[key]
    if isinstance(value, bool) or not isinstance(value, int):
        raise ChunkFormatError(
            f"{source}: timestamp key {key!r} must be an integer, got {short_repr(value)}"
        )
    if not lo <= value <= hi:
        raise ChunkFormatError(
            f"{source}: timestamp key {key!r} = {short_repr(value)} is outside [{lo}, {hi}]"
        )
    return value


def _parse_lines(text: str) -> dict[object, object] | None:
    """The ``key: int`` lines our writer and C++ produce, without YAML; ``None`` otherwise."""
    doc: dict[object, object] = {}
    for line in text.splitlines():
        if not line.strip():
            continue
        match = _LINE_RE.fullmatch(line.rstrip())
        if match is None or match[1] in doc:
            return None
        doc[match[1]] = int(match[2])
    return doc or None


def parse_timestamp(text: bytes | str, *, source: str = "<timestamp>") -> TimestampRecord:
    """Parse a ``.timestamp`` file as C++ does, plus our optional integrity keys.

    Args:
        text: File content: any YAML mapping with ``creation``, ``modified``, ``accessed``
            and ``count``; extra keys and a trailing newline are fine.
        source: Name used in error messages (the file path).

    Returns:
        The stamp and, if ``bytes`` and ``crc32`` are present, the integrity keys.

    Raises:
        ChunkFormatError: On a file over 4 kB, invalid or over-limit YAML, a non-mapping, a
            missing key, a non-integer value or a value out of range, or an incomplete
            integrity pair; values are quoted truncated.
    """
    if len(text) > MAX_TIMESTAMP_FILE_BYTES:
        raise ChunkFormatError(
            f"{source}: timestamp file is {len(text)} bytes, more than the "
            f"{MAX_TIMESTAMP_FILE_BYTES} allowed"
        )
    try:
        plain = text.decode("utf-8") if isinstance(text, bytes) else text
    except UnicodeDecodeError as err:
        raise ChunkFormatError(
            f"{source}: timestamp file is not UTF-8 (byte {err.start})"
        ) from None
    doc: object = _parse_lines(plain)
    if doc is None:
        try:
            doc = load_bounded_yaml(
                plain,
                source="its text",
                error=ChunkFormatError,
                max_bytes=MAX_TIMESTAMP_FILE_BYTES,
                max_depth=_MAX_DEPTH,
                max_nodes=_MAX_NODES,
            )
        except ChunkFormatError as err:
            raise ChunkFormatError(f"{source}: timestamp file is not valid YAML: {err}") from None
    if not isinstance(doc, dict):
        raise ChunkFormatError(
            f"{source}: timestamp file must be a YAML mapping with keys "
            f"{', '.join(_STAMP_KEYS)}, got {type(doc).__name__}"
        )
    creation, modified, accessed = (
        _get_int(doc, key, _INT64_MIN, _INT64_MAX, source) for key in _STAMP_KEYS[:3]
    )
    count = _get_int(doc, "count", 0, _UINT64_MAX, source)
    stamp = ChunkTimestamp(
        creation_ns=creation, modified_ns=modified, accessed_ns=accessed, count=count
    )
    integrity = None
    if "bytes" in doc or "crc32" in doc:
        size = _get_int(doc, "bytes", 0, _INT64_MAX, source)
        crc = _get_int(doc, "crc32", 0, _UINT32_MAX, source)
        prev_size: int | None = None
        prev_crc: int | None = None
        if "prev_bytes" in doc or "prev_crc32" in doc:
            prev_size = _get_int(doc, "prev_bytes", 0, _INT64_MAX, source)
            prev_crc = _get_int(doc, "prev_crc32", 0, _UINT32_MAX, source)
        integrity = ChunkIntegrity(size, crc, prev_size, prev_crc)
    return TimestampRecord(stamp=stamp, integrity=integrity)


def read_timestamp_file(path: Path) -> TimestampRecord:
    """Read and parse one ``.timestamp`` file.

    Args:
        path: The file.

    Returns:
        The parsed record.

    Raises:
        FileNotFoundError: If the file does not exist.
        ChunkFormatError: If it is too large or its content is invalid (names the file).
        OSError: On other read failures (the store wraps them).
    """
    with path.open("rb") as fh:
        data = fh.read(MAX_TIMESTAMP_FILE_BYTES + 1)
    return parse_timestamp(data, source=str(path))
