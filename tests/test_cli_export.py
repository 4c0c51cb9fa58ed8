"""The export and import commands on small real stores."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from rolling_bonxai.cli import app
from rolling_bonxai.export import import_upstream
from tests.test_cli import _small_store

runner = CliRunner()


def _pcd_points(path: Path) -> tuple[list[str], np.ndarray]:
    raw = path.read_bytes()
    end = raw.index(b"DATA ascii\n") + len(b"DATA ascii\n")
    header = raw[:end].decode("ascii").splitlines()
    body = np.array([[float(v) for v in line.split()] for line in raw[end:].decode().splitlines()])
    return header, body


def test_export_pcd_with_free_voxels_probability_and_a_box(tmp_path: Path) -> None:
    root = tmp_path / "chunks"
    _small_store(root)
    out = tmp_path / "map.pcd"
    result = runner.invoke(
        app,
        [
            "export",
            str(root),
            "--out",
            str(out),
            "--format",
            "pcd",
            "--ascii",
            "--free",
            "--probability",
            "--bbox",
            "-1,-1,-1,1.0,1,1",
        ],
    )
    assert result.exit_code == 0, result.output
    header, body = _pcd_points(out)
    fields = next(line for line in header if line.startswith("FIELDS")).split()[1:]
    assert fields[:3] == ["x", "y", "z"] and "probability" in fields
    assert body.shape[0] == 10  # chunk (1, 0, 0) lies outside the box
    assert np.all(body[:, 0] <= 1.0)
    prob = body[:, fields.index("probability")]
    assert set(np.round(prob, 2)) == {0.7, 0.4}


def test_export_reports_a_corrupt_chunk_and_exits_1(tmp_path: Path) -> None:
    root = tmp_path / "chunks"
    _small_store(root)
    bad = root / "1_0_0" / "1_0_0.chunk"
    before = bytearray(bad.read_bytes())
    before[-1] ^= 0xFF
    bad.write_bytes(bytes(before))
    out = tmp_path / "map.ply"
    result = runner.invoke(app, ["export", str(root), "--out", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 1
    assert "not exported" in result.output and "1_0_0.chunk" in result.output
    assert bad.read_bytes() == bytes(before), "the bad file is left as it was"
    assert out.is_file()


def test_export_and_import_upstream_bonxai_round_trip(tmp_path: Path) -> None:
    root = tmp_path / "chunks"
    _small_store(root)
    grid = tmp_path / "map.bonxai"
    result = runner.invoke(app, ["export", str(root), "--out", str(grid), "--format", "bonxai"])
    assert result.exit_code == 0, result.output
    voxels, logodds, resolution = import_upstream(grid)
    assert voxels.shape == (20, 3) and resolution == 0.1
    back = tmp_path / "back"
    result = runner.invoke(app, ["import-bonxai", str(grid), str(back), "--chunk-size", "4.0"])
    assert result.exit_code == 0, result.output
    assert "20 cells" in result.output
    assert list(back.glob("*/*.chunk"))
    assert sorted(logodds.tolist()).count(847297) == 10


def test_import_cpp_moves_cells_and_prints_the_counts(tmp_path: Path) -> None:
    root = tmp_path / "cpp"
    _small_store(root)
    dst = tmp_path / "ours"
    result = runner.invoke(
        app,
        ["import-cpp", str(root), str(dst), "--resolution", "0.1", "--chunk-size", "4.0"],
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout[: result.stdout.rindex("}") + 1])
    assert doc["cells_read"] == 20
    assert doc["cells_written"] == 20
    assert list(dst.glob("*/*.chunk"))


def test_inspect_draws_a_png_of_the_store(tmp_path: Path) -> None:
    root = tmp_path / "chunks"
    _small_store(root)
    png = tmp_path / "map.png"
    result = runner.invoke(app, ["inspect", str(root), "--png", str(png)])
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 5_000


def test_export_takes_the_format_from_the_suffix_and_refuses_a_mismatch(tmp_path: Path) -> None:
    """``--out map.pcd`` used to write a PLY under that name, which no PCD reader opens."""
    root = tmp_path / "chunks"
    _small_store(root)
    for suffix, magic in ((".pcd", b"# .PCD"), (".ply", b"ply\n")):
        out = tmp_path / f"map{suffix}"
        result = runner.invoke(app, ["export", str(root), "--out", str(out), "--ascii"])
        assert result.exit_code == 0, result.output
        assert out.read_bytes().startswith(magic)
    refused = [
        (["--out", str(tmp_path / "map.xyz")], "cannot tell the format of"),
        (["--out", str(tmp_path / "other.pcd"), "--format", "ply"], "names a .pcd file"),
    ]
    for args, said in refused:
        result = runner.invoke(app, ["export", str(root), *args])
        assert result.exit_code == 2 and said in result.output, result.output
    assert not (tmp_path / "map.xyz").exists() and not (tmp_path / "other.pcd").exists()
    explicit = tmp_path / "map.bin"  # an unknown suffix is fine with --format
    result = runner.invoke(app, ["export", str(root), "--out", str(explicit), "--format", "pcd"])
    assert result.exit_code == 0 and explicit.read_bytes().startswith(b"# .PCD")
