"""Recycled memory for the block copies an eviction hands to the saver.

A fresh copy's pages fault in as the copy first writes them, about three quarters of the
copy's time on the VM we measured (1.4 against 0.4 µs a block). The saver drops a copy
once its file is written; its memory comes back here, and a later eviction copies into
pages that are already there.

A copy's three arrays are views of one slab, reached through a :class:`_Lease` that numpy
keeps as their base (``__array_interface__``). The slab comes back only when the last view
of it is gone (the lease is freed with it), so memory still read anywhere is never handed
out again.
"""

from __future__ import annotations

import bisect
import threading

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.grid import _kernels as k

__all__ = ["DEFAULT_MAX_IDLE_BYTES", "BlockCopyPool", "slab_rows"]

_LOGODDS_ROW = k.LEAF_CELLS * 4  # bytes of one block's int32 log-odds
_MASK_ROW = k.MASK_WORDS * 8  # bytes of one block's uint64 mask words
_COORDS_ROW = 3 * 4  # bytes of one block's int32 coordinates
_ROW_BYTES = _LOGODDS_ROW + _MASK_ROW + _COORDS_ROW
_MIN_ROWS = 16  # the smallest slab, in block rows
DEFAULT_MAX_IDLE_BYTES = 32 * 2**20
"""Slabs kept for reuse at most, bytes (one in flight beyond it is freed when dropped)."""

BlockRows = tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.uint64]]


def slab_rows(count: int) -> int:
    """Rows of a new slab for ``count`` blocks: ``count`` rounded up to a size class.

    Classes lie an eighth of a power of two apart (under 1/8 of a slab is spare), so a
    slab a copy leaves fits the next copies of about the same size.
    """
    if count <= _MIN_ROWS:
        return _MIN_ROWS
    step = 1 << (count.bit_length() - 4)
    return -(-count // step) * step


def _new_slab(nbytes: int) -> NDArray[np.uint8]:
    """Fresh memory, not zeroed (a test checks that the copies write every element)."""
    return np.empty(nbytes, dtype=np.uint8)  # noqa: TID251


class _Lease:
    """The owner numpy keeps behind the views of one slab; gives the slab back when freed."""

    __slots__ = ("__array_interface__", "_pool", "_rows", "_slab")

    def __init__(self, pool: BlockCopyPool, rows: int, slab: NDArray[np.uint8]) -> None:
        self._pool = pool
        self._rows = rows
        self._slab = slab
        self.__array_interface__ = {
            "shape": slab.shape,
            "typestr": "|u1",
            "data": (slab.ctypes.data, False),
            "version": 3,
        }

    def __del__(self) -> None:
        self._pool.give_back(self._rows, self._slab)


class BlockCopyPool:
    """Slabs for block copies, kept for reuse once every view of them is gone.

    A copy takes the smallest idle slab that holds it, unless that slab is over twice the
    size it would get new (a small copy then takes a new slab: it faults in few pages). At
    most ``max_idle_bytes`` of slabs wait for reuse. Thread-safe: a copy is taken on the
    mapping thread and usually dropped on a saver.
    """

    def __init__(self, max_idle_bytes: int = DEFAULT_MAX_IDLE_BYTES) -> None:
        self._max_idle_bytes = max_idle_bytes
        self._idle_rows: list[int] = []  # ascending, aligned with _idle
        self._idle: list[NDArray[np.uint8]] = []
        self._idle_bytes = 0
        self._lock = threading.Lock()
        self.reused = 0  # copies that took an idle slab
        self.allocated = 0  # copies that took a new one

    @property
    def idle_bytes(self) -> int:
        """Bytes of the slabs waiting for reuse."""
        return self._idle_bytes

    def block_rows(self, count: int) -> BlockRows:
        """Uninitialised (count, 3) int32 coords, (count, 512) int32 log-odds, (count, 8) masks.

        The caller writes every element before use: the memory may hold an older copy.
        """
        wanted = slab_rows(count)
        slab = None
        with self._lock:
            at = bisect.bisect_left(self._idle_rows, count)
            if at < len(self._idle) and self._idle_rows[at] <= 2 * wanted:
                wanted = self._idle_rows.pop(at)
                slab = self._idle.pop(at)
                self._idle_bytes -= slab.nbytes
                self.reused += 1
            else:
                self.allocated += 1
        if slab is None:
            slab = _new_slab(wanted * _ROW_BYTES)
        memory = np.asarray(_Lease(self, wanted, slab))
        logodds_end = wanted * _LOGODDS_ROW
        mask_end = logodds_end + wanted * _MASK_ROW
        logodds = memory[: count * _LOGODDS_ROW].view(np.int32)
        mask = memory[logodds_end : logodds_end + count * _MASK_ROW].view(np.uint64)
        coords = memory[mask_end : mask_end + count * _COORDS_ROW].view(np.int32)
        return (
            coords.reshape(count, 3),
            logodds.reshape(count, k.LEAF_CELLS),
            mask.reshape(count, k.MASK_WORDS),
        )

    def clear(self) -> None:
        """Free the idle slabs (copies in use are not affected)."""
        with self._lock:
            self._idle_rows.clear()
            self._idle.clear()
            self._idle_bytes = 0

    def give_back(self, rows: int, slab: NDArray[np.uint8]) -> None:
        """Keep ``slab`` (of ``rows`` block rows) for reuse, room permitting (its lease's end)."""
        with self._lock:
            if self._idle_bytes + slab.nbytes > self._max_idle_bytes:
                return
            at = bisect.bisect_left(self._idle_rows, rows)
            self._idle_rows.insert(at, rows)
            self._idle.insert(at, slab)
            self._idle_bytes += slab.nbytes
