"""`.timestamp` YAML: byte-exact C++ text, integrity keys, tolerant reading, precise errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.errors import ChunkFormatError
from rolling_bonxai.storage.timestamp_file import (
    MAX_TIMESTAMP_FILE_BYTES,
    ChunkIntegrity,
    TimestampRecord,
    format_timestamp,
    parse_timestamp,
    read_timestamp_file,
)

CPP_TEXT = (
    b"creation: 1797130007221912289\n"
    b"modified: 1797130007221912300\n"
    b"accessed: 1797130007221912311\n"
    b"count: 3"
)
CPP_STAMP = ChunkTimestamp(1797130007221912289, 1797130007221912300, 1797130007221912311, 3)


def test_cpp_text_byte_exact() -> None:
    assert format_timestamp(CPP_STAMP) == CPP_TEXT
    assert parse_timestamp(CPP_TEXT) == TimestampRecord(CPP_STAMP, None)


def test_integrity_keys_appended_after_cpp_lines() -> None:
    integrity = ChunkIntegrity(256, 0xDEADBEEF, 64, 12345)
    text = format_timestamp(CPP_STAMP, integrity)
    assert text.startswith(CPP_TEXT + b"\n")
    assert not text.endswith(b"\n")
    assert text.endswith(b"bytes: 256\ncrc32: 3735928559\nprev_bytes: 64\nprev_crc32: 12345")
    assert parse_timestamp(text) == TimestampRecord(CPP_STAMP, integrity)
    no_prev = ChunkIntegrity(256, 7)
    assert b"prev" not in format_timestamp(CPP_STAMP, no_prev)
    assert parse_timestamp(format_timestamp(CPP_STAMP, no_prev)).integrity == no_prev


def test_integrity_matches() -> None:
    integrity = ChunkIntegrity(10, 1, 20, 2)
    assert integrity.matches(10, 1)
    assert integrity.matches(20, 2)
    assert not integrity.matches(10, 2)
    assert not integrity.matches(20, 1)
    assert not ChunkIntegrity(10, 1).matches(11, 1)


def test_reader_is_tolerant() -> None:
    text = b"count: 3\nextra: hello\naccessed: 1797130007221912311\n"
    text += b"modified: 1797130007221912300\ncreation: 1797130007221912289\n\n"
    assert parse_timestamp(text).stamp == CPP_STAMP
    flow = "{creation: 1, modified: 2, accessed: 3, count: 0}"
    assert parse_timestamp(flow).stamp == ChunkTimestamp(1, 2, 3, 0)


@pytest.mark.parametrize("key", ["creation", "modified", "accessed", "count"])
def test_missing_key_names_file_and_key(key: str) -> None:
    lines = [line for line in CPP_TEXT.decode().split("\n") if not line.startswith(key)]
    with pytest.raises(ChunkFormatError, match=rf"^f\.timestamp: timestamp key '{key}' is missing"):
        parse_timestamp("\n".join(lines), source="f.timestamp")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("creation: 1\nmodified: x\naccessed: 3\ncount: 0", "'modified' must be an integer"),
        ("creation: 1.5\nmodified: 2\naccessed: 3\ncount: 0", "'creation' must be an integer"),
        ("creation: 1\nmodified: 2\naccessed: true\ncount: 0", "'accessed' must be an integer"),
        ("creation: 1\nmodified: 2\naccessed: 3\ncount: -1", "'count' = -1 is outside"),
        ("creation: 1\nmodified: 2\naccessed: 3\ncount: 0\nbytes: 5", "'crc32' is missing"),
        ("creation: 1\nmodified: 2\naccessed: 3\ncount: 0\ncrc32: 5", "'bytes' is missing"),
        (
            "creation: 1\nmodified: 2\naccessed: 3\ncount: 0\nbytes: 5\ncrc32: 5\nprev_bytes: 1",
            "'prev_crc32' is missing",
        ),
        ("creation: 1\nmodified: 2\naccessed: 3\ncount: 0\nbytes: 5\ncrc32: -5", "'crc32'"),
        ("- 1\n- 2", "must be a YAML mapping"),
        ("", "must be a YAML mapping"),
        ("creation: [1\n", "not valid YAML"),
        ("creation: !!python/object:os.system x", "not valid YAML"),
    ],
)
def test_bad_content(text: str, match: str) -> None:
    with pytest.raises(ChunkFormatError, match=match) as info:
        parse_timestamp(text, source="g.timestamp")
    assert str(info.value).startswith("g.timestamp: ")


def test_oversized_rejected_before_parsing() -> None:
    with pytest.raises(ChunkFormatError, match="more than"):
        parse_timestamp(b"#" * (MAX_TIMESTAMP_FILE_BYTES + 1))


def test_read_file(tmp_path: Path) -> None:
    path = tmp_path / "0_0_0.timestamp"
    path.write_bytes(CPP_TEXT)
    assert read_timestamp_file(path).stamp == CPP_STAMP
    path.write_bytes(b"creation: 1\n")
    with pytest.raises(ChunkFormatError, match=str(path)):
        read_timestamp_file(path)
    with pytest.raises(FileNotFoundError):
        read_timestamp_file(tmp_path / "missing.timestamp")


def test_chunk_timestamp_age() -> None:
    ts = ChunkTimestamp(creation_ns=0, modified_ns=2_000_000_000, accessed_ns=0, count=0)
    assert ts.age_s(5_500_000_000) == pytest.approx(3.5)
    with pytest.raises(AttributeError):
        ts.count = 4  # type: ignore[misc]
