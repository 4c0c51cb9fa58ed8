"""The pure CLI commands through typer's CliRunner (no signals, no long runs)."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rolling_bonxai.cli import app, main
from rolling_bonxai.config import RollingParams, dump_params, load_params
from rolling_bonxai.demo import DEMO_MARKER
from rolling_bonxai.folder_tools import export_ply, inspect_chunks
from rolling_bonxai.grid.bonxai_format import decode_cells, encode_cells
from rolling_bonxai.storage.filesystem import FileChunkStore
from tests.conftest import SHARED

runner = CliRunner()

HELP_MENTIONS = {
    "demo": ["--out", "--resolution", "--chunk-size", "--distance", "--scans", "--quiet", "metres"],
    "replay": ["--params", "--out", "--poses", "--quiet", "metres"],
    "inspect": ["--json", "--threshold", "integrity"],
    "export": ["--out", "--ascii", "PLY"],
    "dump-params": ["--out", "YAML"],
}


@pytest.mark.parametrize("command", sorted(HELP_MENTIONS))
def test_help_of_every_command(command: str) -> None:
    result = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200", "NO_COLOR": "1"})
    assert result.exit_code == 0, result.output
    for word in HELP_MENTIONS[command]:
        assert word in result.output, (command, word)


def test_top_level_help_lists_commands() -> None:
    result = runner.invoke(app, ["--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    for command in HELP_MENTIONS:
        assert command in result.output


def test_main_returns_exit_codes() -> None:
    assert main(["--help"]) == 0
    assert main(["no-such-command"]) == 2


def test_dump_params_round_trips_to_defaults(tmp_path: Path) -> None:
    result = runner.invoke(app, ["dump-params"])
    assert result.exit_code == 0
    printed = tmp_path / "printed.yaml"
    printed.write_text(result.stdout, encoding="utf-8")
    assert load_params(printed) == RollingParams()

    written = tmp_path / "written.yaml"
    result = runner.invoke(app, ["dump-params", "--out", str(written)])
    assert result.exit_code == 0
    assert load_params(written) == RollingParams()


def test_config_error_is_one_line_exit_2(tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["demo", "--out", str(tmp_path / "o"), "--resolution", "0.1", "--chunk-size", "0.75"]
    )
    assert result.exit_code == 2
    assert "chunk_size" in result.stderr
    assert "Traceback" not in result.output
    assert not (tmp_path / "o").exists()


def test_demo_refuses_to_wipe_a_foreign_folder(tmp_path: Path) -> None:
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("do not delete", encoding="utf-8")
    result = runner.invoke(app, ["demo", "--out", str(precious), "--scans", "1"])
    assert result.exit_code == 2
    assert "refusing to wipe" in result.stderr
    assert (precious / "thesis.tex").read_text(encoding="utf-8") == "do not delete"
    assert not (precious / DEMO_MARKER).exists()


def test_replay_bad_params_file_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("rolling_bonxai_server_node:\n  ros__parameters:\n    no_such_key: 1\n")
    folder = tmp_path / "data"
    folder.mkdir()
    result = runner.invoke(app, ["replay", str(folder), "--params", str(bad)])
    assert result.exit_code == 2
    assert "no_such_key" in result.stderr


# --------------------------------------------------------------------------------------------
# inspect and export on a small hand-made store (the demo's output is covered in test_demo)


def _small_store(root: Path) -> dict[tuple[int, int, int], int]:
    """Two chunks written through FileChunkStore; returns occupied counts per chunk."""
    store = FileChunkStore(root)
    occupied: dict[tuple[int, int, int], int] = {}
    for key, base in (((0, 0, 0), 0), ((1, 0, 0), 40)):
        voxels = np.array([[base + i, i % 3, 1] for i in range(10)], dtype=np.int32)
        logodds = np.array([847297 if i % 2 == 0 else -405465 for i in range(10)], dtype=np.int32)
        store.write(key, encode_cells(voxels, logodds, 0.1), now_ns=1_000)
        occupied[key] = 5
    return occupied


def test_inspect_and_export_small_store(tmp_path: Path) -> None:
    root = tmp_path / "chunks"
    occupied = _small_store(root)
    result = runner.invoke(app, ["inspect", str(root), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["chunks_on_disk"] == 2
    assert doc["occupied"] == sum(occupied.values())
    assert doc["cells"] == 20
    assert doc["integrity"] == {"ok": 2, "no_integrity_keys": 0, "corrupt": 0}
    assert doc["resolutions_m"] == [0.1]

    table = runner.invoke(app, ["inspect", str(root), "--per-chunk"], env={"COLUMNS": "200"})
    assert table.exit_code == 0
    assert "chunks on disk" in table.stdout and "0_0_0" in table.stdout

    ply = tmp_path / "map.ply"
    result = runner.invoke(app, ["export", str(root), "--out", str(ply), "--ascii"])
    assert result.exit_code == 0, result.output
    text = ply.read_text(encoding="ascii").splitlines()
    end = text.index("end_header")
    assert text[0] == "ply" and text[1] == "format ascii 1.0"
    assert "element vertex 10" in text
    coords = np.array([[float(v) for v in line.split()] for line in text[end + 1 :]])
    assert coords.shape == (10, 3)
    # voxel centres: (i + 0.5) * resolution; z index 1 -> 0.15 m
    np.testing.assert_allclose(coords[:, 2], 0.15, atol=1e-6)
    assert np.allclose(coords[:, 0] / 0.1 - 0.5, np.round(coords[:, 0] / 0.1 - 0.5), atol=1e-4)


def test_inspect_reports_corrupt_and_cpp_chunks(tmp_path: Path) -> None:
    root = tmp_path / "chunks"
    _small_store(root)
    bad = root / "1_0_0" / "1_0_0.chunk"
    data = bytearray(bad.read_bytes())
    data[-1] ^= 0xFF
    bad.write_bytes(bytes(data))
    cpp = root / "0_0_0" / "0_0_0.timestamp"
    cpp.write_text("creation: 1\nmodified: 1\naccessed: 1\ncount: 1", encoding="ascii")
    report = inspect_chunks(root)
    by_key = {c.key: c for c in report.chunks}
    assert by_key[(0, 0, 0)].integrity == "no integrity keys"
    assert by_key[(1, 0, 0)].integrity.startswith("corrupt")
    result = runner.invoke(app, ["inspect", str(root)], env={"COLUMNS": "200"})
    assert result.exit_code == 1
    assert "corrupt" in result.stdout


def test_export_binary_layout(tmp_path: Path) -> None:
    root = tmp_path / "chunks"
    _small_store(root)
    ply = tmp_path / "b.ply"
    count, skipped = export_ply(root, ply, binary=True)
    assert (count, skipped) == (10, 0)
    blob = ply.read_bytes()
    end = blob.index(b"end_header\n") + len(b"end_header\n")
    assert b"format binary_little_endian 1.0" in blob[:end]
    assert len(blob) - end == 12 * count
    first = struct.unpack("<3f", blob[end : end + 12])
    cells = decode_cells((root / "0_0_0" / "0_0_0.chunk").read_bytes())
    occ = cells.voxels[cells.logodds > 0]
    np.testing.assert_allclose(first, (occ[0] + 0.5) * 0.1, rtol=1e-6)


def test_inspect_missing_folder_exit_2(tmp_path: Path) -> None:
    result = runner.invoke(app, ["inspect", str(tmp_path / "nope")])
    assert result.exit_code == 2
    assert "not a folder" in result.stderr


# --------------------------------------------------------------------------------------------
# replay on the internal HKU Livox Avia data (read in place, never copied; skipped without it)

HKU_LOOP = SHARED / "data" / "hku_avia_loop"
needs_hku = pytest.mark.skipif(not (HKU_LOOP / "Scans").is_dir(), reason="internal dataset absent")


def _coarse_params(tmp_path: Path) -> Path:
    params = RollingParams().with_overrides(
        **{"occupancy.resolution": 0.2, "rolling.coordinate_system.chunk_size": 4.0}
    )
    path = tmp_path / "params.yaml"
    path.write_text(dump_params(params), encoding="utf-8")
    return path


@needs_hku
def test_replay_hku_loop_saves_chunks(tmp_path: Path) -> None:
    store = tmp_path / "store"
    result = runner.invoke(
        app,
        [
            "replay",
            str(HKU_LOOP),
            "--params",
            str(_coarse_params(tmp_path)),
            "--out",
            str(store),
            "--scans",
            "25",
            "--quiet",
        ],
        env={"COLUMNS": "200"},
    )
    assert result.exit_code == 0, result.output
    assert "points/s" in result.stdout
    report = inspect_chunks(store)
    assert report.chunks and not report.corrupt
    assert report.resolutions == [0.2]


@needs_hku
def test_replay_sigterm_saves_everything(tmp_path: Path) -> None:
    store = tmp_path / "store"
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "rolling_bonxai", "replay", str(HKU_LOOP)),
            *("--out", str(store), "--params", str(_coarse_params(tmp_path)), "--quiet"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "200"},
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if store.is_dir() and sum(1 for _ in store.glob("*/*.chunk")) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "replay ended before it could be signalled"
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stdout + stderr
    assert "stopped by SIGTERM" in stdout
    report = inspect_chunks(store)
    assert report.chunks and all(c.integrity == "ok" for c in report.chunks)


def test_replay_warns_once_when_nothing_will_be_saved(tmp_path: Path) -> None:
    """Without I/O the replay's note says nothing will be saved. With a folder set but I/O
    off the map warns itself, naming the folder, so the note is not printed twice."""
    from rolling_bonxai.replay import startup_warnings

    def nothing_saved(params: RollingParams) -> bool:
        return any("nothing will be saved" in note for note in startup_warnings(params))

    folder = {"rolling.storage.full_save_folder_path": str(tmp_path / "m")}
    assert nothing_saved(RollingParams())
    assert not nothing_saved(RollingParams().with_overrides(**folder))
    io_on = {**folder, "rolling.asyncio.enable_io": True}
    assert not nothing_saved(RollingParams().with_overrides(**io_on))


def test_the_progress_bar_appears_with_the_first_scan_not_before() -> None:
    """An error before the first scan (a bad --start, an unreadable bag) is printed alone,
    not under an empty progress bar."""
    import io

    from rich.console import Console

    from rolling_bonxai.cli import _ProgressBar
    from rolling_bonxai.pipeline.run import ScanReport

    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=120)
    with _ProgressBar(console, enabled=True):
        pass
    assert out.getvalue() == ""
    report = ScanReport(
        scan=1,
        total_scans=2,
        distance_m=1.0,
        total_distance_m=2.0,
        points=100,
        points_per_s=1e4,
        insert_ms=1.0,
        active_chunks=3,
        pending_saves=0,
    )
    with _ProgressBar(console, enabled=True) as bar:
        bar.update(report)
    assert "scans" in out.getvalue() and "3 chunks active" in out.getvalue()
    quiet = io.StringIO()
    with _ProgressBar(Console(file=quiet, force_terminal=True), enabled=False) as bar:
        bar.update(report)
    assert quiet.getvalue() == ""
