"""Copy a map between stores (folder -> database, database -> folder, ...), verified.

Chunk bytes are copied unchanged (they are opaque to stores), with each chunk's modification
time; the destination gets the source's geometry in its manifest. Afterwards every chunk is
read back from a fresh read-only view of the destination and compared byte for byte.

:func:`store_as_folder` gives the folder of a folder store as it is, and a database map as a
verified copy in a temporary folder, for the tools that read folders (inspect, export, the
demo's map picture).
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from rolling_bonxai.errors import StorageError
from rolling_bonxai.storage.base import ChunkStore, folder_of, is_database_url, open_store
from rolling_bonxai.storage.postgres import PostgresChunkStore

__all__ = ["CopyReport", "copy_store", "store_as_folder"]

log = logging.getLogger(__name__)

Key = tuple[int, int, int]


@dataclass(frozen=True, slots=True)
class CopyReport:
    """What :func:`copy_store` did.

    Attributes:
        source: The source's location (a folder, or a URL without password).
        destination: The destination's location.
        chunks: Chunks copied.
        bytes: Chunk bytes copied.
        replaced: Keys the destination held before and were replaced (``replace=True``).
        unreadable: Source chunks that could not be read (named with the reason); not copied.
        verified: Chunks read back from the destination identical byte for byte.
    """

    source: str
    destination: str
    chunks: int
    bytes: int
    replaced: tuple[Key, ...]
    unreadable: tuple[tuple[Key, str], ...]
    verified: int


def copy_store(
    source: str | Path,
    destination: str | Path,
    *,
    replace: bool = False,
    clock_ns: Callable[[], int] = time.time_ns,
) -> CopyReport:
    """Copy every chunk of ``source`` into ``destination`` and verify the copy.

    Args:
        source: A folder, ``file://`` URL or ``postgresql://...?map=`` URL; opened read-only.
        destination: The same kinds; created if missing, with the source's geometry.
        replace: Allow a destination that already holds chunks: the source's chunks replace
            the destination's of the same key (a database merge is *not* done: the copy is
            the source's bytes). Without it a non-empty destination is refused.
        clock_ns: Wall clock for reads (access stamps of a read-only source are not written).

    Returns:
        The report.

    Raises:
        StorageError: If the source has no manifest (geometry unknown), the destination is
            not empty (without ``replace``), a write fails, or the verification finds a
            difference (naming the first chunks).
        StoreMismatchError: If the destination was made with another geometry.
    """
    src = open_store(source, resolution=None, chunk_size=None, read_only=True)
    try:
        manifest = src.manifest
        if manifest is None:
            raise StorageError(
                f"{src.location} has no manifest, so its chunk size is unknown: open it once "
                "with the mapper (which adopts it with the chunk size you give) before copying"
            )
        dst = open_store(
            destination, resolution=manifest.resolution, chunk_size=manifest.chunk_size
        )
        try:
            keys = sorted(src.keys())
            existing = dst.keys()
            if existing and not replace:
                raise StorageError(
                    f"{dst.location} already holds {len(existing)} chunk(s): copy into an empty "
                    "store, or pass --replace to overwrite the chunks the source has"
                )
            replaced = tuple(k for k in keys if k in existing)
            copied = 0
            total = 0
            unreadable: list[tuple[Key, str]] = []
            written: dict[Key, bytes] = {}
            for key in keys:
                try:
                    data = src.read(key, clock_ns())
                except (KeyError, StorageError) as err:
                    unreadable.append((key, str(err) or "gone"))
                    log.warning("chunk %s not copied: %s", key, err)
                    continue
                stamp = src.timestamp(key)
                modified = stamp.modified_ns if stamp is not None else clock_ns()
                if isinstance(dst, PostgresChunkStore):
                    dst.write(key, data, modified, overwrite=True)  # a copy, never a merge
                else:
                    dst.write(key, data, modified)
                written[key] = data
                copied += 1
                total += len(data)
            dst_location = dst.location
        finally:
            dst.close()
        verified = _verify(destination, written, clock_ns)
    finally:
        src.close()
    report = CopyReport(
        source=src.location,
        destination=dst_location,
        chunks=copied,
        bytes=total,
        replaced=replaced,
        unreadable=tuple(unreadable),
        verified=verified,
    )
    log.info(
        "copied %d chunks (%d bytes) from %s to %s, verified",
        copied,
        total,
        report.source,
        report.destination,
    )
    return report


def _verify(destination: str | Path, written: dict[Key, bytes], clock_ns: Callable[[], int]) -> int:
    view: ChunkStore = open_store(destination, resolution=None, chunk_size=None, read_only=True)
    bad: list[str] = []
    try:
        for key, data in written.items():
            try:
                got = view.read(key, clock_ns())
            except (KeyError, StorageError) as err:
                bad.append(f"{key}: {err or 'missing'}")
                continue
            if got != data:
                bad.append(f"{key}: {len(got)} bytes differ from the source's {len(data)}")
    finally:
        view.close()
    if bad:
        raise StorageError(
            f"verification of the copy in {destination} failed for {len(bad)} chunk(s): "
            + "; ".join(bad[:10])
        )
    return len(written)


@contextmanager
def store_as_folder(
    store: str | Path, *, on_copied: Callable[[CopyReport], None] | None = None
) -> Iterator[Path]:
    """The store as a folder: a folder store's own folder, a database map copied first.

    A database map is read (read-only: no access stamps are written) into a new temporary
    folder with :func:`copy_store`, which is deleted when the ``with`` block ends; the
    database is never changed.

    Args:
        store: A folder, ``file://`` URL or ``postgresql://...?map=`` URL.
        on_copied: Called with the copy's report once a database map has been copied (not
            called for a folder store), e.g. to tell the user.

    Yields:
        The folder to read.

    Raises:
        StorageError: If the database map cannot be read or has no manifest.
        ValueError: For an unknown URL scheme.
    """
    if not is_database_url(str(store)):
        yield folder_of(store)
        return
    with tempfile.TemporaryDirectory(prefix="rolling-bonxai-db-") as tmp:
        folder = Path(tmp) / "chunks"
        report = copy_store(store, folder)
        if on_copied is not None:
            on_copied(report)
        yield folder
