"""Two robot processes mapping overlapping parts of the real HKU loop into one database map."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rolling_bonxai.config import RollingParams, dump_params
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.storage.postgres import PostgresChunkStore
from tests.conftest import SHARED
from tests.storage.pg_server import PgServer

HKU_LOOP = SHARED / "data" / "hku_avia_loop"
needs_hku = pytest.mark.skipif(not (HKU_LOOP / "Scans").is_dir(), reason="internal dataset absent")


def _params(tmp_path: Path) -> Path:
    params = RollingParams().with_overrides(
        **{"occupancy.resolution": 0.2, "rolling.coordinate_system.chunk_size": 4.0}
    )
    path = tmp_path / "params.yaml"
    path.write_text(dump_params(params), encoding="utf-8")
    return path


def _replay(params: Path, url: str, start: int, scans: int) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            *(sys.executable, "-m", "rolling_bonxai", "-v", "replay", str(HKU_LOOP), "--quiet"),
            *("--params", str(params), "--store", url),
            *("--start", str(start), "--scans", str(scans)),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "200"},
    )


def _finish(proc: subprocess.Popen[str]) -> int:
    """Wait for a robot; returns how many of its saves merged into another robot's version."""
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, out + err
    return err.count("merged our evidence into it")


def db_cells(url: str) -> dict[tuple[int, int, int], int]:
    """Every cell of a database map."""
    out: dict[tuple[int, int, int], int] = {}
    with PostgresChunkStore(url, read_only=True, poll_interval_s=0) as store:
        for key in sorted(store.keys()):
            d = decode_cells(store.read(key, 0))
            for (a, b, c), v in zip(d.voxels, d.logodds, strict=True):
                out[(int(a), int(b), int(c))] = int(v)
    return out


Cells = dict[tuple[int, int, int], int]


_PAIR_ATTEMPTS = 6


def _run_split(
    tmp_path: Path, pg_server: PgServer, name: str, scans: int
) -> tuple[Cells, Cells, int]:
    """Robots A (first half of the scans) and B (second half) at once, then one robot.

    Whether the two ever hold a chunk at once depends on their timing: each maps its half
    in about two seconds, and a robot that starts late may find the other's chunks saved
    already (then it loads them, and nothing is merged). A pair that merged nothing tested
    nothing, so it maps again into a fresh map, up to ``_PAIR_ATTEMPTS`` times (about one
    pair in four merges nothing here).
    """
    params = _params(tmp_path)
    half = scans // 2
    merges = 0
    for attempt in range(_PAIR_ATTEMPTS):
        duo = pg_server.url(f"{name}_duo{attempt}")
        robots = [_replay(params, duo, 0, half), _replay(params, duo, half, scans - half)]
        merges = sum(_finish(proc) for proc in robots)
        if merges:
            break
    solo = pg_server.url(f"{name}_solo")
    _finish(_replay(params, solo, 0, scans))
    return db_cells(duo), db_cells(solo), merges


def _occupied(cells: Cells) -> set[tuple[int, int, int]]:
    return {k for k, v in cells.items() if v > 0}


@needs_hku
def test_two_robots_at_once_keep_every_cell_of_one_robot(
    tmp_path: Path, pg_server: PgServer
) -> None:
    """Scans 0-29 and 30-59 at once (neighbouring places) vs one robot mapping 0-59.

    The robots save the same chunks (merges happen); the map they make together holds what
    one robot makes: occupied Jaccard >= 0.99, nearly every cell with the same value. The
    rest differs for two reasons docs/postgres.md measures: clamping order, and robot B
    starting with its own window (hysteresis) where the single robot had another.
    """
    duo, solo, merges = _run_split(tmp_path, pg_server, f"robots{os.getpid()}", 60)
    assert merges > 0  # the two robots did write the same chunks concurrently
    known = set(duo) & set(solo)
    assert len(known) >= 0.99 * len(set(duo) | set(solo))
    occ_duo, occ_solo = _occupied(duo), _occupied(solo)
    jaccard = len(occ_duo & occ_solo) / len(occ_duo | occ_solo)
    assert jaccard >= 0.99
    differ = sum(1 for k in known if duo[k] != solo[k])
    assert differ <= 0.01 * len(known)
