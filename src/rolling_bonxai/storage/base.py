"""The ``ChunkStore`` protocol and :func:`open_store`, which picks a store by URL.

Two implementations: :class:`~rolling_bonxai.storage.filesystem.FileChunkStore` (a folder,
the C++ layout) and :class:`~rolling_bonxai.storage.postgres.PostgresChunkStore` (tables in
a PostgreSQL database several robots share, extra ``pg``). :class:`~rolling_bonxai.chunk_io.
ChunkIO` and the rolling map only use what the protocol names.

Every method may be called from several threads at once. Chunk bytes are opaque to a store
(the Bonxai chunk format, :mod:`rolling_bonxai.grid.bonxai_format`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path
from typing import Protocol, runtime_checkable
from urllib.parse import unquote, urlsplit

from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.storage.manifest import StoreManifest

__all__ = [
    "POSTGRES_SCHEMES",
    "ChunkStore",
    "folder_of",
    "is_database_url",
    "open_store",
    "store_overrides",
]

log = logging.getLogger(__name__)

Key = tuple[int, int, int]

POSTGRES_SCHEMES = ("postgresql", "postgres")
"""URL schemes that select the PostgreSQL store."""


@runtime_checkable
class ChunkStore(Protocol):
    """What the chunk I/O and the rolling map need from a store (thread-safe)."""

    @property
    def location(self) -> str:
        """Where the store is, for messages: a folder, or a URL without its password."""
        ...

    @property
    def read_only(self) -> bool:
        """Whether writes are refused."""
        ...

    @property
    def manifest(self) -> StoreManifest | None:
        """The store's geometry (resolution, chunk size, cell format), if known."""
        ...

    @property
    def bytes_written(self) -> int:
        """Chunk bytes written since the store was opened."""
        ...

    @property
    def bytes_read(self) -> int:
        """Chunk bytes read since the store was opened."""
        ...

    @property
    def quarantined_count(self) -> int:
        """Chunks set aside since the store was opened."""
        ...

    def describe_key(self, key: Key) -> str:
        """Where the chunk ``key`` lives, for messages (a file path, or table and key)."""
        ...

    def keys(self) -> frozenset[Key]:
        """Keys of every stored chunk (from an index; cheap)."""
        ...

    def contains(self, key: Key) -> bool:
        """Whether a chunk is stored for ``key`` (from an index; cheap)."""
        ...

    def contains_many(self, keys: Iterable[Key]) -> list[bool]:
        """``contains`` of each key, in order (one look at the index)."""
        ...

    def timestamp(self, key: Key) -> ChunkTimestamp | None:
        """The chunk's stamps (creation, modified, accessed, count), or None."""
        ...

    def read(self, key: Key, now_ns: int) -> bytes:
        """The chunk's bytes, verified; records the access.

        Raises:
            KeyError: If no chunk is stored for ``key``.
            ChunkFormatError: If the stored bytes fail their integrity check.
            StorageError: If the store cannot be read.
        """
        ...

    def write(self, key: Key, data: bytes, now_ns: int) -> ChunkTimestamp:
        """Store a chunk atomically (all or nothing); returns its new stamp.

        Raises:
            StorageError: If it cannot be written; the previous chunk stays readable.
        """
        ...

    def quarantine(self, key: Key, reason: str, now_ns: int) -> Path | str:
        """Set the chunk aside (kept, no longer loaded); returns where it went.

        Raises:
            KeyError: If no chunk is stored for ``key``.
            StorageError: If it cannot be moved.
        """
        ...

    def adopt(self, key: Key) -> bool:
        """The map put the chunk's last read into memory: take it as the base of later saves.

        Returns False if that read must not be used (this store saved the key since); True
        otherwise (also when there is nothing to adopt, and always for a single-owner store).
        """
        ...

    def changed_elsewhere(self) -> frozenset[Key]:
        """Keys this process loaded or saved whose stored chunk holds evidence it lacks.

        Another writer (robot) saved them since, or a save of ours merged with another
        writer's version. Cheap (no I/O); empty for a store with a single owner.
        """
        ...

    def close(self) -> None:
        """Release the store (idempotent); writes are refused afterwards."""
        ...


def is_database_url(url_or_path: str) -> bool:
    """Whether ``url_or_path`` names a PostgreSQL store (``postgresql://`` or ``postgres://``)."""
    scheme, sep, _ = str(url_or_path).partition("://")
    return bool(sep) and scheme.lower() in POSTGRES_SCHEMES


def store_overrides(url_or_path: str) -> dict[str, object]:
    """Parameter overrides that make a map use this store (``--store``): I/O on.

    A database URL sets ``rolling.storage.url``; a folder or ``file://`` URL sets
    ``rolling.storage.full_save_folder_path`` (and clears the URL).
    """
    text = str(url_or_path)
    out: dict[str, object] = {"rolling.asyncio.enable_io": True}
    if is_database_url(text):
        out["rolling.storage.url"] = text
    else:
        out["rolling.storage.full_save_folder_path"] = str(folder_of(text))
        out["rolling.storage.url"] = ""
    return out


def folder_of(url_or_path: str | Path) -> Path:
    """The folder of a path or ``file://`` URL.

    Raises:
        ValueError: For a ``file://`` URL naming another host, or another URL scheme.
    """
    text = str(url_or_path)
    if "://" not in text:
        return Path(text)
    parts = urlsplit(text)
    if parts.scheme.lower() != "file":
        raise ValueError(
            f"unknown store URL scheme {parts.scheme!r} in {text!r}: use a folder path, "
            "file:///path, or postgresql://user@host:port/db?map=name"
        )
    if parts.netloc not in ("", "localhost"):
        raise ValueError(f"file URL {text!r} names host {parts.netloc!r}: only local folders")
    return Path(unquote(parts.path))


def open_store(
    url_or_path: str | Path,
    *,
    resolution: float | None,
    chunk_size: float | None,
    read_only: bool = False,
    clamp: tuple[int, int] | None = None,
) -> ChunkStore:
    """Open the chunk store named by ``url_or_path``.

    Args:
        url_or_path: A folder path or ``file://`` URL (a :class:`FileChunkStore`), or a
            ``postgresql://user@host:port/db?map=name`` URL (a :class:`PostgresChunkStore`;
            the password comes from libpq's usual places, see ``docs/postgres.md``).
        resolution: Voxel edge in metres, checked against (or recorded in) the manifest;
            ``None`` with ``chunk_size=None`` checks nothing.
        chunk_size: Chunk edge in metres.
        read_only: Open a view that never writes.
        clamp: (min, max) fixed-point log-odds (scale 1e6) used when a database store merges
            two robots' evidence; ignored by the file store. Default: the package defaults.

    Raises:
        MissingExtraError: For a database URL without the ``pg`` extra installed.
        StorageError: If the store cannot be opened (see each store).
        ValueError: For an unknown URL scheme.
    """
    text = str(url_or_path)
    if is_database_url(text):
        from rolling_bonxai.storage.postgres import PostgresChunkStore

        return PostgresChunkStore(
            text, resolution=resolution, chunk_size=chunk_size, read_only=read_only, clamp=clamp
        )
    from rolling_bonxai.storage.filesystem import FileChunkStore

    return FileChunkStore(
        folder_of(text), resolution=resolution, chunk_size=chunk_size, read_only=read_only
    )
