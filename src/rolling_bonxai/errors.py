"""The package's exception hierarchy.

``RollingBonxaiError`` is the base of every error the library raises on purpose; bad
arguments to a function raise the built-in ``ValueError`` instead.
"""

from __future__ import annotations

__all__ = ["ChunkFormatError", "ConfigError", "RollingBonxaiError", "RosError", "StorageError"]


class RollingBonxaiError(Exception):
    """Base class of all rolling-bonxai errors."""


class ConfigError(RollingBonxaiError):
    """A bad parameter or parameter file; the message names the dotted key."""


class StorageError(RollingBonxaiError):
    """The chunk store could not read or write (permissions, full disk, missing folder)."""


class ChunkFormatError(StorageError):
    """A chunk or grid file/buffer that cannot be decoded (truncated, bad header, mismatch)."""


class RosError(RollingBonxaiError):
    """A ROS 2 front end cannot run (missing ``ros`` extra, DDS failure)."""
