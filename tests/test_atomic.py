"""``write_atomic``: whole files, in pieces below a huge page, nothing left on failure."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from rolling_bonxai._atomic import WRITE_PIECE_BYTES, write_atomic


def test_large_files_go_in_pieces_and_short_writes_resume(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No single ``write`` is larger than a piece (one of 2 MiB or more into a new file
    cost ~7x the CPU here: docs/decisions.md), and a short write resumes where it ended."""
    data = os.urandom(3 * WRITE_PIECE_BYTES + 12345)
    asked: list[int] = []
    real_write = os.write

    def short_write(fd: int, view: memoryview) -> int:
        asked.append(len(view))
        return real_write(fd, view[: len(view) - 7 if len(asked) % 2 else len(view)])

    monkeypatch.setattr(os, "write", short_write)
    target = tmp_path / "map.bonxai"
    target.write_bytes(b"old")
    write_atomic(target, data)
    monkeypatch.undo()
    assert target.read_bytes() == data
    assert max(asked) == WRITE_PIECE_BYTES < 2 << 20
    assert asked[-1] == 12345 + 2 * 7  # the 1st and 3rd writes came 7 bytes short
    assert [p.name for p in tmp_path.iterdir()] == ["map.bonxai"]  # no temporary left


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "chunk"
    target.write_bytes(b"old")

    def full_disk(fd: int, view: memoryview) -> int:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "write", full_disk)
    with pytest.raises(OSError, match="No space"):
        write_atomic(target, b"new" * 1000, temp_suffix=".rbtmp")
    monkeypatch.undo()
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["chunk"]
