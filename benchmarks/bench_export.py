"""Export, C++ import and StoreView on synthetic stores of growing size.

Usage:
    .venv/bin/python benchmarks/bench_export.py              # stores of 27 and 216 chunks
    .venv/bin/python benchmarks/bench_export.py --sizes 3,4   # cubes of 3^3 and 4^3 chunks

Each store is a cube of ``s^3`` chunks (0.1 m voxels, 3.2 m chunks = 32^3 voxels) with
``--fill`` of each chunk's voxels holding a random cell. Measured per store size:

* ``export_store`` to binary PLY (occupied + free, probability): seconds, points/s, and the
  peak of Python-traced memory (``tracemalloc``) during the export; bounded memory shows as a
  peak that does not grow with the store.
* ``export_upstream`` (holds all cells by design): seconds and traced peak.
* ``import_cpp_folder`` of the same cells laid out as C++ files: seconds.
* ``StoreView``: 100k random point queries with a 27-chunk cache: seconds.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from _common import machine_info

from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.export import StoreView, export_store, export_upstream, import_cpp_folder
from rolling_bonxai.grid.bonxai_format import encode_cells
from rolling_bonxai.storage.filesystem import FileChunkStore

RES, CHUNK = 0.1, 3.2


def _traced(fn: Callable[[], Any]) -> tuple[float, float, Any]:
    tracemalloc.start()
    start = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - start
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return seconds, peak / 2**20, out


def _build(root: Path, side: int, fill: float, seed: int) -> int:
    cs = ChunkCoordinateSystem(RES, CHUNK)
    n = cs.voxels_per_chunk
    rng = np.random.default_rng(seed)
    store = FileChunkStore(root)
    cells = 0
    for cx in range(side):
        for cy in range(side):
            for cz in range(side):
                lo, _ = cs.chunk_voxel_bounds((cx, cy, cz))
                k = int(fill * n**3)
                flat = rng.choice(n**3, size=k, replace=False)
                local = np.stack([flat % n, (flat // n) % n, flat // (n * n)], axis=1)
                vox = (local + lo).astype(np.int32)
                values = rng.integers(-2_000_000, 3_000_000, k).astype(np.int32)
                store.write((cx, cy, cz), encode_cells(vox, values, RES), now_ns=1)
                cells += k
    return cells


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="3,6", help="cube sides in chunks, comma-separated")
    parser.add_argument("--fill", type=float, default=0.05, help="share of voxels with a cell")
    args = parser.parse_args()
    info = machine_info()
    print(f"machine: {info}")
    print(
        "| chunks | cells | PLY export s | Mpts/s | PLY peak MiB | upstream s | upstream peak "
        "MiB | C++ import s | 100k StoreView queries s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for side in (int(s) for s in args.sizes.split(",")):
        tmp = Path(tempfile.mkdtemp(prefix="bench_export_"))
        try:
            cells = _build(tmp / "store", side, args.fill, seed=side)
            store = tmp / "store"
            t_ply, peak_ply, report = _traced(
                partial(
                    export_store,
                    store,
                    tmp / "map.ply",
                    include_free=True,
                    with_probability=True,
                )
            )
            t_up, peak_up, _ = _traced(partial(export_upstream, store, tmp / "m.bonxai"))
            start = time.perf_counter()
            import_cpp_folder(tmp / "store", tmp / "imported", resolution=RES, chunk_size=CHUNK)
            t_imp = time.perf_counter() - start
            view = StoreView(tmp / "store", cache_chunks=27, chunk_size=CHUNK)
            pts = np.random.default_rng(0).uniform(-1.6, side * CHUNK - 1.6, (100_000, 3))
            start = time.perf_counter()
            view.is_occupied(pts)
            t_view = time.perf_counter() - start
            print(
                f"| {side**3} | {cells:,} | {t_ply:.2f} | {report.points / t_ply / 1e6:.2f} | "
                f"{peak_ply:.1f} | {t_up:.2f} | {peak_up:.1f} | {t_imp:.2f} | {t_view:.3f} |"
            )
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
