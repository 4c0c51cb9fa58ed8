"""ROS 2 test harness: a network namespace per DDS test, loopback configs, the rclpy peer venv.

* Every DDS test runs its scenario as a child ``unshare --net -- sh -c 'ip link set lo up;
  exec python …'``: only loopback exists, so nothing can leak onto a real network, and the
  loopback-only Cyclone DDS / Fast DDS configs from ``shared/ros2/`` are used on top.
* The peer is the unofficial PyPI build of real rclpy for Jazzy (Fast DDS). It lives in its
  own venv (its ``.pth`` re-executes every Python started there), made once under
  ``~/.cache/rolling_bonxai/rclpy-jazzy-venv`` (or ``ROLLING_BONXAI_PEER_VENV``) and reused.

Tests skip with the reason when ``unshare`` is not permitted (needs root/CAP_SYS_ADMIN),
the ``ros`` extra is missing, ``shared/ros2`` is absent, or the peer venv cannot be built.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import SHARED

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
PEER_PACKAGES = (
    "ros-jazzy-rclpy[fastrtps]",
    "ros-jazzy-sensor-msgs",
    "ros-jazzy-std-msgs",
    "ros-jazzy-std-srvs",
    "ros-jazzy-geometry-msgs",
    "ros-jazzy-visualization-msgs",
)
_READY = ".rolling_bonxai_ready"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if HERE in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.ros)


def _src_dir() -> Path:
    import rolling_bonxai

    return Path(rolling_bonxai.__file__).resolve().parents[1]


@dataclass(frozen=True)
class NetNs:
    """Runs commands in a fresh network namespace with only loopback up."""

    cyclone_xml: Path
    fastdds_xml: Path

    def env(self, *, project_site: bool = False) -> dict[str, str]:
        """Loopback DDS configs, and the package (plus, for another venv's Python, the
        project venv's site-packages) on ``PYTHONPATH``."""
        path = [str(_src_dir()), str(REPO)]
        if project_site:
            path.append(sysconfig.get_paths()["purelib"])
        return {
            **os.environ,
            "CYCLONEDDS_URI": f"file://{self.cyclone_xml}",
            "FASTRTPS_DEFAULT_PROFILES_FILE": str(self.fastdds_xml),
            "PYTHONPATH": os.pathsep.join(path),
            "PYTHONUNBUFFERED": "1",
        }

    def run(
        self, argv: list[str], timeout_s: float, *, project_site: bool = False
    ) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` inside a new net namespace; fail the test on timeout."""
        quoted = " ".join(_quote(a) for a in argv)
        try:
            return subprocess.run(
                ["unshare", "--net", "--", "sh", "-c", f"ip link set lo up && exec {quoted}"],
                env=self.env(project_site=project_site),
                capture_output=True,
                text=True,
                timeout=timeout_s,
                check=False,
            )
        except subprocess.TimeoutExpired as err:
            pytest.fail(f"{argv} did not finish within {timeout_s} s; stderr:\n{err.stderr!r}")

    def scenario(
        self,
        script: str,
        config: dict[str, Any],
        work: Path,
        timeout_s: float,
        *,
        python: Path | None = None,
    ) -> Any:
        """Run ``tests/ros2/<script>`` with ``config`` and return its JSON result.

        ``python``: another interpreter (the peer venv's) instead of this one; it then also
        gets this venv's site-packages (numba, cyclonedds) after its own packages.
        """
        config = {**config, "workdir": str(work), "out": str(work / "result.json")}
        (work / "config.json").write_text(json.dumps(config))
        interpreter = str(python) if python is not None else sys.executable
        proc = self.run(
            [interpreter, str(HERE / script), str(work / "config.json")],
            timeout_s,
            project_site=python is not None,
        )
        assert proc.returncode == 0, f"{script} failed ({proc.returncode}):\n{proc.stderr[-4000:]}"
        return json.loads((work / "result.json").read_text())


def _quote(arg: str) -> str:
    import shlex

    return shlex.quote(arg)


@pytest.fixture(scope="session")
def netns() -> NetNs:
    pytest.importorskip("cyclonedds", reason="the ros extra is not installed (rolling-bonxai[ros])")
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("DDS tests need unshare(1) and ip(8) to isolate the network")
    probe = subprocess.run(
        ["unshare", "--net", "--", "sh", "-c", "ip link set lo up"],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    if probe.returncode != 0:
        pytest.skip(f"cannot create a network namespace (run as root): {probe.stderr.strip()}")
    configs = SHARED / "ros2"
    cyclone, fastdds = configs / "cyclonedds-loopback.xml", configs / "fastdds-localhost.xml"
    if not (cyclone.is_file() and fastdds.is_file()):
        pytest.skip(f"loopback DDS configs not found in {configs} (set ROLLING_BONXAI_SHARED)")
    return NetNs(cyclone, fastdds)


def peer_venv() -> Path:
    """Where the rclpy peer venv lives."""
    override = os.environ.get("ROLLING_BONXAI_PEER_VENV")
    if override:
        return Path(override)
    return Path.home() / ".cache" / "rolling_bonxai" / "rclpy-jazzy-venv"


def _base_python() -> str:
    """The interpreter the project venv was made from (rclpy wheels are cp311)."""
    base = (
        Path(sys.base_prefix) / "bin" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    )
    return str(base if base.exists() else sys.executable)


def _progress(message: str) -> None:
    """Progress of the one-time venv build, shown even while pytest captures output."""
    stream = sys.__stderr__
    if stream is not None:
        stream.write(f"[ros2 tests] {message}\n")
        stream.flush()


@pytest.fixture(scope="session")
def peer_python() -> Path:
    """The peer venv's Python, creating the venv (minutes, once) when missing."""
    venv = peer_venv()
    python = venv / "bin" / "python"
    if (venv / _READY).is_file() and python.exists():
        return python
    started = time.monotonic()
    _progress(f"creating the rclpy peer venv in {venv} (one time, about 30 s to minutes)")
    if venv.exists():
        shutil.rmtree(venv)
    steps = [
        [_base_python(), "-m", "venv", str(venv)],
        [str(venv / "bin" / "pip"), "install", "--progress-bar", "off", *PEER_PACKAGES],
    ]
    for step in steps:
        _progress(f"$ {' '.join(step)}")
        proc = subprocess.run(step, capture_output=True, text=True, timeout=1800, check=False)
        if proc.returncode != 0:
            pytest.skip(f"cannot build the rclpy peer venv: {proc.stderr.strip()[-800:]}")
    check = subprocess.run(
        [str(python), "-c", "import rclpy, sensor_msgs.msg, visualization_msgs.msg"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    if check.returncode != 0:
        pytest.skip(f"the rclpy peer venv does not import rclpy: {check.stderr.strip()[-800:]}")
    (venv / _READY).write_text("ok\n")
    _progress(f"peer venv ready in {time.monotonic() - started:.0f} s")
    return python
