"""Calling numba's ``parallel=True`` kernels safely from several Python threads.

Numba runs ``prange`` loops on one of three threading layers: ``tbb`` and ``omp`` accept
parallel launches from several threads at once; ``workqueue`` (the fallback when neither
TBB nor an OpenMP runtime can be loaded) does not and aborts the process (SIGABRT) when two
threads launch at the same time, for example two maps updated on two threads.

We keep numba's own choice (``tbb``, then ``omp``, then ``workqueue``; ``NUMBA_THREADING_LAYER``
still overrides it) and make every parallel launch go through :func:`parallel_launch`. Until
the layer is known (before the first launch) and whenever it is ``workqueue``, launches are
serialized by one process-wide lock; on ``tbb`` and ``omp`` they run concurrently, lock-free.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numba

__all__ = ["THREADSAFE_LAYERS", "parallel_launch", "threading_layer"]

log = logging.getLogger(__name__)

THREADSAFE_LAYERS = frozenset({"tbb", "omp"})
"""Numba threading layers that accept concurrent parallel launches from several threads."""

_LAUNCH_LOCK = threading.Lock()  # serializes launches while the layer is unknown or unsafe
_layer: str | None = None  # numba's layer, known after the first launch


@contextmanager
def parallel_launch() -> Iterator[None]:
    """Wrap one call of a ``parallel=True`` kernel (see the module docstring)."""
    global _layer
    if _layer in THREADSAFE_LAYERS:
        yield
        return
    with _LAUNCH_LOCK:
        yield
        if _layer is None:
            _layer = str(numba.threading_layer())  # type: ignore[attr-defined]
            if _layer in THREADSAFE_LAYERS:
                log.info("numba threading layer: %s (parallel kernels run concurrently)", _layer)
            else:
                log.warning(
                    "numba threading layer: %s, which cannot run parallel kernels from two "
                    "threads at once; they are serialized (install tbb, or an OpenMP runtime "
                    "such as libgomp, to run them concurrently)",
                    _layer,
                )


def threading_layer() -> str | None:
    """The threading layer the parallel kernels use; None before the first launch."""
    return _layer
