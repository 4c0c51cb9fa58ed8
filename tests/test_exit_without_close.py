"""A program that never closes its map still saves every chunk when it exits, and exits.

Each case runs a real child interpreter that maps into a real folder and ends without
``close()``: at the end of ``main``, through an uncaught exception, or with a non-daemon
thread that goes on mapping after ``main`` returned. The child writes the cells it had in
memory just before; the parent reads the store back and compares.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.storage.filesystem import FileChunkStore

REPO_ROOT = Path(__file__).resolve().parents[1]
EXIT_TIMEOUT_S = 120.0  # the child maps 15 small scans: seconds, unless it hangs at exit

PRELUDE = r"""
import sys, threading
import numpy as np
import rolling_bonxai as rb
from tests.conftest import ring_scan, rolling_params

store, cells_file, ending = sys.argv[1], sys.argv[2], sys.argv[3]
rm = rb.RollingOccupancyMap(rolling_params(store))

def drive(xs):
    for x in xs:
        origin = np.array([float(x), 0.05, 0.05])
        rm.insert_point_cloud(ring_scan(origin, 1.2), origin)

def keep_cells():
    voxels, values = rm.cells()
    np.savez(cells_file, voxels=voxels, values=values)

if ending == "thread":  # main returns while a non-daemon thread still maps
    def late():
        drive(np.arange(0.0, 6.0, 0.4))
        keep_cells()
    threading.Thread(target=late).start()
else:
    drive(np.arange(0.0, 6.0, 0.4))
    keep_cells()
    if ending == "raise":
        raise RuntimeError("the program fails before it closes its map")
"""


def store_cells(root: Path) -> dict[tuple[int, int, int], int]:
    """Every cell of every chunk file in ``root``."""
    cells: dict[tuple[int, int, int], int] = {}
    store = FileChunkStore(root, read_only=True)
    for key in sorted(store.keys()):
        decoded = decode_cells(store.read(key, 0))
        for v, x in zip(decoded.voxels.tolist(), decoded.logodds.tolist(), strict=True):
            cells[(v[0], v[1], v[2])] = x
    return cells


def cells_in_memory(path: Path) -> dict[tuple[int, int, int], int]:
    kept = np.load(path)
    pairs = zip(kept["voxels"].tolist(), kept["values"].tolist(), strict=True)
    return {(v[0], v[1], v[2]): x for v, x in pairs}


@pytest.mark.parametrize("ending", ["return", "raise", "thread"])
def test_a_map_left_open_is_closed_and_saved_at_exit(tmp_path: Path, ending: str) -> None:
    root, kept = tmp_path / "map", tmp_path / "cells.npz"
    child = subprocess.run(
        [sys.executable, "-c", PRELUDE, str(root), str(kept), ending],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=EXIT_TIMEOUT_S,  # it used to hang here, in the map's finalizer
        check=False,
    )
    assert child.returncode == (1 if ending == "raise" else 0), child.stderr
    assert "still open at interpreter exit: closing it now" in child.stderr
    assert "closed" not in child.stderr.replace("closing it", "")  # no insert after close
    in_memory = cells_in_memory(kept)
    assert len(in_memory) > 1000
    on_disk = store_cells(root)
    # Chunks the drive left behind were saved while mapping; the rest only at exit.
    assert {k: on_disk.get(k) for k in in_memory} == in_memory
