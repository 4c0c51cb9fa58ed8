"""Shared fixtures: tiny rolling-map parameters and synthetic scans."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.config import RollingParams


def _shared_folder() -> Path:
    """The read-only ``shared/`` folder beside the repository (internal data, seed files).

    ``ROLLING_BONXAI_SHARED`` overrides it; tests that need it skip when it is absent.
    """
    override = os.environ.get("ROLLING_BONXAI_SHARED")
    candidates = [Path(override)] if override else []
    candidates += [Path(__file__).resolve().parents[2] / "shared", Path("/work/shared")]
    return next((c for c in candidates if c.is_dir()), candidates[0])


SHARED = _shared_folder()


def rolling_params(
    root: Path | None,
    *,
    resolution: float = 0.1,
    chunk_size: float = 1.6,
    radius: int = 1,
    policy: str = "neighbourhood",
    overrides: dict[str, object] | None = None,
) -> RollingParams:
    """Small, fast parameters; I/O on when ``root`` is given."""
    values: dict[str, object] = {
        "occupancy.resolution": resolution,
        "rolling.coordinate_system.chunk_size": chunk_size,
        "rolling.loading_policy.name": policy,
        "rolling.loading_policy.neighborhood.radius": radius,
        "rolling.loading_policy.temporal.radius": radius,
        "rolling.asyncio.enable_io": root is not None,
        "rolling.storage.full_save_folder_path": str(root) if root is not None else "",
        "sensor_model.max_range": 10.0,
    }
    values.update(overrides or {})
    return RollingParams().with_overrides(**values)


def ring_scan(
    origin: np.ndarray, radius_m: float, n: int = 360, seed: int = 0, z_spread: float = 0.6
) -> np.ndarray:
    """(n, 3) points on a noisy vertical cylinder around ``origin`` (a room's walls)."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, n)
    r = radius_m + rng.normal(0, 0.02, n)
    z = rng.uniform(-z_spread, z_spread, n)
    return np.stack(
        [origin[0] + r * np.cos(angle), origin[1] + r * np.sin(angle), origin[2] + z], 1
    )


@pytest.fixture
def default_sigint() -> Iterator[None]:
    """Python's own SIGINT handler, as a library user has it (a runner may ignore SIGINT)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@pytest.fixture
def store_root(tmp_path: Path) -> Path:
    return tmp_path / "chunks"


def run_command(*args: str) -> subprocess.CompletedProcess[str]:
    """Run a system command (mount, umount), capturing its output; never raises on failure."""
    return subprocess.run(list(args), capture_output=True, text=True, timeout=30, check=False)


def mount(*args: str) -> None:
    """``mount ARGS``; skips the test when mounting is not permitted (needs CAP_SYS_ADMIN)."""
    proc = run_command("mount", *args)
    if proc.returncode != 0:
        message = proc.stderr.strip()
        if any(
            s in message.lower() for s in ("permission", "only root", "not permitted", "superuser")
        ):
            pytest.skip(f"mounting a tmpfs needs CAP_SYS_ADMIN (run as root): {message}")
        pytest.fail(f"mount {' '.join(args)} failed: {message}")


def fill_tmpfs(mnt: Path) -> Path:
    """Fill the tmpfs to its last page with one file; returns the file."""
    filler = mnt / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        for block in (1 << 16, 1 << 12, 1):
            data = b"\0" * block
            while True:
                try:
                    os.write(fd, data)
                except OSError as err:
                    assert err.errno == errno.ENOSPC, err
                    break
    finally:
        os.close(fd)
    with pytest.raises(OSError, match="No space"):
        (mnt / "probe").write_bytes(b"x" * 4096)
    return filler


@contextmanager
def mounted_tmpfs(parent: Path, size: str, name: str = "tmpfs") -> Iterator[Path]:
    """A real tmpfs of ``size`` (e.g. "64k") at ``parent/name``, unmounted whatever happens."""
    mnt = parent / name
    mnt.mkdir()
    mount("-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", str(mnt))
    try:
        yield mnt
    finally:
        if run_command("umount", str(mnt)).returncode != 0:
            run_command("umount", "-l", str(mnt))
