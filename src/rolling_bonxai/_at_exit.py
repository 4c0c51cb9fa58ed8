"""Close the maps a program left open when the interpreter exits, while threads still run.

A script that never calls ``close()`` (no ``with`` block, an exception on its way out) lost
every dirty chunk, and could hang: the map's finalizer ran after Python had frozen its
daemon threads, one of which could hold a lock the finalizer needed. This hook runs at the
start of interpreter shutdown, while ``concurrent.futures`` still runs its worker threads
(the savers) and daemon threads still run, so a normal ``close()`` works there.

Hooks registered with ``threading._register_atexit`` (the mechanism ``concurrent.futures``
itself uses) run in reverse order of registration, before Python joins the program's own
threads; this module registers after ``concurrent.futures.thread``, so it runs first. A
program's other non-daemon threads may still be mapping: the hook waits for them, as
Python would, before closing anything. Where the private function is missing, ``atexit``
is used instead (the savers may have stopped then; ``close()`` says what it could not save).
"""

from __future__ import annotations

import atexit
import concurrent.futures.thread as _futures_thread
import logging
import threading
import weakref
from typing import Protocol

__all__ = ["close_at_exit", "forget_at_exit"]

log = logging.getLogger(__name__)


class _Closable(Protocol):
    def close(self) -> None: ...


_open: weakref.WeakSet[_Closable] = weakref.WeakSet()


def close_at_exit(obj: _Closable) -> None:
    """Close ``obj`` when the interpreter exits, unless :func:`forget_at_exit` came first."""
    _open.add(obj)


def forget_at_exit(obj: _Closable) -> None:
    """``obj`` was closed: nothing to do for it at exit."""
    _open.discard(obj)


def _program_threads() -> list[threading.Thread]:
    """The non-daemon threads Python joins at exit, but thread-pool workers (stopped later)."""
    workers = set(getattr(_futures_thread, "_threads_queues", {}))
    me = threading.current_thread()
    return [t for t in threading.enumerate() if t is not me and not t.daemon and t not in workers]


def _close_left_open() -> None:
    if not _open:
        return
    for thread in _program_threads():
        thread.join()
    for obj in list(_open):
        log.warning(
            "%s was still open at interpreter exit: closing it now, which saves its dirty "
            "chunks; use it in a with block or call close()",
            type(obj).__name__,
        )
        try:
            obj.close()
        except Exception as err:  # the process ends: say what could not be saved
            log.error("closing %s at exit failed, its unsaved chunks are lost: %s", obj, err)


_register = getattr(threading, "_register_atexit", None)
if callable(_register):
    _register(_close_left_open)
else:  # pragma: no cover - every CPython since 3.9 has it
    atexit.register(_close_left_open)
