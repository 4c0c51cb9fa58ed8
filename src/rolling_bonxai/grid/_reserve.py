"""Arrays over reserved virtual memory: room to grow in place, memory only where written.

A grid whose arrays grow by copying pays, at every growth, one pass over every used row
plus faulting in the fresh copy: hundreds of milliseconds for a few hundred MB, on the
mapping thread, or a background thread that competes with it for both cores. Instead the
rows are reserved once as anonymous virtual memory. ``MAP_NORESERVE`` commits no memory:
untouched pages read as zeros and are not resident, so a reservation far larger than the
grid costs address space only. A growth inside the reservation is a longer view of the same
memory and copies nothing.

The mapping does not ask for transparent huge pages (``MADV_HUGEPAGE``). Where the kernel
compacts memory for madvised regions on a fault (``defrag`` = ``madvise``, the usual
setting) a first write could stall for milliseconds; on the real building data that made
the scans that wrote new blocks up to 3x slower than 4 KiB pages (see benchmarks/README.md).

Where a mapping cannot be made (no ``mmap``, strict overcommit refusing the size),
``reserve`` returns None and the caller grows by copying, as small grids always do.
"""

from __future__ import annotations

import math
import mmap
import os
import sys

import numpy as np
from numpy.typing import DTypeLike, NDArray

__all__ = ["physical_memory_bytes", "release_rows", "reserve"]

_MAP_NORESERVE = getattr(mmap, "MAP_NORESERVE", 0x4000 if sys.platform == "linux" else 0)


def physical_memory_bytes() -> int:
    """Installed RAM in bytes, or 8 GiB where the system does not say."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return 8 << 30


def reserve(rows: int, row_shape: tuple[int, ...], dtype: DTypeLike) -> NDArray[np.generic] | None:
    """A zeroed (rows, *row_shape) array over an anonymous mapping of its own, or None.

    Pages become resident when first written. None where the mapping is refused.
    """
    shape = (int(rows), *row_shape)
    item = np.dtype(dtype)
    nbytes = math.prod(shape) * item.itemsize
    if nbytes == 0 or not hasattr(mmap, "MAP_PRIVATE"):
        return None
    try:
        buffer = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | _MAP_NORESERVE)
    except (OSError, ValueError, OverflowError):
        return None
    return np.frombuffer(buffer, dtype=item).reshape(shape)


def release_rows(array: NDArray[np.generic], start: int) -> None:
    """Hand the pages of rows ``start..`` of a reservation back to the system.

    ``array`` must be what :func:`reserve` returned (it starts where its mapping starts).
    The rows read as zeros afterwards. Arrays that are not reservations are left alone.
    """
    buffer = _mapping_of(array)
    if buffer is None:
        return
    row_bytes = array.itemsize * math.prod(array.shape[1:])
    page = mmap.PAGESIZE
    first = -(-(int(start) * row_bytes) // page) * page
    end = len(buffer) // page * page
    if first < end and hasattr(mmap, "MADV_DONTNEED"):
        buffer.madvise(mmap.MADV_DONTNEED, first, end - first)


def _mapping_of(array: NDArray[np.generic]) -> mmap.mmap | None:
    base: object = array
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, memoryview):  # what np.frombuffer keeps of the mapping
        base = base.obj
    return base if isinstance(base, mmap.mmap) else None
