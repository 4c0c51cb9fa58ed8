"""The PostgreSQL chunk store: throughput, two robots against one, mapping latency.

Starts its own throwaway server (tests/storage/pg_server.py: initdb + pg_ctl on 127.0.0.1,
as the ``postgres`` user when run as root) and stops it at the end.

    PYTHONPATH=src:. .venv/bin/python benchmarks/bench_pg.py            # everything
    PYTHONPATH=src:. .venv/bin/python benchmarks/bench_pg.py --quick    # fewer chunks/scans
    PYTHONPATH=src:. .venv/bin/python benchmarks/bench_pg.py --only-split-loop  # part 2 only
    PYTHONPATH=src:. .venv/bin/python benchmarks/bench_pg.py --only-split-loop --wide-clamps

1. Chunk saves and loads per second from 1 and from 4 processes (each its own store and
   keys; a chunk of 2,000 cells, about the size of a 4 m chunk at 0.2 m of the real loop).
2. The real loop (``hku_avia_loop``, 314 scans, 0.2 m, 4 m chunks) split in two halves mapped
   at once by two robot processes into one database map, against one robot mapping every
   scan: Jaccard of occupied voxels, and the cells whose values differ, sorted by cause.
   Also one robot mapping the second half first and then the first half (no second robot,
   no merge) against one robot mapping every scan in order: what the order of observation
   alone does to one robot's map.
   ``--wide-clamps`` moves the sensor model's clamps far out (17 hits or 35 misses in a row
   reach them instead of 5), which shows how much of each difference the clamps make.
3. Mapping latency (insert time per scan) of one robot with the database store against the
   folder store.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from _common import machine_info

from rolling_bonxai.config import RollingParams, dump_params
from rolling_bonxai.grid.bonxai_format import decode_cells, encode_cells
from rolling_bonxai.pipeline.run import ScanReport
from rolling_bonxai.replay import ReplayConfig, run_replay
from rolling_bonxai.rolling_map import occupancy_options
from rolling_bonxai.storage.postgres import PostgresChunkStore
from tests.storage.pg_server import launch, shutdown

LOOP = Path(os.environ.get("ROLLING_BONXAI_SHARED", "/work/shared")) / "data" / "hku_avia_loop"
RES, CHUNK = 0.2, 4.0
Cells = dict[tuple[int, int, int], int]


def _chunk_bytes(key: tuple[int, int, int], n: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    lo = np.array(key) * 20
    vox = np.unique(lo + rng.integers(0, 20, size=(n, 3)), axis=0).astype(np.int32)
    vals = np.asarray(rng.integers(-2_000_000, 3_000_000, size=vox.shape[0]), dtype=np.int32)
    return encode_cells(vox, vals, RES)


def _io_worker(url: str, worker: int, count: int, start: Any, out: Any) -> None:
    keys = [(worker * 1000 + i, 0, 0) for i in range(count)]
    payloads = [_chunk_bytes(k, 2000, i) for i, k in enumerate(keys)]
    store = PostgresChunkStore(url, resolution=RES, chunk_size=CHUNK, poll_interval_s=0)
    try:
        start.wait()
        t0 = time.perf_counter()
        for k, data in zip(keys, payloads, strict=True):
            store.write(k, data, time.time_ns())
        t1 = time.perf_counter()
        for k in keys:
            store.read(k, time.time_ns())
        t2 = time.perf_counter()
        out.put((t1 - t0, t2 - t1, sum(map(len, payloads))))
    finally:
        store.close()


def throughput(base_url: str, processes: int, count: int) -> dict[str, float]:
    """Aggregate saves/s and loads/s of ``processes`` stores writing then reading at once."""
    ctx = mp.get_context("spawn")
    start = ctx.Barrier(processes)
    out = ctx.Queue()
    url = f"{base_url}?map=bench_io_{processes}_{os.getpid()}"
    PostgresChunkStore(url, resolution=RES, chunk_size=CHUNK, poll_interval_s=0).close()
    procs = [
        ctx.Process(target=_io_worker, args=(url, w, count, start, out)) for w in range(processes)
    ]
    for p in procs:
        p.start()
    results = [out.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    save_s = max(r[0] for r in results)
    load_s = max(r[1] for r in results)
    total = processes * count
    return {
        "processes": processes,
        "chunks": total,
        "chunk_kb": results[0][2] / count / 1024,
        "saves_per_s": total / save_s,
        "loads_per_s": total / load_s,
    }


WIDE_CLAMPS = {"sensor_model.min": 1e-6, "sensor_model.max": 1.0 - 1e-6}
"""``--wide-clamps``: log-odds -13.8 / +13.8 instead of -1.99 / +3.48 (0.12 / 0.97): a cell
needs 17 hits or 35 misses in a row to reach one, instead of 5 of either."""


def _loop_params(max_range_m: float, wide_clamps: bool) -> RollingParams:
    return RollingParams().with_overrides(
        **{
            "occupancy.resolution": RES,
            "rolling.coordinate_system.chunk_size": CHUNK,
            "sensor_model.max_range": max_range_m,
            **(WIDE_CLAMPS if wide_clamps else {}),
        }
    )


def _params_file(folder: Path, params: RollingParams) -> Path:
    path = folder / "params.yaml"
    path.write_text(dump_params(params), encoding="utf-8")
    return path


def _robot(params: Path, url: str, start: int, scans: int) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            *(sys.executable, "-m", "rolling_bonxai", "-v", "replay", str(LOOP), "--quiet"),
            *("--params", str(params), "--store", url, "--start", str(start)),
            *("--scans", str(scans)),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _db_cells(url: str) -> Cells:
    out: Cells = {}
    with PostgresChunkStore(url, read_only=True, poll_interval_s=0) as store:
        for key in sorted(store.keys()):
            d = decode_cells(store.read(key, 0))
            for (a, b, c), v in zip(d.voxels, d.logodds, strict=True):
                out[(int(a), int(b), int(c))] = int(v)
    return out


def _finish(proc: subprocess.Popen[str]) -> int:
    out, err = proc.communicate(timeout=1800)
    if proc.returncode != 0:
        raise RuntimeError(out + err)
    return err.count("merged our evidence into it")


def _compare(a: Cells, b: Cells, clamp: tuple[int, int]) -> dict[str, Any]:
    occ_a = {k for k, v in a.items() if v > 0}
    occ_b = {k for k, v in b.items() if v > 0}
    common = set(a) & set(b)
    differ = [k for k in common if a[k] != b[k]]
    at_clamp = [k for k in differ if a[k] in clamp or b[k] in clamp]
    flips = [k for k in differ if (a[k] > 0) != (b[k] > 0)]
    return {
        "cells": [len(a), len(b)],
        "cells_only_in_first": len(set(a) - set(b)),
        "cells_only_in_second": len(set(b) - set(a)),
        "occupied": [len(occ_a), len(occ_b)],
        "jaccard_occupied": len(occ_a & occ_b) / max(1, len(occ_a | occ_b)),
        "cells_differing": len(differ),
        "differing_with_a_clamped_value": len(at_clamp),
        "differing_occupancy_flips": len(flips),
        "median_abs_difference": float(np.median([abs(a[k] - b[k]) for k in differ]))
        if differ
        else 0.0,
    }


def _seen_by_both_halves(
    a: Cells, b: Cells, half: int, scans: int, max_range_m: float
) -> dict[str, int]:
    """How many cells (all common ones, and those whose values differ) lie within range of a
    sensor position of each half of the loop (the pose file's positions; sensor at the body
    origin, as the replay runs here)."""
    rows = np.loadtxt(LOOP / "optimized_poses.txt", ndmin=2)[:scans]
    positions = rows[:, [3, 7, 11]]
    halves = (positions[:half], positions[half:])

    def both(keys: list[tuple[int, int, int]]) -> int:
        if not keys:
            return 0
        centres = (np.asarray(keys, dtype=np.float64) + 0.5) * RES
        near = np.ones(len(keys), dtype=bool)
        for pos in halves:
            hit = np.zeros(len(keys), dtype=bool)
            for lo in range(0, len(keys), 20_000):  # bounded memory
                d = np.linalg.norm(centres[lo : lo + 20_000, None, :] - pos[None], axis=2)
                hit[lo : lo + 20_000] = (d <= max_range_m).any(axis=1)
            near &= hit
        return int(near.sum())

    common = sorted(set(a) & set(b))
    differ = [k for k in common if a[k] != b[k]]
    return {
        "cells": len(common),
        "cells_within_range_of_both_halves": both(common),
        "cells_differing": len(differ),
        "differing_within_range_of_both_halves": both(differ),
    }


def split_loop(
    base_url: str, folder: Path, scans: int, max_range_m: float, wide_clamps: bool = False
) -> dict[str, Any]:
    """Two robots (halves of the loop) at once, the same two one after the other, one robot.

    "at once" vs "one robot" is the target; "one after the other" vs "one robot" shows what
    the split alone costs (the second robot starts with its own window), and "at once" vs
    "one after the other" what mapping at the same time costs (the clamping order).
    "halves swapped" is one robot mapping the second half first and then the first half
    into one map (two replay processes, one after the other: no concurrency, no merge);
    against "one robot" it shows what the order of observation alone changes.
    ``wide_clamps``: the sensor model's clamps moved far out (:data:`WIDE_CLAMPS`).
    """
    loop_params = _loop_params(max_range_m, wide_clamps)
    params = _params_file(folder, loop_params)
    half = scans // 2
    tag = f"{os.getpid()}_{int(max_range_m)}"
    duo, seq, swap, solo = (
        f"{base_url}?map=loop_{n}_{tag}" for n in ("duo", "seq", "swap", "solo")
    )
    t0 = time.perf_counter()
    robots = [_robot(params, duo, 0, half), _robot(params, duo, half, scans - half)]
    merges = sum(_finish(proc) for proc in robots)
    duo_s = time.perf_counter() - t0
    seq_merges = _finish(_robot(params, seq, 0, half))
    seq_merges += _finish(_robot(params, seq, half, scans - half))
    swap_merges = _finish(_robot(params, swap, half, scans - half))
    swap_merges += _finish(_robot(params, swap, 0, half))
    t0 = time.perf_counter()
    _finish(_robot(params, solo, 0, scans))
    solo_s = time.perf_counter() - t0
    a, s, w, b = _db_cells(duo), _db_cells(seq), _db_cells(swap), _db_cells(solo)
    opts = occupancy_options(loop_params)
    clamp = (opts.clamp_min_logodds, opts.clamp_max_logodds)
    return {
        "scans": scans,
        "max_range_m": max_range_m,
        "wide_clamps": wide_clamps,
        "robots_at_once_wall_s": duo_s,
        "one_robot_wall_s": solo_s,
        "merged_saves": merges,
        "one_after_the_other_merged_saves": seq_merges,
        "halves_swapped_merged_saves": swap_merges,
        "at_once_vs_one_robot": _compare(a, b, clamp),
        "one_after_the_other_vs_one_robot": _compare(s, b, clamp),
        "at_once_vs_one_after_the_other": _compare(a, s, clamp),
        "one_robot_halves_swapped_vs_one_robot": _compare(w, b, clamp),
        "at_once_vs_one_robot_halves_swapped": _compare(a, w, clamp),
        "halves_swapped_vs_one_robot_where": _seen_by_both_halves(w, b, half, scans, max_range_m),
    }


def latency(base_url: str, folder: Path, scans: int) -> dict[str, Any]:
    """Insert time per scan of one robot: database store vs folder store (in this process)."""
    out: dict[str, Any] = {}
    for name, overrides in (
        ("folder", {"rolling.storage.full_save_folder_path": str(folder / "lat_folder")}),
        ("database", {"rolling.storage.url": f"{base_url}?map=lat_{os.getpid()}"}),
    ):
        params = RollingParams().with_overrides(
            **{
                "occupancy.resolution": RES,
                "rolling.coordinate_system.chunk_size": CHUNK,
                "rolling.asyncio.enable_io": True,
                **overrides,
            }
        )
        times: list[float] = []

        def record(report: ScanReport, into: list[float] = times) -> None:
            into.append(report.insert_ms)

        result = run_replay(
            ReplayConfig(paths=[LOOP], params=params, max_scans=scans), on_scan=record
        )
        s = result.summary
        out[name] = {
            "mean_insert_ms": s.mean_insert_ms,
            "median_insert_ms": float(np.median(times)),
            "p99_insert_ms": float(np.percentile(times, 99)),
            "worst_insert_ms": s.worst_insert_ms,
            "chunks_saved": s.chunks_saved,
            "chunks_loaded": s.chunks_loaded,
        }
    return out


def main() -> int:
    """Run the three parts and print one JSON document."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--output", type=Path, default=None)
    only = parser.add_mutually_exclusive_group()
    only.add_argument("--only-latency", action="store_true", help="skip parts 1 and 2")
    only.add_argument("--only-split-loop", action="store_true", help="skip parts 1 and 3")
    parser.add_argument(
        "--wide-clamps",
        action="store_true",
        help="split loop with sensor_model.min/max = 1e-6 / 1 - 1e-6 (far fewer cells clamp)",
    )
    args = parser.parse_args()
    count = 100 if args.quick else 400
    scans = 120 if args.quick else 314
    server, top = launch()
    doc: dict[str, Any] = {"machine": machine_info()}
    try:
        if not (args.only_latency or args.only_split_loop):
            doc["throughput"] = [throughput(server.base_url, n, count) for n in (1, 4)]
        if (LOOP / "Scans").is_dir():
            with tempfile.TemporaryDirectory() as tmp:
                if not args.only_latency:
                    doc["split_loop"] = [
                        split_loop(server.base_url, Path(tmp), scans, r, args.wide_clamps)
                        for r in (30.0, 8.0)
                    ]
                if not args.only_split_loop:
                    doc["latency"] = latency(server.base_url, Path(tmp), scans)
        else:
            doc["split_loop"] = f"skipped: {LOOP} is absent"
    finally:
        shutdown(server, top)
    text = json.dumps(doc, indent=2)
    print(text)
    if args.output is not None:
        args.output.write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
