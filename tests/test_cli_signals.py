"""Ctrl-C twice on a real ``demo`` process: it ends, exits 130, and the store is whole."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from rolling_bonxai.folder_tools import inspect_chunks
from rolling_bonxai.grid.bonxai_format import decode_cells

SMALL_LIDAR = ["--rows", "8", "--cols", "256", "--resolution", "0.2", "--max-range", "20"]
HANG_GUARD_S = 120  # a hang fails the test; never a performance threshold


def test_double_sigint_stops_at_once_and_saves_everything(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rolling_bonxai",
            "demo",
            "--out",
            str(out),
            "--quiet",
            *SMALL_LIDAR,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "200", "NO_COLOR": "1"},
    )
    touched = out / "touched_chunks.txt"
    deadline = time.monotonic() + HANG_GUARD_S
    try:
        while time.monotonic() < deadline and proc.poll() is None:  # chunks being evicted
            if touched.is_file() and len(touched.read_text().splitlines()) > 100:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "demo ended before it could be signalled"
        proc.send_signal(signal.SIGINT)
        time.sleep(0.02)  # the second lands while the first stop is under way
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=HANG_GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stdout + stderr
    assert "Traceback" not in stderr, stderr
    assert "stopped by SIGINT" in stdout
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["interrupted"] is True and summary["scans"] > 0
    report = inspect_chunks(out / "chunks")
    assert not report.corrupt
    assert all(c.integrity == "ok" for c in report.chunks)
    assert {tuple(k) for k in summary["touched_chunks"]} <= {c.key for c in report.chunks}
    for info in report.chunks:
        path = out / "chunks" / "_".join(map(str, info.key))
        decode_cells((path / f"{path.name}.chunk").read_bytes())
    assert not list((out / "chunks").rglob("*.rbtmp"))


def test_stop_signals_only_set_flags() -> None:
    from rolling_bonxai.cli import _StopSignals

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with _StopSignals() as quiet:
            pass
        assert not quiet.requested()
        assert signal.getsignal(signal.SIGINT) is before[signal.SIGINT]  # restored
        with _StopSignals() as stop:
            assert not stop.requested() and not stop.now
            os.kill(os.getpid(), signal.SIGINT)
            assert stop.requested() and not stop.now
            os.kill(os.getpid(), signal.SIGINT)  # no KeyboardInterrupt: a flag
            os.kill(os.getpid(), signal.SIGTERM)
            assert stop.now and stop.count == 3
            assert stop.exit_code == 130  # the first signal names the exit code
        # stopping: the command only reports and exits, late signals are ignored
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        os.kill(os.getpid(), signal.SIGINT)
    finally:
        for signum, handler in before.items():
            signal.signal(signum, handler)
