"""The numba cache when the package directory is read-only, and ``warmup()``.

A read-only bind mount of a copy of the package stands for a system or container install
(as root, ``chmod`` would not stop writes). Each run is a fresh interpreter with
``NUMBA_CACHE_DIR`` unset and ``XDG_CACHE_HOME`` pointing into ``tmp_path``, so the first run
compiles every kernel cold (about 15 s on 2 cores) and the second must find them all cached.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import rolling_bonxai

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIR = Path(rolling_bonxai.__file__).resolve().parent
RUN_TIMEOUT_S = 240.0

# Runs in a fresh interpreter: cold imports, warmup, then the rolling map's whole cycle
# (map, evict and save, reload from disk) so every kernel a node uses gets compiled.
CHILD = r"""
import hashlib, json, os, sys
from pathlib import Path

import numpy as np

import rolling_bonxai
from tests.conftest import ring_scan, rolling_params

def cache_index():
    cache = os.environ.get("NUMBA_CACHE_DIR")
    if not cache:
        return {}
    return {
        str(p.relative_to(cache)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(Path(cache).rglob("*.nbi"))
    }

store = Path(sys.argv[1])
rolling_bonxai.warmup()
after_warmup = cache_index()
origin = np.array([0.05, 0.05, 0.05])
pose = np.eye(4)
pose[:3, 3] = origin
pose.flags.writeable = False
with rolling_bonxai.RollingOccupancyMap(rolling_params(store)) as rm:
    # The sensor position as a node passes it: a column of a read-only 4x4 pose, strided.
    rm.insert_point_cloud(ring_scan(origin, 1.2), pose[:3, 3])
    # Thousands of rays into new space (two marking threads, blocks made by the block
    # walk) and enough blocks to grow the hash table.
    rm.insert_point_cloud(ring_scan(origin, 2.4, n=20_000, z_spread=1.5), origin)
    wall = (rm.occupied_voxels() + 0.5) * rm.resolution
    occupied_before = bool(rm.is_occupied(wall).all()) and wall.shape[0] > 0
    for x in np.arange(0.0, 8.01, 0.8):
        rm.insert_point_cloud(np.zeros((0, 3)), (float(x), 0.05, 0.05))
    saved = rm.flush(timeout_s=60)
    rm.release_memory()  # moves blocks into the rows the evictions freed
    for x in np.arange(8.0, -0.01, -0.8):
        rm.insert_point_cloud(np.zeros((0, 3)), (float(x), 0.05, 0.05))
    loaded = rm.wait_for_loads(timeout_s=60)
    occupied_after = bool(rm.is_occupied(wall).all())
    chunks_loaded = rm.stats().chunks_loaded
print(json.dumps({
    "module": rolling_bonxai.__file__,
    "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR"),
    "after_warmup": after_warmup,
    "after_rolling": cache_index(),
    "occupied_before": occupied_before,
    "occupied_after": occupied_after,
    "saved": saved,
    "loaded": loaded,
    "chunks_loaded": chunks_loaded,
}))
"""


def _run(cmd: list[str], timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)


@dataclass(frozen=True)
class CacheRuns:
    """Two runs of ``CHILD`` against one read-only package copy and one cache home."""

    package_root: Path
    cache_home: Path
    first: dict[str, Any]
    second: dict[str, Any]


def _read_only_copy(base: Path) -> Iterator[Path]:
    """A copy of the package under ``base`` behind a read-only bind mount; unmounts after."""
    package_root = base / "site"
    shutil.copytree(
        PACKAGE_DIR, package_root / "rolling_bonxai", ignore=shutil.ignore_patterns("__pycache__")
    )
    bind = _run(["mount", "--bind", str(package_root), str(package_root)])
    if bind.returncode != 0:
        if "permission denied" in bind.stderr.lower() or "not permitted" in bind.stderr.lower():
            pytest.skip(f"a read-only bind mount needs CAP_SYS_ADMIN: {bind.stderr.strip()}")
        pytest.fail(f"mount --bind failed: {bind.stderr.strip()}")
    try:
        remount = _run(["mount", "-o", "remount,bind,ro", str(package_root)])
        assert remount.returncode == 0, remount.stderr
        yield package_root
    finally:
        if _run(["umount", str(package_root)]).returncode != 0:
            _run(["umount", "-l", str(package_root)])


def _child(package_root: Path, cache_home: Path, store: Path) -> dict[str, Any]:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = os.pathsep.join([str(package_root), str(REPO_ROOT)])
    env["XDG_CACHE_HOME"] = str(cache_home)
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(store)],
        capture_output=True,
        text=True,
        env=env,
        cwd=store.parent,
        timeout=RUN_TIMEOUT_S,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    report: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return report


@pytest.fixture(scope="module")
def cache_runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[CacheRuns]:
    base = tmp_path_factory.mktemp("numba_cache")
    cache_home = base / "xdg-cache"
    for package_root in _read_only_copy(base):
        first = _child(package_root, cache_home, base / "store1")
        second = _child(package_root, cache_home, base / "store2")
        yield CacheRuns(package_root, cache_home, first, second)


def test_read_only_package_compiles_into_a_writable_cache(cache_runs: CacheRuns) -> None:
    first = cache_runs.first
    # The copy was imported, and the copy really is read-only.
    assert Path(first["module"]).is_relative_to(cache_runs.package_root)
    with pytest.raises(OSError, match="Read-only"):
        (cache_runs.package_root / "rolling_bonxai" / "probe").write_bytes(b"")
    assert not list(cache_runs.package_root.rglob("*.nbi"))
    # configure_numba_cache chose the per-user cache under XDG_CACHE_HOME.
    cache_dir = Path(first["numba_cache_dir"])
    assert cache_dir == cache_runs.cache_home / "rolling_bonxai" / "numba"
    assert os.access(cache_dir, os.W_OK)
    assert first["after_warmup"], "warmup() left no cache index files"
    assert len(first["after_rolling"]) >= len(first["after_warmup"])
    assert all((cache_dir / name).is_file() for name in first["after_rolling"])
    # And the library worked: mapped, saved, reloaded from disk.
    assert first["occupied_before"] and first["occupied_after"]
    assert first["saved"] and first["loaded"] and first["chunks_loaded"] > 0


def test_second_run_compiles_nothing_new(cache_runs: CacheRuns) -> None:
    first, second = cache_runs.first, cache_runs.second
    assert second["numba_cache_dir"] == first["numba_cache_dir"]
    # Index files are rewritten whenever a new specialization is compiled and saved, so
    # equal names and equal bytes mean every kernel came from the cache.
    assert second["after_warmup"] == first["after_rolling"]
    assert second["after_rolling"] == first["after_rolling"]
    assert second["occupied_before"] and second["occupied_after"]


def test_warmup_compiles_every_kernel_the_rolling_map_uses(cache_runs: CacheRuns) -> None:
    """No kernel, and no new specialization of one (its index file would be rewritten),
    was compiled after ``warmup()``: a compile in the middle of mapping stalls a scan for
    seconds on a fresh install."""
    first = cache_runs.first
    missing = sorted(set(first["after_rolling"]) - set(first["after_warmup"]))
    assert missing == []
    respecialized = sorted(
        name
        for name, digest in first["after_rolling"].items()
        if first["after_warmup"][name] != digest
    )
    assert respecialized == []


def test_warmup_runs_in_process() -> None:
    rolling_bonxai.warmup()
    rolling_bonxai.warmup()  # idempotent
    m = rolling_bonxai.OccupancyMap(0.1)
    m.insert_point_cloud(np.array([[1.05, 0.05, 0.05]]), (0.05, 0.05, 0.05), 30.0)
    assert m.is_occupied(np.array([[1.05, 0.05, 0.05]])).tolist() == [True]
