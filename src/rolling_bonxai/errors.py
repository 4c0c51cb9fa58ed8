"""The package's exception hierarchy.

``RollingBonxaiError`` is the base of every error the library raises on purpose; bad
arguments to a function raise the built-in ``ValueError`` instead.
"""

from __future__ import annotations

__all__ = [
    "ChunkFormatError",
    "ConfigError",
    "RollingBonxaiError",
    "StorageError",
    "ViewerError",
]


class RollingBonxaiError(Exception):
    """Base class of all rolling-bonxai errors."""


class ConfigError(RollingBonxaiError):
    """A bad parameter or parameter file; the message names the dotted key."""


class StorageError(RollingBonxaiError):
    """The chunk store could not read or write (permissions, full disk, missing folder)."""


class ChunkFormatError(StorageError):
    """A chunk or grid file/buffer that cannot be decoded (truncated, bad header, mismatch)."""


class ViewerError(RollingBonxaiError):
    """The live viewer could not start (port taken, bad address) or record (MCAP file)."""
