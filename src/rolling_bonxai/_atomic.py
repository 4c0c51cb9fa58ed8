"""Crash-safe file replacement: temporary file, fsync, rename, fsync of the directory."""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path

__all__ = ["fsync_directory", "write_atomic"]

WRITE_PIECE_BYTES = 1 << 20
"""Bytes per ``write`` call: less than a 2 MiB huge page. Measured on this project's Linux
6.18 VM (docs/decisions.md): one ``write`` of 2 MiB or more into a new file cost 6.8-7.6 ms
of CPU per 3.4 MB, in pieces of 64 KiB to 1.5 MiB 0.9-1.2 ms (the page cache then takes
huge folios, most likely, which the kernel must find and clear)."""


def fsync_directory(directory: Path) -> None:
    """Flush a directory entry change (a rename) to disk."""
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes, *, temp_suffix: str = ".tmp") -> None:
    """Replace ``path`` with ``data`` so that a crash leaves either the old or the new file.

    The bytes go to a new temporary file beside ``path`` (``.<name>.<random><temp_suffix>``,
    so writers never share one) in pieces of ``WRITE_PIECE_BYTES``; it is fsynced, renamed
    over ``path``, and the directory fsynced.

    Raises:
        OSError: from the filesystem; the old file is then untouched and no temporary
            file is left behind.
    """
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}{temp_suffix}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view[:WRITE_PIECE_BYTES]) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        tmp.replace(path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_directory(path.parent)
