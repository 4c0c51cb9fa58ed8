"""``demo --store postgresql://...``: the simulated drive maps into a database map."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from rolling_bonxai.cli import app
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.storage.postgres import PostgresChunkStore

# a small lidar and a short drive: a few seconds
SMALL = [
    *("--rows", "8", "--cols", "256", "--resolution", "0.2", "--max-range", "20"),
    *("--distance", "40", "--quiet"),
]
runner = CliRunner()


def _stored(url: str) -> dict[tuple[int, int, int], tuple[bytes, int]]:
    """Every chunk of the map: bytes and recorded load count."""
    out: dict[tuple[int, int, int], tuple[bytes, int]] = {}
    with PostgresChunkStore(url, read_only=True, poll_interval_s=0) as store:
        for key in sorted(store.keys()):
            stamp = store.timestamp(key)
            assert stamp is not None
            out[key] = (store.read(key, 0), stamp.count)
    return out


def test_demo_maps_into_the_database_and_revisits_from_it(tmp_path: Path, pg_url: str) -> None:
    out = tmp_path / "out"
    result = runner.invoke(app, ["demo", "--out", str(out), "--store", pg_url, *SMALL])
    assert result.exit_code == 0, result.output
    assert not (out / "chunks").exists()  # the map is in the database only
    for name in ("summary.json", "touched_chunks.txt", "map.png", "memory.png"):
        assert (out / name).is_file(), name
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "into a temporary folder" in result.stderr  # the picture read the database map
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["store"] == pg_url
    assert summary["chunks_loaded"] == 0  # the drive itself never read a chunk back
    revisit = summary["revisit"]
    assert revisit["passed"] is True and revisit["store"] == pg_url
    assert revisit["occupied_expected"] > 0
    assert revisit["cells_identical"] == revisit["cells_expected"] > 0
    assert f"reloaded from {pg_url}" in result.stdout

    stored = _stored(pg_url)
    touched = {tuple(k) for k in summary["touched_chunks"]}
    lines = (out / "touched_chunks.txt").read_text(encoding="ascii").splitlines()
    listed = {(int(x), int(y), int(z)) for x, y, z in (line.split() for line in lines)}
    assert touched and set(stored) == touched == listed
    assert summary["chunks_on_disk"] == len(stored)
    occupied = 0
    for data, _ in stored.values():
        cells = decode_cells(data)
        occupied += int(np.count_nonzero(cells.logodds > 0))
    assert occupied > revisit["occupied_expected"]
    # the revisit check loaded the start area from the database (each read is counted there)
    region = [tuple(k) for k in revisit["chunks"] if tuple(k) in stored]
    assert region and all(stored[k][1] >= 1 for k in region)


def test_demo_refuses_a_database_map_that_holds_chunks_and_changes_nothing(
    tmp_path: Path, pg_url: str
) -> None:
    first = runner.invoke(
        app,
        ["demo", "--out", str(tmp_path / "a"), "--store", pg_url, "--no-pictures", *SMALL],
    )
    assert first.exit_code == 0, first.output
    before = _stored(pg_url)
    again = tmp_path / "b"
    second = runner.invoke(app, ["demo", "--out", str(again), "--store", pg_url, *SMALL])
    assert second.exit_code == 2, second.output
    message = " ".join(second.output.split())
    assert f"already holds {len(before)} chunk(s)" in message and "?map=" in message
    assert _stored(pg_url) == before  # nothing deleted, nothing written
    assert not again.exists()


def test_demo_store_option_takes_a_folder_too(tmp_path: Path) -> None:
    out, folder = tmp_path / "out", tmp_path / "elsewhere"
    args = ["demo", "--out", str(out), "--store", f"file://{folder}", "--no-pictures", *SMALL]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert not (out / "chunks").exists()
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["revisit"]["passed"] is True
    assert summary["revisit"]["store"] == summary["store"] == str(folder)
    chunk_dirs = sorted(p for p in folder.iterdir() if p.is_dir())
    assert len(chunk_dirs) == summary["chunks_on_disk"] > 0
    again = runner.invoke(app, args)  # the folder is not a demo output: never wiped
    assert again.exit_code == 2 and "already holds" in again.output
    assert sorted(p for p in folder.iterdir() if p.is_dir()) == chunk_dirs
