"""Interrupt figures: kill -9 at random instants, and Ctrl-C twice on a demo run.

Usage (from the repository root, with ``PYTHONPATH=src:.``):
    .venv/bin/python benchmarks/bench_interrupts.py kill9 --trials 100
    .venv/bin/python benchmarks/bench_interrupts.py double-sigint --trials 50
    .venv/bin/python benchmarks/bench_interrupts.py double-sigint-replay /tmp/hku_bag --trials 50

``kill9`` runs the crash test of ``tests/test_crash_safety.py`` with ``--trials`` kills
(SIGKILL at a random instant while chunks are saved; every chunk file afterwards must be
its last fully written version or the one being written, and the folder must load into a
new map with no corrupt chunk). It stops at the first torn, lost or older chunk and says
so; "0 / 0 / 0" means every trial passed every check.

``double-sigint`` starts ``rolling-bonxai demo`` (a small lidar), sends SIGINT at a random
instant once chunks are being saved, and a second SIGINT 0 to 0.5 s later. It counts hangs
(no exit within ``--hang-s``), exit codes other than 130, stores with corrupt chunks, and
stores that differ from a clean ``demo --scans N`` run of the N scans the interrupted run
says it mapped (cells compared chunk by chunk). The demo's load merges have a time budget,
so two clean runs can differ where a chunk's load finished later in one of them;
``--baseline`` clean-vs-clean pairs measure that noise.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import machine_info

from rolling_bonxai.folder_tools import inspect_chunks
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.storage.filesystem import FileChunkStore

DEMO = [sys.executable, "-m", "rolling_bonxai", "demo", "-q"]
SMALL_LIDAR = ["--rows", "8", "--cols", "256", "--resolution", "0.2", "--max-range", "20"]
Cells = dict[tuple[int, int, int], dict[tuple[int, int, int], int]]


def kill9(trials: int) -> None:
    import tests.test_crash_safety as crash

    crash.TRIALS = trials
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-kill9-") as tmp:
        try:
            crash.test_sigkill_during_saves_leaves_only_whole_known_versions(Path(tmp))
        except AssertionError as err:
            print(f"FAILED after some of {trials} kills: {err}")
            raise SystemExit(1) from err
    print(f"{trials} kills in {time.perf_counter() - started:.0f} s")
    print("torn files / lost chunks / older versions: 0 / 0 / 0 (every check passed)")


def _demo(out: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*DEMO, "--out", str(out), *SMALL_LIDAR, "--no-revisit-check", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "200", "NO_COLOR": "1"},
    )


def _cells(root: Path) -> Cells:
    out: Cells = {}
    if not root.is_dir():
        return out
    with FileChunkStore(root, read_only=True) as store:
        for key in sorted(store.keys()):
            d = decode_cells(store.read(key, 0))
            out[key] = {
                (int(v[0]), int(v[1]), int(v[2])): int(x)
                for v, x in zip(d.voxels, d.logodds, strict=True)
            }
    return out


def _differing_chunks(a: Cells, b: Cells) -> int:
    return sum(1 for key in set(a) | set(b) if a.get(key, {}) != b.get(key, {}))


def _clean(out: Path, scans: int, hang_s: float) -> Cells:
    proc = _demo(out, "--scans", str(scans))
    proc.communicate(timeout=hang_s)
    if proc.returncode != 0:
        raise RuntimeError(f"clean run of {scans} scans exited {proc.returncode}")
    return _cells(out / "chunks")


def double_sigint(trials: int, hang_s: float, baseline: int, seed: int, touched_max: int) -> None:
    rng = random.Random(seed)
    hangs = bad_exit = corrupt = differ = 0
    differing_chunks: list[int] = []
    scans_mapped: list[int] = []
    noise: list[int] = []
    with tempfile.TemporaryDirectory(prefix="bench-sigint-") as tmp:
        for trial in range(trials):
            out = Path(tmp) / f"run{trial}"
            proc = _demo(out)
            touched = out / "touched_chunks.txt"
            wanted = rng.randint(20, touched_max)  # chunks touched before the first Ctrl-C
            deadline = time.monotonic() + hang_s
            while time.monotonic() < deadline and proc.poll() is None:
                if touched.is_file() and len(touched.read_text().splitlines()) >= wanted:
                    break
                time.sleep(0.01)
            proc.send_signal(signal.SIGINT)
            time.sleep(rng.uniform(0.0, 0.5))
            proc.send_signal(signal.SIGINT)
            try:
                proc.communicate(timeout=hang_s)
            except subprocess.TimeoutExpired:
                hangs += 1
                proc.kill()
                proc.communicate()
                continue
            if proc.returncode != 130:
                bad_exit += 1
            summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
            report = inspect_chunks(out / "chunks")
            corrupt += bool(report.corrupt) or any(c.integrity != "ok" for c in report.chunks)
            n = int(summary["scans"])
            scans_mapped.append(n)
            got = _cells(out / "chunks")
            want = _clean(Path(tmp) / f"clean{trial}", n, hang_s)
            d = _differing_chunks(got, want)
            differ += d > 0
            differing_chunks.append(d)
            if trial < baseline:
                again = _clean(Path(tmp) / f"again{trial}", n, hang_s)
                noise.append(_differing_chunks(want, again))
            print(
                f"trial {trial}: exit {proc.returncode}, {n} scans, {d} chunks differ", flush=True
            )
    print(f"machine: {json.dumps(machine_info())}")
    print(f"{trials} double-Ctrl-C trials on demo ({' '.join(SMALL_LIDAR)})")
    print(
        f"hangs: {hangs}; exit codes other than 130: {bad_exit}; "
        f"stores with corrupt chunks: {corrupt}"
    )
    print(
        f"stores differing from a clean run of the same scans: {differ} "
        f"(chunks differing per trial: {differing_chunks}); scans mapped: {scans_mapped}"
    )
    if noise:
        print(f"clean vs clean (same scans), chunks differing: {noise}")


REPLAY_SETTINGS = [
    "--set", "occupancy.resolution=0.2", "--set", "rolling.coordinate_system.chunk_size=4.0",
    "--set", "rolling.loading_policy.neighborhood.radius=1", "--set", "sensor_model.max_range=15",
]  # fmt: skip


def _replay(bag: Path, out: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rolling_bonxai",
            "replay",
            str(bag),
            "--out",
            str(out),
            "-q",
            *REPLAY_SETTINGS,
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "200", "NO_COLOR": "1"},
    )


def double_sigint_replay(bag: Path, trials: int, hang_s: float, seed: int) -> None:
    """Ctrl-C twice during ``replay`` of a bag; compare with a clean replay of the same clouds.

    Replay is deterministic, so a clean run of the first N clouds must give the same store as
    an interrupted run that says it mapped N clouds.
    """
    rng = random.Random(seed)
    hangs = bad_exit = corrupt = differ = 0
    mapped: list[int] = []
    with tempfile.TemporaryDirectory(prefix="bench-sigint-replay-") as tmp:
        for trial in range(trials):
            out = Path(tmp) / f"run{trial}"
            proc = _replay(bag, out)
            time.sleep(rng.uniform(1.0, 6.0))
            proc.send_signal(signal.SIGINT)
            time.sleep(rng.uniform(0.0, 0.5))
            proc.send_signal(signal.SIGINT)
            try:
                stdout, _ = proc.communicate(timeout=hang_s)
            except subprocess.TimeoutExpired:
                hangs += 1
                proc.kill()
                proc.communicate()
                continue
            if proc.returncode not in (0, 130):
                bad_exit += 1
            if proc.returncode == 0:  # finished before the first Ctrl-C landed
                n = -1
            else:
                n = int(stdout.rsplit("resume with --start ", 1)[1].split()[0])
            report_corrupt = any(c.integrity != "ok" for c in inspect_chunks(out).chunks)
            corrupt += report_corrupt
            got = _cells(out)
            if n >= 0:
                clean = Path(tmp) / f"clean{trial}"
                if n > 0:
                    _replay(bag, clean, "--scans", str(n)).communicate(timeout=hang_s)
                d = _differing_chunks(got, _cells(clean))
                differ += d > 0
                mapped.append(n)
                print(f"trial {trial}: exit {proc.returncode}, {n} clouds, {d} chunks differ",
                      flush=True)  # fmt: skip
    print(f"machine: {json.dumps(machine_info())}")
    print(f"{trials} double-Ctrl-C trials on replay of {bag} ({' '.join(REPLAY_SETTINGS)})")
    print(
        f"hangs: {hangs}; exit codes other than 130 (or 0 when done first): {bad_exit}; "
        f"stores with corrupt chunks: {corrupt}"
    )
    print(f"stores differing from a clean replay of the same clouds: {differ}; mapped: {mapped}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    k = sub.add_parser("kill9")
    k.add_argument("--trials", type=int, default=100)
    s = sub.add_parser("double-sigint")
    s.add_argument("--trials", type=int, default=50)
    s.add_argument("--hang-s", type=float, default=180.0)
    s.add_argument("--baseline", type=int, default=3, help="clean-vs-clean pairs")
    s.add_argument("--seed", type=int, default=7)
    s.add_argument(
        "--touched-max", type=int, default=200, help="first Ctrl-C after 20..N touched chunks"
    )
    r = sub.add_parser("double-sigint-replay")
    r.add_argument("bag", type=Path, help="e.g. the bag of benchmarks/make_hku_bag.py")
    r.add_argument("--trials", type=int, default=50)
    r.add_argument("--hang-s", type=float, default=180.0)
    r.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    if args.command == "kill9":
        kill9(args.trials)
    elif args.command == "double-sigint-replay":
        double_sigint_replay(args.bag, args.trials, args.hang_s, args.seed)
    else:
        double_sigint(args.trials, args.hang_s, args.baseline, args.seed, args.touched_max)


if __name__ == "__main__":
    main()
