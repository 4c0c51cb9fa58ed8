"""The ``demo`` command end to end, in real subprocesses (signals need a real process)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from rolling_bonxai.cli import app
from rolling_bonxai.demo import DEMO_MARKER
from rolling_bonxai.folder_tools import inspect_chunks
from rolling_bonxai.grid.bonxai_format import decode_cells

# a small lidar and a coarse grid keep the runs short (a few seconds each)
SMALL_LIDAR = ["--rows", "8", "--cols", "256", "--resolution", "0.2", "--max-range", "20"]
runner = CliRunner()


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "rolling_bonxai", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}


@pytest.fixture(scope="module")
def short_demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, dict[str, Any]]:
    out = tmp_path_factory.mktemp("demo") / "out"
    proc = subprocess.run(
        _cli("demo", "--out", str(out), "--distance", "120", "--quiet", *SMALL_LIDAR),
        capture_output=True,
        text=True,
        env=_env(),
        timeout=240,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    return out, proc.stdout, summary


def test_short_demo_writes_everything_and_revisit_passes(
    short_demo: tuple[Path, str, dict[str, Any]],
) -> None:
    out, stdout, summary = short_demo
    for name in ("map.png", "memory.png", "summary.json", DEMO_MARKER):
        assert (out / name).is_file(), name
    for name in ("map.png", "memory.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "revisit check:" in stdout
    revisit = summary["revisit"]
    assert revisit["passed"] is True
    assert revisit["occupied_expected"] > 0
    assert revisit["occupied_identical"] == revisit["occupied_expected"]
    assert revisit["cells_identical"] == revisit["cells_expected"]
    assert f"{revisit['occupied_expected']} of {revisit['occupied_expected']} voxels" in stdout
    assert summary["interrupted"] is False
    assert 118.0 <= summary["distance_m"] <= 121.0
    assert summary["chunks_saved"] > 0 and summary["chunks_on_disk"] > 0
    assert summary["corrupt_chunks"] == 0
    for row in ("points/s", "chunks saved / loaded", "peak RSS", "dropped points"):
        assert row in stdout
    # every chunk the run changed is on disk
    on_disk = {tuple(c.key) for c in inspect_chunks(out / "chunks").chunks}
    assert {tuple(k) for k in summary["touched_chunks"]} <= on_disk


def test_inspect_and_export_on_demo_output(
    short_demo: tuple[Path, str, dict[str, Any]], tmp_path: Path
) -> None:
    out, _, summary = short_demo
    result = runner.invoke(app, ["inspect", str(out / "chunks"), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["chunks_on_disk"] == summary["chunks_on_disk"]
    assert doc["integrity"]["ok"] == doc["chunks_on_disk"]
    assert doc["integrity"]["corrupt"] == 0
    assert doc["resolutions_m"] == [0.2]
    assert doc["quarantined_files"] == []

    ply = tmp_path / "map.ply"
    result = runner.invoke(app, ["export", str(out / "chunks"), "--out", str(ply)])
    assert result.exit_code == 0, result.output
    blob = ply.read_bytes()
    end = blob.index(b"end_header\n") + len(b"end_header\n")
    header = blob[:end].decode("ascii").splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    assert f"element vertex {doc['occupied']}" in header
    assert [h for h in header if h.startswith("property")] == [
        "property float x",
        "property float y",
        "property float z",
    ]
    vertices = np.frombuffer(blob[end:], dtype="<f4").reshape(-1, 3)
    assert vertices.shape[0] == doc["occupied"] > 0
    # voxel centres: x / 0.2 - 0.5 is an integer
    frac = vertices[:1000].astype(np.float64) / 0.2 - 0.5
    np.testing.assert_allclose(frac, np.round(frac), atol=1e-3)


def test_demo_rerun_wipes_previous_output(
    short_demo: tuple[Path, str, dict[str, Any]], tmp_path: Path
) -> None:
    out = tmp_path / "again"
    first = runner.invoke(app, ["demo", "--out", str(out), "--scans", "3", "--quiet", *SMALL_LIDAR])
    assert first.exit_code == 0, first.output
    stale = out / "chunks" / "99_99_99"
    stale.mkdir()
    second = runner.invoke(
        app, ["demo", "--out", str(out), "--scans", "3", "--quiet", "--no-pictures", *SMALL_LIDAR]
    )
    assert second.exit_code == 0, second.output
    assert "removing the previous demo output" in second.stderr
    assert not stale.exists()
    assert not (out / "map.png").exists()


@pytest.mark.parametrize(
    ("signum", "code", "name"),
    [(signal.SIGTERM, 143, "SIGTERM"), (signal.SIGINT, 130, "SIGINT")],
)
def test_signal_stops_cleanly_and_saves_everything(
    tmp_path: Path, signum: signal.Signals, code: int, name: str
) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen(
        _cli("demo", "--out", str(out), "--quiet", *SMALL_LIDAR),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    touched = out / "touched_chunks.txt"
    deadline = time.monotonic() + 120
    try:
        # wait until the run has moved far enough for chunks to be evicted and saved
        while time.monotonic() < deadline and proc.poll() is None:
            if touched.is_file() and len(touched.read_text().splitlines()) > 125:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "demo ended before it could be signalled"
        proc.send_signal(signum)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, stdout + stderr
    assert f"stopped by {name}" in stdout
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["interrupted"] is True
    assert summary["revisit"] is None
    touched_keys = {tuple(k) for k in summary["touched_chunks"]}
    assert len(touched_keys) > 125
    from_file = {tuple(int(v) for v in line.split()) for line in touched.read_text().splitlines()}
    assert from_file == touched_keys
    report = inspect_chunks(out / "chunks")
    assert touched_keys <= {c.key for c in report.chunks}
    assert all(c.integrity == "ok" for c in report.chunks)
    for info in report.chunks:
        path = out / "chunks" / "_".join(map(str, info.key))
        decode_cells((path / f"{path.name}.chunk").read_bytes())
    assert not list((out / "chunks").rglob("*.rbtmp"))


def test_demo_without_matplotlib_skips_pictures(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    out = tmp_path / "out"
    result = runner.invoke(
        app, ["demo", "--out", str(out), "--scans", "3", "--quiet", *SMALL_LIDAR]
    )
    assert result.exit_code == 0, result.output
    assert "pictures skipped" in result.stdout
    assert "install rolling-bonxai[plot]" in result.stdout
    assert not (out / "map.png").exists()
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["pictures"] == []
    assert summary["revisit"]["passed"] is True
