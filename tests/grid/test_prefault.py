"""Faulting reservation rows in ahead: resident afterwards, contents unchanged, bounded.

Residency is read from the kernel (``/proc/self/smaps``, the mapping's ``Rss``), so these
tests need Linux 5.14 or later (``MADV_POPULATE_WRITE``); elsewhere they skip and say so.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.grid._reserve import populate_rows, populated_ahead, reserve

ROW = 512  # int32 cells per row: 2 KiB, like a block's log-odds

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="reads /proc/self/smaps")


def resident_bytes(array: np.ndarray) -> int:
    """Resident bytes of the mapping that starts at ``array``'s first byte."""
    start = f"{array.ctypes.data:x}-"
    lines = Path("/proc/self/smaps").read_text().splitlines()
    for i, line in enumerate(lines):
        if line.startswith(start):
            for field in lines[i + 1 :]:
                if field.startswith("Rss:"):
                    return int(field.split()[1]) * 1024
    raise AssertionError(f"no mapping starts at {start}")


def fresh_reservation(rows: int) -> np.ndarray:
    array = reserve(rows, (ROW,), np.int32)
    assert array is not None
    if not populate_rows(array, 0, 0) or not populate_rows(array, rows - 1, rows):
        pytest.skip("this kernel cannot populate (MADV_POPULATE_WRITE needs Linux 5.14)")
    return array


def test_populated_rows_become_resident_and_keep_their_contents() -> None:
    array = fresh_reservation(8192)
    array[100, :] = 7
    array[3000, 5] = -3
    before = resident_bytes(array)
    assert populate_rows(array, 0, 4096)
    assert resident_bytes(array) - before >= 4000 * ROW * 4
    assert np.all(array[100] == 7) and array[3000, 5] == -3
    assert np.count_nonzero(array) == ROW + 1  # nothing else was written


def test_a_reservation_that_is_not_one_is_left_alone() -> None:
    assert not populate_rows(np.zeros((64, ROW), np.int32), 0, 64)


def test_rows_ahead_of_a_growing_count_are_faulted_in_and_no_further() -> None:
    array = fresh_reservation(40_000)
    used = [1000]
    ahead = 3000
    base = resident_bytes(array)
    with populated_ahead([array], lambda: used[0], ahead):
        deadline = time.monotonic() + 30
        while resident_bytes(array) - base < ahead * ROW * 4 - 4096:
            assert time.monotonic() < deadline, "the rows ahead never became resident"
            time.sleep(0.01)
        used[0] = 20_000  # the writer moved on: the thread follows from there
        while resident_bytes(array) - base < 2 * ahead * ROW * 4 - 8192:
            assert time.monotonic() < deadline, "the thread did not follow the count"
            time.sleep(0.01)
    assert not any(t.name == "rolling-bonxai-prefault" for t in threading.enumerate())
    # Rows 1000..4000 and 20000..23000 only: never the rows between, never past count + ahead.
    assert resident_bytes(array) - base <= 2 * ahead * ROW * 4 + 8192
    assert not np.any(array)
