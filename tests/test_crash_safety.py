"""SIGKILL at random moments while a rolling map saves chunks (SPEC A9, A10, D3).

A child process maps ring scans while driving back and forth, so chunks are evicted and
saved again and again, and flushes now and then. It wraps its store's ``write`` (reached
through the public ``RollingOccupancyMap.store``; the real write still runs) to append one
line per write to a log *before* the write starts (``begin``) and one after it returned
(``done``), each with the sha256 of the chunk bytes. The log is appended with single
``os.write`` calls on an ``O_APPEND`` descriptor, which SIGKILL cannot tear apart from the
write that follows.

After each kill the parent knows exactly which versions of a chunk file may legitimately be
on disk: the last version whose write finished (or the version found by the previous
check, or no file, if none finished), or a version whose write had begun after that (the
kill may have landed before or after its rename). Anything else (a torn file, an older
version, a lost file) fails the test. The folder must then also pass the store's integrity
check, decode, and load into a new map without a single corrupt chunk.

The trials share one folder: each child starts on what the previous kill left behind.
SIGTERM and Ctrl-C are covered by tests/test_cli.py.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.rolling_map import RollingOccupancyMap
from rolling_bonxai.storage.filesystem import FileChunkStore
from tests.conftest import rolling_params

REPO_ROOT = Path(__file__).resolve().parents[1]
TRIALS = 15
MAX_DELAY_S = 1.5  # random delay between the child's first flush and the kill
FIRST_LINE_TIMEOUT_S = 120.0
WAIT_TIMEOUT_S = 30.0

Key = tuple[int, int, int]
Cells = dict[tuple[int, int, int], int]

CHILD = r"""
import hashlib, json, os, sys
from pathlib import Path

import numpy as np

from rolling_bonxai import RollingOccupancyMap
from tests.conftest import ring_scan, rolling_params

root, log_path, seed = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
parent = os.getppid()
log_fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

def log(event, key, data):
    line = {"ev": event, "key": [int(k) for k in key], "sha": hashlib.sha256(data).hexdigest()}
    os.write(log_fd, (json.dumps(line) + "\n").encode())

rm = RollingOccupancyMap(rolling_params(root))
store = rm.store
real_write = store.write

def logged_write(key, data, now_ns):
    payload = bytes(data)
    log("begin", key, payload)
    stamp = real_write(key, payload, now_ns)
    log("done", key, payload)
    return stamp

store.write = logged_write
# A triangle wave over x in [-3.2, 3.2] m: chunks -2..2 (and their neighbours) come and go.
path = np.concatenate(
    [np.arange(0.0, 3.2, 0.4), np.arange(3.2, -3.2, -0.4), np.arange(-3.2, 0.0, 0.4)]
)
for i in range(100_000):
    if os.getppid() != parent:  # the test runner died: do not linger
        break
    origin = np.array([path[(i + seed) % len(path)], 0.05, 0.05])
    rm.insert_point_cloud(ring_scan(origin, 1.2, n=240, seed=seed * 100_000 + i), origin)
    if i % 5 == 4:
        ok = rm.flush(timeout_s=30)
        print(f"flushed {i} {ok}", flush=True)
rm.close()
"""


@dataclass
class TrialLog:
    """What one child's write log says about one key."""

    last_done: str | None
    begun_after: set[str] = field(default_factory=set)


@dataclass
class Totals:
    """Counts over all trials, for the summary line."""

    writes_done: int = 0
    killed_mid_write: int = 0
    flushes: int = 0


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _as_dict(voxels: np.ndarray, values: np.ndarray) -> Cells:
    return {(int(v[0]), int(v[1]), int(v[2])): int(x) for v, x in zip(voxels, values, strict=True)}


def _parse_log(path: Path, known: dict[Key, str | None], totals: Totals) -> dict[Key, TrialLog]:
    """Fold the child's write log into per-key allowed versions.

    A trailing line without its newline was cut by the kill before ``os.write`` finished,
    so the write it announces never started; it is ignored.
    """
    text = path.read_text() if path.exists() else ""
    lines = text.split("\n")[:-1]  # the last element is "" or an unterminated line
    logs: dict[Key, TrialLog] = {}
    for line in lines:
        event = json.loads(line)
        x, y, z = (int(c) for c in event["key"])
        key: Key = (x, y, z)
        entry = logs.setdefault(key, TrialLog(last_done=known.get(key)))
        if event["ev"] == "begin":
            entry.begun_after.add(event["sha"])
        else:
            entry.last_done = event["sha"]
            entry.begun_after.clear()
            totals.writes_done += 1
    totals.killed_mid_write += sum(1 for e in logs.values() if e.begun_after)
    return logs


def _on_disk(store: FileChunkStore, key: Key) -> str | None:
    path = store.chunk_path(key)
    return _sha(path.read_bytes()) if path.is_file() else None


