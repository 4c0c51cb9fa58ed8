"""Arrays over reserved virtual memory: room to grow in place, memory only where written.

A grid whose arrays grow by copying pays, at every growth, one pass over every used row
plus faulting in the fresh copy: hundreds of milliseconds for a few hundred MB, on the
mapping thread, or a background thread that competes with it for both cores. Instead the
rows are reserved once as anonymous virtual memory. ``MAP_NORESERVE`` commits no memory:
untouched pages read as zeros and are not resident, so a reservation far larger than the
grid costs address space only. A growth inside the reservation is a longer view of the same
memory and copies nothing.

The mapping does not ask for transparent huge pages (``MADV_HUGEPAGE``). A huge page costs
its first write a 2 MiB fault: cheap where the kernel has such pages at hand, slow where it
must compact memory or, in a VM that hands free memory back to its host (free page
reporting), where the host must back the page again. On the VMs we measured, the scans
that wrote new blocks were up to 3x slower with them, and the first cold street insert of
a process 2-3x slower (see benchmarks/README.md, fourteenth round).

Where a mapping cannot be made (no ``mmap``, strict overcommit refusing the size),
``reserve`` returns None and the caller grows by copying, as small grids always do.

The first write of each fresh page is a page fault: about 1.4 us per 4 KiB page here, over
100 ms for the 300 MB of a cold 5 cm street scan. ``populated_ahead`` moves those faults to
a second thread while the first creates blocks (``MADV_POPULATE_WRITE``: one system call
for many pages, contents unchanged, so it is safe beside the writer), for at most a given
number of rows beyond those in use.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import math
import mmap
import os
import sys
import threading
from collections.abc import Callable, Iterator, Sequence

import numpy as np
from numpy.typing import DTypeLike, NDArray

__all__ = [
    "physical_memory_bytes",
    "populate_rows",
    "populated_ahead",
    "release_rows",
    "reserve",
]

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


_MADV_POPULATE_WRITE = 23  # Linux 5.14+


def _load_madvise() -> Callable[[int, int, int], int] | None:
    """Libc's ``madvise`` through ctypes (which releases the GIL during the call), or None."""
    if sys.platform != "linux":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        fn = libc.madvise
    except (OSError, AttributeError, TypeError):
        return None
    fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


_madvise = _load_madvise()


def populate_rows(array: NDArray[np.generic], start: int, stop: int) -> bool:
    """Fault in the pages of rows ``start .. stop-1`` of a reservation, contents unchanged.

    ``MADV_POPULATE_WRITE`` makes the pages resident as a write would, in one system call,
    without writing: safe while another thread writes the same rows. The GIL is released
    during the call. Returns False where the kernel or the array cannot (not a
    reservation, not Linux, a kernel before 5.14); nothing is changed then.
    """
    buffer = _mapping_of(array)
    if buffer is None or _madvise is None:
        return False
    row_bytes = array.itemsize * math.prod(array.shape[1:])
    page = mmap.PAGESIZE
    first = int(start) * row_bytes // page * page
    end = min(-(-(int(stop) * row_bytes) // page) * page, len(buffer) // page * page)
    if first >= end:
        return True
    address = array.ctypes.data + first
    return int(_madvise(address, end - first, _MADV_POPULATE_WRITE)) == 0


_POPULATE_STEP_ROWS = 1024
_POPULATE_IDLE_S = 0.0005


@contextlib.contextmanager
def populated_ahead(
    reservations: Sequence[NDArray[np.generic]], used_rows: Callable[[], int], rows_ahead: int
) -> Iterator[None]:
    """While the block runs, a thread keeps rows ``used_rows() .. + rows_ahead`` resident.

    Meant for a block in which another thread (a numba kernel without the GIL) writes new
    rows one after the other: the page faults of those first writes then happen here, on
    the other core, in batches. ``used_rows`` is read while it changes (a row count that
    only grows). The thread stops when the block ends, or at once where populating is not
    supported.
    """
    stop = threading.Event()

    def populate() -> None:
        done = 0
        while not stop.is_set():
            used = used_rows()
            done = max(done, used)  # rows the writer reached are resident already
            target = min(used + rows_ahead, reservations[0].shape[0])
            if done >= target:
                stop.wait(_POPULATE_IDLE_S)
                continue
            end = min(done + _POPULATE_STEP_ROWS, target)
            if not all(populate_rows(r, done, end) for r in reservations):
                return
            done = end

    worker = threading.Thread(target=populate, name="rolling-bonxai-prefault", daemon=True)
    worker.start()
    try:
        yield
    finally:
        stop.set()
        worker.join()


def _mapping_of(array: NDArray[np.generic]) -> mmap.mmap | None:
    base: object = array
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, memoryview):  # what np.frombuffer keeps of the mapping
        base = base.obj
    return base if isinstance(base, mmap.mmap) else None
