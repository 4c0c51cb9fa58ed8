"""Insert-scan benchmark: rolling_bonxai.grid.OccupancyMap against octomap-python.

Run from the repository root:

    .venv/bin/python benchmarks/bench_insert_scan.py            # full run (5 runs each)
    .venv/bin/python benchmarks/bench_insert_scan.py --quick    # 3 runs, 5 real scans

Both mappers get identical input (float32-rounded world-frame points and origins), the
same sensor model (hit 0.7, miss 0.4, clamp 0.12/0.97, threshold 0.5) and the same
max range. Octomap runs single-threaded (the PyPI wheel is built without OpenMP).
See benchmarks/README.md for what each column means.
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (
    AVIA_DIR,
    CLAMP_MAX,
    CLAMP_MIN,
    HIT,
    MISS,
    THRESHOLD,
    Workload,
    avia_workload,
    depth_workload,
    jaccard,
    lidar_workload,
    machine_info,
    octomap_insert,
    octomap_labels_at,
    octomap_occupied,
    octomap_tree,
)

MB = 1024.0**2


def _options() -> Any:
    from rolling_bonxai.grid import OccupancyOptions

    return OccupancyOptions(
        hit=HIT, miss=MISS, clamp_min=CLAMP_MIN, clamp_max=CLAMP_MAX, threshold=THRESHOLD
    )


def _ours_insert(m: Any, wl: Workload) -> None:
    for cloud, origin in zip(wl.clouds, wl.origins, strict=True):
        m.insert_point_cloud(cloud, origin, wl.max_range)


def _timed(fn: Any) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def bench_ours(wl: Workload, runs: int) -> dict[str, Any]:
    from rolling_bonxai.grid import OccupancyMap

    opts = _options()
    _ours_insert(OccupancyMap(wl.resolution, opts), wl)  # untimed: first-call effects
    cold, warm = [], []
    m = None
    occ_cold = None
    for _ in range(runs):
        m = OccupancyMap(wl.resolution, opts)
        gc.collect()
        cold.append(_timed(lambda m=m: _ours_insert(m, wl)))
        occ_cold = m.occupied_voxels()
        warm.append(_timed(lambda m=m: _ours_insert(m, wl)))
    assert m is not None and occ_cold is not None
    fresh = OccupancyMap(wl.resolution, opts)
    _ours_insert(fresh, wl)
    return {
        "cold_s": statistics.median(cold),
        "warm_s": statistics.median(warm),
        "occ_cold": occ_cold,
        "occ_warm": m.occupied_voxels(),
        "free_cold": fresh.free_voxels(),
        "cells": fresh.active_cell_count,
        "alloc_voxels": fresh.allocated_voxel_count,
        "mem_bytes": fresh.memory_usage_bytes,
        "cells_warm": m.active_cell_count,
        "mem_bytes_warm": m.memory_usage_bytes,
    }


def bench_octomap(wl: Workload, runs: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for discretize in (False, True):
        octomap_insert(octomap_tree(wl.resolution), wl, discretize)  # untimed
        cold, warm = [], []
        tree = None
        occ_cold = None
        for _ in range(runs):
            tree = octomap_tree(wl.resolution)
            gc.collect()
            cold.append(_timed(lambda t=tree, d=discretize: octomap_insert(t, wl, d)))
            if not discretize:
                occ_cold = octomap_occupied(tree, wl)
            warm.append(_timed(lambda t=tree, d=discretize: octomap_insert(t, wl, d)))
        key = "disc_" if discretize else ""
        out[key + "cold_s"] = statistics.median(cold)
        out[key + "warm_s"] = statistics.median(warm)
        if not discretize:
            assert tree is not None
            out["occ_cold"] = occ_cold
            out["occ_warm"] = octomap_occupied(tree, wl)
    # the binding copies points into a C++ Pointcloud in a Python-level loop; time that alone
    # with a range so short that no ray leaves its origin voxel
    tiny = Workload(wl.name, wl.resolution, 1e-4, wl.clouds, wl.origins)
    out["binding_s"] = statistics.median(
        _timed(lambda: octomap_insert(octomap_tree(wl.resolution), tiny, False))
        for _ in range(runs)
    )
    tree = octomap_tree(wl.resolution)
    octomap_insert(tree, wl, False)
    out["tree"] = tree
    out["mem_bytes"] = int(tree.memoryUsage())
    out["nodes"] = int(tree.size())
    out["leaves"] = int(tree.getNumLeafNodes())
    return out


# ----------------------------------------------------------------------- subprocess parts
_CHILD_MEM = r"""
import gc, json, sys
from pathlib import Path
import numpy as np
impl, path, res, max_range = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
data = np.load(path)
n = int(data["n"])
clouds = [data[f"c{i}"] for i in range(n)]
origins = [data[f"o{i}"] for i in range(n)]
if impl == "ours":
    from rolling_bonxai.grid import OccupancyMap, OccupancyOptions, warmup
    warmup()
    opts = OccupancyOptions(hit=0.7, miss=0.4, clamp_min=0.12, clamp_max=0.97, threshold=0.5)
    m = OccupancyMap(res, opts)
    def insert():
        for c, o in zip(clouds, origins):
            m.insert_point_cloud(c, o, max_range)
