"""rolling-bonxai: chunked, disk-backed probabilistic 3D occupancy mapping."""

from __future__ import annotations

from rolling_bonxai._numba_cache import configure_numba_cache

configure_numba_cache()

from rolling_bonxai.errors import (  # noqa: E402
    ChunkFormatError,
    ConfigError,
    RollingBonxaiError,
    StorageError,
)

__all__ = ["ChunkFormatError", "ConfigError", "RollingBonxaiError", "StorageError"]
__version__ = "0.1.0"
