"""Hold back Ctrl-C during multi-step state changes (the interrupt model of docs/threads.md).

Python raises ``KeyboardInterrupt`` between any two bytecodes of the main thread, so a
Ctrl-C could land between two steps that belong together (take a chunk's cells out of the
grid, hand them to the saver). :func:`deferred_sigint` turns such a stretch of code into a
critical section: while it runs, SIGINT only records that it arrived, and the
``KeyboardInterrupt`` is raised when the section ends, at a safe point.

It acts only where Python's default handler is installed and only on the main thread (the
only thread that receives signals); an application with its own SIGINT handler (the CLI,
which only sets a flag) keeps it. Sections nest: an inner one does nothing. An outer one
costs three calls into ``signal`` (about 9 us), an inner one about 1 us.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["deferred_sigint"]

log = logging.getLogger(__name__)

_main_thread_depth = 0  # sections open on the main thread (only it changes this)


@contextmanager
def deferred_sigint() -> Iterator[None]:
    """Run the ``with`` body with SIGINT deferred; raise ``KeyboardInterrupt`` after it.

    If the body itself raises, that exception propagates and the deferred interrupt is
    raised in its place (chained to it), so a Ctrl-C is never lost.
    """
    global _main_thread_depth
    if threading.current_thread() is not threading.main_thread() or _main_thread_depth:
        yield  # another thread, or inside a section already
        return
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    received: list[int] = []

    def record(signum: int, frame: FrameType | None) -> None:
        del frame
        received.append(signum)

    previous = signal.signal(signal.SIGINT, record)
    _main_thread_depth += 1
    try:
        yield
    finally:
        _main_thread_depth -= 1
        signal.signal(signal.SIGINT, previous)
        if received:
            log.info("Ctrl-C held back until the end of a multi-step change; raising it now")
            raise KeyboardInterrupt