def _check_versions(root: Path, logs: dict[Key, TrialLog], known: dict[Key, str | None]) -> None:
    """Every chunk file is exactly a version that may be there after the kill."""
    paths = FileChunkStore(root)  # only for the path scheme; removes left-over temp files
    for key in sorted(set(logs) | set(known)):
        actual = _on_disk(paths, key)
        entry = logs.get(key)
        allowed = {entry.last_done, *entry.begun_after} if entry is not None else {known.get(key)}
        assert actual in allowed, (
            f"chunk {key}: on disk {actual}, allowed {sorted(map(str, allowed))}"
        )
    leftovers = [p for p in root.rglob("*.rbtmp")]
    assert not leftovers, f"temporary files survived the store's scan: {leftovers}"


def _check_folder_loads(root: Path) -> dict[Key, str | None]:
    """Integrity check, decode, and a full load in a new map; returns the versions found."""
    store = FileChunkStore(root, read_only=True)
    keys = sorted(store.keys())
    assert keys, "nothing was ever saved"
    files: dict[Key, tuple[str, Cells]] = {}
    for key in keys:
        data = store.read(key, time.time_ns())  # raises on a size/crc32 mismatch
        decoded = decode_cells(data, source=str(store.chunk_path(key)))
        files[key] = (_sha(data), _as_dict(decoded.voxels, decoded.logodds))
    radius = max(max(abs(c) for c in key) for key in keys)
    with RollingOccupancyMap(rolling_params(root, radius=radius)) as rm:
        rm.insert_point_cloud(np.zeros((0, 3)), (0.05, 0.05, 0.05))
        assert rm.wait_for_loads(timeout_s=WAIT_TIMEOUT_S)
        stats = rm.stats()
        assert stats.corrupt_chunks == 0
        assert stats.chunks_loaded == len(keys)
        for key in keys:
            assert _as_dict(*rm.chunk_cells(key)) == files[key][1], key
        assert rm.dirty_chunks() == []
    return {key: sha for key, (sha, _) in files.items()}


def _first_line(proc: subprocess.Popen[str], timeout_s: float) -> str:
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        while time.monotonic() < deadline:
            if sel.select(timeout=0.5):
                return proc.stdout.readline()
            if proc.poll() is not None:
                break
    return ""


def _stderr_tail(path: Path) -> str:
    return path.read_text(errors="replace")[-4000:] if path.exists() else ""


def _kill_trials(tmp_path: Path) -> Iterator[tuple[Path, int]]:
    """Run the trials; yields (write log path, flushes the child reported) after each kill."""
    rng = random.Random(20240607)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")]).rstrip(
        os.pathsep
    )
    root = tmp_path / "store"
    for trial in range(TRIALS):
        log_path = tmp_path / f"writes{trial}.jsonl"
        err_path = tmp_path / f"stderr{trial}.txt"
        with err_path.open("w") as err:
            proc = subprocess.Popen(
                [sys.executable, "-c", CHILD, str(root), str(log_path), str(trial)],
                stdout=subprocess.PIPE,
                stderr=err,
                text=True,
                env=env,
                cwd=tmp_path,
            )
            try:
                line = _first_line(proc, FIRST_LINE_TIMEOUT_S)
                assert line.startswith("flushed") and line.split()[-1] == "True", (
                    f"trial {trial}: no flush line (got {line!r}): {_stderr_tail(err_path)}"
                )
                time.sleep(rng.uniform(0.0, MAX_DELAY_S))
                assert proc.poll() is None, f"trial {trial}: child ended: {_stderr_tail(err_path)}"
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=WAIT_TIMEOUT_S)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(timeout=WAIT_TIMEOUT_S)
                assert proc.stdout is not None
                rest = proc.stdout.read()
                proc.stdout.close()
        assert proc.returncode == -signal.SIGKILL
        assert "Traceback" not in _stderr_tail(err_path), _stderr_tail(err_path)
        flushed = [line, *rest.splitlines()]
        assert all(f.split()[-1] == "True" for f in flushed if f.endswith(("True", "False")))
        yield log_path, len(flushed)


def test_sigkill_during_saves_leaves_only_whole_known_versions(tmp_path: Path) -> None:
    root = tmp_path / "store"
    known: dict[Key, str | None] = {}
    totals = Totals()
    for log_path, flushes in _kill_trials(tmp_path):
        totals.flushes += flushes
        logs = _parse_log(log_path, known, totals)
        _check_versions(root, logs, known)
        known = dict(_check_folder_loads(root))
    assert totals.writes_done > TRIALS  # every trial saved chunks before it was killed
    print(
        f"{TRIALS} kills after {totals.flushes} flushes: {totals.writes_done} chunk writes "
        "finished, "
        f"{totals.killed_mid_write} cut by the kill"
    )
