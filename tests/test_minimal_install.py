"""The core works without the optional extras (matplotlib for ``plot``, rosbags for ``bag``).

Each check runs in a fresh isolated interpreter (``-I``: no PYTHONPATH, no user site, no
script directory) whose first action is to install a meta-path finder that makes every
import of a blocked package fail as if it were not installed. The hard dependencies (numpy,
numba, typer, PyYAML) stay importable.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

TIMEOUT_S = 180.0

BLOCKER = r"""
import importlib.abc
import sys

BLOCKED = ("matplotlib", "rosbags")


class BlockExtras(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
        return None


sys.meta_path.insert(0, BlockExtras())
for blocked in BLOCKED:
    try:
        __import__(blocked)
    except ImportError:
        pass
    else:
        raise SystemExit(f"blocker failed: {blocked} imported")
"""

CORE = r"""
import tempfile
from pathlib import Path

import numpy as np

import rolling_bonxai as rb

points = np.array([[1.05, 0.05, 0.05], [0.05, 1.25, 0.05], [-0.95, -0.45, 0.15]])
origin = (0.05, 0.05, 0.05)

m = rb.OccupancyMap(0.1)
m.insert_point_cloud(points, origin, 30.0)
assert m.is_occupied(points).all(), "single map: endpoints not occupied"
assert m.is_free(np.array([[0.55, 0.05, 0.05]])).all(), "single map: ray not free"
assert rb.OccupancyMap.from_bytes(m.to_bytes()).is_occupied(points).all()

base = {
    "occupancy.resolution": 0.1,
    "rolling.coordinate_system.chunk_size": 1.6,
    "rolling.loading_policy.neighborhood.radius": 1,
}
sliding = rb.RollingParams().with_overrides(**base, **{"rolling.asyncio.enable_io": False})
with rb.RollingOccupancyMap(sliding) as rm:
    stats = rm.insert_point_cloud(points, origin)
    assert stats.dropped_points == 0
    assert rm.is_occupied(points).all(), "rolling map without I/O: endpoints not occupied"
    assert rm.store is None

with tempfile.TemporaryDirectory() as tmp:
    root = Path(tmp) / "chunks"
    disk = rb.RollingParams().with_overrides(
        **base,
        **{"rolling.asyncio.enable_io": True, "rolling.storage.full_save_folder_path": str(root)},
    )
    with rb.RollingOccupancyMap(disk) as rm:
        rm.insert_point_cloud(points, origin)
        assert rm.is_occupied(points).all(), "rolling map with I/O: endpoints not occupied"
    assert sorted(root.glob("*/*.chunk")), "closing the map saved nothing"
    with rb.RollingOccupancyMap(disk) as rm:
        rm.insert_point_cloud(np.zeros((0, 3)), origin)
        assert rm.wait_for_loads(timeout_s=60)
        assert rm.is_occupied(points).all(), "reopened map lost the cells"

from rolling_bonxai.plots import MissingExtraError, require_matplotlib

try:
    require_matplotlib()
except MissingExtraError as err:
    assert "rolling-bonxai[plot]" in str(err), str(err)
else:
    raise SystemExit("require_matplotlib() did not fail without matplotlib")

leaked = sorted(n for n in sys.modules if n.partition(".")[0] in BLOCKED)
assert not leaked, leaked
print("core ok")
"""

DEMO_HELP = r"""
import runpy

sys.argv = ["rolling_bonxai", "demo", "--help"]
runpy.run_module("rolling_bonxai", run_name="__main__", alter_sys=True)
"""


def _isolated(script: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-I", "-c", BLOCKER + script],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=TIMEOUT_S,
        check=False,
    )


def test_core_without_extras(tmp_path: Path) -> None:
    proc = _isolated(CORE, tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert proc.stdout.strip().splitlines()[-1] == "core ok"


def test_cli_demo_help_without_matplotlib(tmp_path: Path) -> None:
    # ``python -m rolling_bonxai demo --help``, with the blocker installed first.
    proc = _isolated(DEMO_HELP, tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "--out" in proc.stdout and "demo" in proc.stdout
    assert "Traceback" not in proc.stderr
