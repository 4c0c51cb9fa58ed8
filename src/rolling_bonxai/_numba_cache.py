"""Choose a writable numba cache directory before numba is imported.

Numba caches compiled kernels next to the source (``__pycache__``). When the package is
installed read-only (system site-packages, a container image) that fails silently and
every process recompiles. We point ``NUMBA_CACHE_DIR`` at a per-user cache instead,
unless the user already chose one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["configure_numba_cache"]


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError:
        return False
    return True


def configure_numba_cache() -> None:
    """Set ``NUMBA_CACHE_DIR`` when the package directory cannot hold the cache."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    package_pycache = Path(__file__).resolve().parent / "grid" / "__pycache__"
    if _writable(package_pycache):
        return
    candidates = [
        Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rolling_bonxai" / "numba",
        Path(tempfile.gettempdir()) / f"rolling_bonxai-numba-{os.getuid()}",
    ]
    for candidate in candidates:
        if _writable(candidate):
            os.environ["NUMBA_CACHE_DIR"] = str(candidate)
            return
