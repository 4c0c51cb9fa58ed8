"""``store copy`` folder <-> database round trips, ``inspect``/``export``/``replay`` on a URL."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from rolling_bonxai.cli import app
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.rolling_map import RollingOccupancyMap
from rolling_bonxai.storage.filesystem import FileChunkStore
from rolling_bonxai.storage.postgres import PostgresChunkStore
from tests.conftest import ring_scan, rolling_params

runner = CliRunner()


def _cells(root: Path) -> dict[tuple[int, int, int], int]:
    out: dict[tuple[int, int, int], int] = {}
    with FileChunkStore(root, read_only=True) as store:
        keys = sorted(store.keys())
        for key in keys:
            d = decode_cells(store.read(key, 0))
            for (a, b, c), v in zip(d.voxels, d.logodds, strict=True):
                out[(int(a), int(b), int(c))] = int(v)
    return out


def _mapped_folder(root: Path) -> None:
    with RollingOccupancyMap(rolling_params(root, radius=1)) as rm:
        for seed, x in enumerate((0.0, 1.6, 3.2, 4.8)):  # moves: chunks are evicted and saved
            origin = np.array([x, 0.05, 0.05])
            rm.insert_point_cloud(ring_scan(origin, 1.2, seed=seed), origin)


def test_copy_round_trip_folder_db_folder_is_identical_cell_for_cell(
    tmp_path: Path, pg_url: str
) -> None:
    first = tmp_path / "first"
    _mapped_folder(first)
    before = _cells(first)
    assert len(before) > 1000
    result = runner.invoke(app, ["store", "copy", str(first), pg_url])
    assert result.exit_code == 0, result.output
    n = len(FileChunkStore(first, read_only=True).keys())
    assert f"copied {n} chunks" in result.output and f"{n} verified identical" in result.output
    again = runner.invoke(app, ["store", "copy", str(first), pg_url])  # not into a full map
    assert again.exit_code != 0 and "--replace" in again.output
    back = tmp_path / "back"
    result = runner.invoke(app, ["store", "copy", pg_url, f"file://{back}"])
    assert result.exit_code == 0, result.output
    assert _cells(back) == before
    with FileChunkStore(first, read_only=True) as a, FileChunkStore(back, read_only=True) as b:
        assert a.keys() == b.keys()
        keys = sorted(a.keys())
        assert all(a.read(k, 0) == b.read(k, 0) for k in keys)  # byte for byte
        assert b.manifest is not None and a.manifest is not None
        assert (b.manifest.resolution, b.manifest.chunk_size) == (0.1, 1.6)
    # inspect and export read the database map too
    shown = runner.invoke(app, ["inspect", pg_url, "--json"])
    assert shown.exit_code == 0, shown.output
    doc = json.loads(shown.output[shown.output.index("{") :])
    assert doc["chunks_on_disk"] == n and doc["cells"] == len(before)
    ply = tmp_path / "map.ply"
    exported = runner.invoke(app, ["export", pg_url, "--out", str(ply)])
    assert exported.exit_code == 0, exported.output and ply.is_file()


def test_copy_refuses_a_database_map_with_another_geometry(tmp_path: Path, pg_url: str) -> None:
    first = tmp_path / "first"
    _mapped_folder(first)
    PostgresChunkStore(pg_url, resolution=0.2, chunk_size=1.6, poll_interval_s=0).close()
    result = runner.invoke(app, ["store", "copy", str(first), pg_url])
    assert result.exit_code != 0 and "chunk size" in result.output.replace("\n", " ")


def test_store_overrides_of_the_store_option(tmp_path: Path, pg_url: str) -> None:
    from rolling_bonxai.storage.base import store_overrides

    assert store_overrides(pg_url) == {
        "rolling.asyncio.enable_io": True,
        "rolling.storage.url": pg_url,
    }
    assert store_overrides(f"file://{tmp_path}")["rolling.storage.full_save_folder_path"] == str(
        tmp_path
    )
