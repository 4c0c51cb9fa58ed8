"""A background thread that does a map's leftover work while the mapping thread is idle.

``RollingOccupancyMap`` uses it for the transition work a scan leaves behind (chunks to take
out of memory, finished loads to merge). The thread calls one *step* at a time, each a
single chunk's work under the map's write lock, and only while no mapping call (an insert,
a flush) runs: a mapping call announces itself with :meth:`IdleWorker.mapping_call` before
it waits for the lock, and the step checks :attr:`IdleWorker.yield_requested` once it holds
the lock, so a mapping call never waits for more than the one step already under way.

The thread holds the map only weakly (a ``WeakMethod``): it never keeps a dropped map
alive, and ends when the map is gone. An exception in a step ends the thread; it is kept
for the map to raise on the mapping thread (:meth:`IdleWorker.take_error`), and the thread
starts again at the next mapping call once the error was taken.
"""

from __future__ import annotations

import logging
import threading
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Literal

__all__ = ["THREAD_NAME", "IdleStep", "IdleWorker"]

log = logging.getLogger(__name__)

THREAD_NAME = "rolling-bonxai-idle"
"""Name of every idle-maintenance thread."""

IdleStep = Literal["worked", "idle", "waiting"]
"""What a step did: one chunk's work (call again), nothing left, or nothing *yet* (work is
on its way, e.g. loads in flight: call again after ``poll_s``)."""


class IdleWorker:
    """Run a map's idle step on a thread between mapping calls.

    Args:
        step: The map's bound method doing one chunk's work under the write lock; held
            weakly. It must return at once, without work, while :attr:`yield_requested`.
        poll_s: Pause between steps that returned ``"waiting"``, seconds.
    """

    def __init__(self, step: Callable[[], IdleStep], *, poll_s: float) -> None:
        self._step = weakref.WeakMethod(step)
        self._poll_s = poll_s
        self._changed = threading.Condition(threading.Lock())
        self._calls = 0  # mapping calls under way
        self._kick = False  # a mapping call ended since the last round of steps
        self._stopped = False
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None

    @property
    def yield_requested(self) -> bool:
        """A mapping call is under way or waiting, or the worker is stopping."""
        return self._calls > 0 or self._stopped

    @property
    def thread(self) -> threading.Thread | None:
        """The current thread (None before the first mapping call ended)."""
        return self._thread

    @contextmanager
    def mapping_call(self) -> Iterator[None]:
        """Mark a mapping call: the thread yields before its next step and resumes after.

        Enter it before taking the map's write lock. Calls may nest.
        """
        with self._changed:
            self._calls += 1
        try:
            yield
        finally:
            with self._changed:
                self._calls -= 1
                if self._calls == 0 and not self._stopped:
                    self._kick = True
                    self._start_locked()
                    self._changed.notify_all()

    def take_error(self) -> BaseException | None:
        """The exception that ended the thread, once (None if there was none)."""
        with self._changed:
            error, self._error = self._error, None
            return error

    def stop(self) -> None:
        """Stop the thread after its current step and wait for it (idempotent).

        Must not be called with the map's write lock held (the thread may be waiting for
        it). A stopped worker never starts again.
        """
        with self._changed:
            self._stopped = True
            self._changed.notify_all()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join()

    def signal_stop(self) -> None:
        """Ask the thread to end without waiting for it or for its lock (for ``__del__``).

        A finalizer may run while Python shuts down, when a frozen daemon thread may hold
        the lock: taking it would hang the process. The flag alone ends the thread at its
        next look (the map it serves is gone by then anyway).
        """
        self._stopped = True
        if self._changed.acquire(blocking=False):
            try:
                self._changed.notify_all()
            finally:
                self._changed.release()

    def _start_locked(self) -> None:
        if self._error is not None or (self._thread is not None and self._thread.is_alive()):
            return
        self._thread = threading.Thread(target=self._run, name=THREAD_NAME, daemon=True)
        self._thread.start()

    def _wait_for_turn(self, waiting: bool) -> bool:
        """Block until it is the thread's turn; False once the worker stopped.

        Its turn: no mapping call runs, and one ended since the last round (or, when
        ``waiting``, ``poll_s`` passed).
        """
        with self._changed:
            while True:
                if self._stopped:
                    return False
                if self._calls == 0 and self._kick:
                    self._kick = False
                    return True
                timed_out = not self._changed.wait(self._poll_s if waiting else None)
                if timed_out and waiting:
                    self._kick = True

    def _run(self) -> None:
        waiting = False
        while self._wait_for_turn(waiting):
            while True:
                step = self._step()
                if step is None:  # the map is gone
                    return
                try:
                    outcome = step()
                except BaseException as err:  # kept for the mapping thread to raise
                    log.error("idle maintenance failed (raised at the next map call): %s", err)
                    with self._changed:
                        self._error = err
                    return
                finally:
                    del step
                if outcome != "worked":
                    waiting = outcome == "waiting"
                    break