else:
    import octomap
    t = octomap.OcTree(res)
    t.setProbHit(0.7); t.setProbMiss(0.4); t.setClampingThresMin(0.12)
    t.setClampingThresMax(0.97); t.setOccupancyThres(0.5)
    t.insertPointCloud(np.zeros((1, 3)), np.full(3, 100.0), maxrange=1.0)
    def insert():
        for c, o in zip(clouds, origins):
            t.insertPointCloud(c, o, maxrange=max_range)
def status(key):
    # VmRSS: resident now; VmHWM: peak resident of this process image (reset by exec, so
    # unlike ru_maxrss it does not inherit the parent's peak)
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    raise KeyError(key)
gc.collect()
rss0, hwm0 = status("VmRSS"), status("VmHWM")
insert()
rss1, hwm1 = status("VmRSS"), status("VmHWM")
print(json.dumps({"rss_growth": rss1 - rss0, "peak_growth": hwm1 - rss0, "hwm_before": hwm0}))
"""


def child_memory(impl: str, wl: Workload, tmp: Path) -> dict[str, float]:
    path = tmp / "cloud.npz"
    arrays: dict[str, Any] = {"n": np.array(len(wl.clouds))}
    for i, (c, o) in enumerate(zip(wl.clouds, wl.origins, strict=True)):
        arrays[f"c{i}"] = c
        arrays[f"o{i}"] = o
    np.savez(path, **arrays)
    cmd = [sys.executable, "-c", _CHILD_MEM, impl, str(path), str(wl.resolution)]
    cmd.append(str(wl.max_range))
    res = subprocess.run(cmd, check=True, capture_output=True, text=True)
    parsed: dict[str, float] = json.loads(res.stdout.strip().splitlines()[-1])
    return parsed


_WARM_START = {
    "ours": (
        "import numpy as np\n"
        "from rolling_bonxai.grid import OccupancyMap\n"
        "rng = np.random.default_rng(0)\n"
        "p = rng.uniform(-5, 5, (1000, 3))\n"
        "m = OccupancyMap(0.1)\n"
        "m.insert_point_cloud(p, np.zeros(3), 10.0)\n"
        "assert m.active_cell_count > 0\n"
    ),
    "octomap": (
        "import numpy as np\n"
        "import octomap\n"
        "rng = np.random.default_rng(0)\n"
        "p = rng.uniform(-5, 5, (1000, 3))\n"
        "t = octomap.OcTree(0.1)\n"
        "t.insertPointCloud(p, np.zeros(3), maxrange=10.0)\n"
        "assert t.size() > 0\n"
    ),
    "python+numpy": "import numpy as np\n",
}


def warm_start_times(runs: int) -> dict[str, float]:
    """End-to-end wall time of a fresh interpreter that imports and inserts 1000 points."""
    out = {}
    for name, code in _WARM_START.items():
        cmd = [sys.executable, "-c", code]
        subprocess.run(cmd, check=True)  # populates numba's cache on the first ever run
        times = []
        for _ in range(runs):
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True)
            times.append(time.perf_counter() - t0)
        out[name] = statistics.median(times)
    return out


# ---------------------------------------------------------------------------------- main
def _ms(s: float) -> str:
    return f"{s * 1e3:.1f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 runs and 5 real scans")
    parser.add_argument("--runs", type=int, default=None, help="timed runs per case (5)")
    parser.add_argument("--workloads", default="a,b,c", help="comma list of a, b, c")
    parser.add_argument("--scans", type=int, default=None, help="real scans for (c) (20)")
    parser.add_argument("--output", type=Path, default=None, help="also write the report here")
    args = parser.parse_args(argv)
    runs = args.runs or (3 if args.quick else 5)
    n_scans = args.scans or (5 if args.quick else 20)

    from rolling_bonxai.grid import warmup

    t0 = time.perf_counter()
    warmup()
    warmup_s = time.perf_counter() - t0
    import octomap  # noqa: F401  (fail early with a clear ImportError)

    builders: dict[str, Callable[[], Workload]] = {
        "a": lidar_workload,
        "b": depth_workload,
        "c": lambda: avia_workload(n_scans),
    }
    workloads: list[Workload] = []
    skipped: list[str] = []
    for key in args.workloads.split(","):
        if key == "c" and not AVIA_DIR.is_dir():
            skipped.append(f"(c) skipped: {AVIA_DIR} not found")
            continue
        workloads.append(builders[key]())

    info = machine_info()
    timing_rows, quality_rows, memory_rows = [], [], []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for wl in workloads:
            print(f"... {wl.name}: {wl.n_points} points", file=sys.stderr, flush=True)
            ours = bench_ours(wl, runs)
            octo = bench_octomap(wl, runs)
            j_cold = jaccard(ours["occ_cold"], octo["occ_cold"])
            j_warm = jaccard(ours["occ_warm"], octo["occ_warm"])
            labels = octomap_labels_at(octo["tree"], ours["free_cold"], wl.resolution)
            free_agree = float(np.mean(labels == 0)) if labels.size else float("nan")
            mem_ours = child_memory("ours", wl, tmp)
            mem_octo = child_memory("octomap", wl, tmp)
            timing_rows.append(
                f"| {wl.name} | {wl.n_points} | {wl.resolution:g} / {wl.max_range:g} "
                f"| {_ms(ours['cold_s'])} | {_ms(octo['cold_s'])} "
                f"| {octo['cold_s'] / ours['cold_s']:.2f} "
                f"| {_ms(ours['warm_s'])} | {_ms(octo['warm_s'])} "
                f"| {octo['warm_s'] / ours['warm_s']:.2f} "
                f"| {_ms(octo['disc_cold_s'])} / {_ms(octo['disc_warm_s'])} "
                f"| {_ms(octo['binding_s'])} |"
            )
            quality_rows.append(
                f"| {wl.name} | {j_cold[0]:.4f} ({j_cold[1]} / {j_cold[2]}) "
                f"| {j_warm[0]:.4f} ({j_warm[1]} / {j_warm[2]}) "
                f"| {free_agree:.4f} of {labels.size} |"
            )
            memory_rows.append(
                f"| {wl.name} | {ours['cells']} | {ours['alloc_voxels']} "
                f"| {ours['mem_bytes'] / MB:.1f} "
                f"| {ours['mem_bytes'] / max(ours['alloc_voxels'], 1):.2f} "
                f"| {ours['mem_bytes'] / max(ours['cells'], 1):.1f} "
                f"| {mem_ours['peak_growth'] / MB:.1f} ({mem_ours['rss_growth'] / MB:.1f}) "
                f"| {octo['leaves']} | {octo['mem_bytes'] / MB:.1f} "
                f"| {octo['mem_bytes'] / max(octo['leaves'], 1):.1f} "
                f"| {mem_octo['peak_growth'] / MB:.1f} ({mem_octo['rss_growth'] / MB:.1f}) |"
            )
        warm_start = warm_start_times(3 if args.quick else 5)

    lines = [
        f"Command: `{Path(sys.executable).name} benchmarks/bench_insert_scan.py "
        f"{' '.join(argv if argv is not None else sys.argv[1:])}`".replace("  ", " "),
        "",
        "Machine: " + "; ".join(f"{k} {v}" for k, v in info.items()),
        "",
        f"Runs per case: {runs} (medians). First `warmup()` in this process: "
        f"{warmup_s * 1e3:.0f} ms.",
        "",
        "### Insert time (ms, median)",
        "",
        "| workload | points | res / range (m) | ours cold | octomap cold | octo/ours "
        "| ours warm | octomap warm | octo/ours | octomap discretize cold / warm "
        "| octomap binding copy |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        *timing_rows,
        "",
        "### Occupied-voxel agreement with octomap (discretize off)",
        "",
        "| workload | Jaccard after cold (ours / octomap occupied count) | Jaccard after warm "
        "| our free voxels that octomap calls free |",
        "| --- | --- | --- | --- |",
        *quality_rows,
        "",
        "### Memory after one cold insert",
        "",
        "| workload | our cells | our allocated voxels | our MB | B / allocated voxel "
        "| B / cell | our peak (final) RSS growth MB | octomap leaves | octomap MB (memoryUsage) "
        "| B / leaf | octomap peak (final) RSS growth MB |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        *memory_rows,
        "",
        "### Warm start (fresh interpreter: import, build a 0.1 m map, insert 1000 points; "
        "numba cache warm)",
        "",
        "| what | wall time (ms, median) |",
        "| --- | ---: |",
        *(f"| {k} | {_ms(v)} |" for k, v in warm_start.items()),
        "",
        "Workloads:",
        *(f"- {wl.name}: {wl.notes}" for wl in workloads),
        *(f"- {s}" for s in skipped),
    ]
    report = "\n".join(lines)
    print(report)
    if args.output is not None:
        args.output.write_text(report + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
