"""The package's exception hierarchy.

``RollingBonxaiError`` is the base of every error the library raises on purpose; bad
arguments to a function raise the built-in ``ValueError`` instead.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rolling_bonxai.types import ChunkKey

__all__ = [
    "BagError",
    "BagReadError",
    "BagTopicError",
    "ChunkFormatError",
    "ConfigError",
    "MissingExtraError",
    "RollingBonxaiError",
    "RosError",
    "StorageError",
    "StoreLockedError",
    "StoreMismatchError",
    "UnsavedChunksError",
    "ViewerError",
]


class RollingBonxaiError(Exception):
    """Base class of all rolling-bonxai errors."""


class ConfigError(RollingBonxaiError):
    """A bad parameter or parameter file; the message names the dotted key."""


class StorageError(RollingBonxaiError):
    """The chunk store could not read or write (permissions, full disk, missing folder)."""


class UnsavedChunksError(StorageError):
    """Chunks whose data is still only in memory: ``ChunkIO.close`` could not write them.

    Attributes:
        keys: Their chunk keys (see ``ChunkIO.snapshot``).
    """

    def __init__(self, message: str, keys: frozenset[ChunkKey]) -> None:
        super().__init__(message)
        self.keys = keys


class ChunkFormatError(StorageError):
    """A chunk or grid file/buffer that cannot be decoded (truncated, bad header, mismatch)."""


class MissingExtraError(RollingBonxaiError):
    """An optional dependency is not installed; the message names the extra."""


class BagError(RollingBonxaiError):
    """A recorded bag (ROS 1 ``.bag``, ROS 2 bag folder, ``.mcap``) that cannot be used."""


class BagReadError(BagError):
    """A bag that cannot be opened or read, or a message in it that cannot be decoded.

    The message names the file and, for one bad message, its topic, index and log time.

    Attributes:
        recoverable: True for one message that cannot be decoded (the reader can go on past
            it), False when the bag itself cannot be read (further).
        topic: Topic of the bad message, or None.
        index: Index of the bad message on its topic (0-based), or None.
        stamp_ns: Log time of the bad message, ns, or None.
    """

    def __init__(
        self,
        message: str,
        *,
        recoverable: bool = False,
        topic: str | None = None,
        index: int | None = None,
        stamp_ns: int | None = None,
    ) -> None:
        super().__init__(message)
        self.recoverable = recoverable
        self.topic = topic
        self.index = index
        self.stamp_ns = stamp_ns


class BagTopicError(BagError):
    """The wanted topic is not in the bags; the message lists the PointCloud2 topics there."""


class StoreLockedError(StorageError):
    """Another open store (this or another process) owns the chunk folder; names the holder."""


class StoreMismatchError(StorageError):
    """A chunk folder was made with another resolution or chunk size; names both values."""


class ViewerError(RollingBonxaiError):
    """The live viewer could not start (port taken, bad address) or record (MCAP file)."""


class RosError(RollingBonxaiError):
    """A ROS 2 front end cannot run (missing ``ros`` extra, DDS failure)."""
