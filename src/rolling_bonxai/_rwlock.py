"""A readers-writer lock: many readers at once, or one writer (preferred when waiting).

Used by ``RollingOccupancyMap``: the mapping thread takes it for writing around each step
that changes the grid, every query takes it for reading. A waiting writer blocks new
readers, so four busy query threads cannot starve the mapper. The writer may take the lock
again, for reading or writing, while it holds it (its own queries inside an update).
"""

from __future__ import annotations

import threading

__all__ = ["ReadWriteLock"]


class ReadWriteLock:
    """Writer-preferring readers-writer lock; re-entrant for the thread that writes."""

    __slots__ = ("_changed", "_depth", "_readers", "_waiting_writers", "_writer")

    def __init__(self) -> None:
        self._changed = threading.Condition(threading.Lock())
        self._readers = 0
        self._waiting_writers = 0
        self._writer: int | None = None  # thread ident of the writer
        self._depth = 0  # nested acquisitions by the writer (reads and writes)

    def acquire_read(self) -> None:
        """Wait until no writer holds or waits for the lock, then hold it for reading."""
        me = threading.get_ident()
        with self._changed:
            if self._writer == me:
                self._depth += 1
                return
            while self._writer is not None or self._waiting_writers:
                self._changed.wait()
            self._readers += 1

    def release_read(self) -> None:
        """Release one :meth:`acquire_read`."""
        with self._changed:
            if self._writer == threading.get_ident():
                self._depth -= 1
                return
            self._readers -= 1
            if self._readers == 0:
                self._changed.notify_all()

    def acquire_write(self) -> None:
        """Wait until no reader and no other writer holds the lock, then hold it alone."""
        me = threading.get_ident()
        with self._changed:
            if self._writer == me:
                self._depth += 1
                return
            self._waiting_writers += 1
            try:
                while self._writer is not None or self._readers:
                    self._changed.wait()
            finally:
                self._waiting_writers -= 1
            self._writer = me
            self._depth = 1

    def release_write(self) -> None:
        """Release one :meth:`acquire_write`."""
        with self._changed:
            self._depth -= 1
            if self._depth == 0:
                self._writer = None
                self._changed.notify_all()
