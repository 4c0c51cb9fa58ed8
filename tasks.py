"""One-command developer tasks that need nothing but ``python3``.

Usage:
    python3 tasks.py demo [ARGS...]   create .venv, install, run ``rolling-bonxai demo``
    python3 tasks.py test [ARGS...]   create .venv, install with dev tools, run every check
"""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")


def _run(*cmd: str | Path) -> None:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    subprocess.run([str(c) for c in cmd], check=True, cwd=ROOT)


def _ensure_venv(*pip_args: str) -> None:
    if not (BIN / "python").exists():
        venv.EnvBuilder(with_pip=True).create(VENV)
    python = BIN / "python"
    _run(python, "-m", "pip", "install", "--quiet", "--upgrade", "pip")
    _run(python, "-m", "pip", "install", "--quiet", *pip_args)


def demo(args: list[str]) -> None:
    """Install the package (with plotting) and run the built-in demo."""
    _ensure_venv("-e", ".[plot]")
    _run(BIN / "rolling-bonxai", "demo", *args)


def _ensure_postgresql() -> None:
    """Install Debian's PostgreSQL server if ``initdb`` is missing (root on Debian/Ubuntu only).

    The tests start and stop their own server (tests/storage/pg_server.py); without the
    binaries those tests skip, saying why. Never fails the run: it only tries.
    """
    from shutil import which

    have = which("initdb") or any(Path("/usr/lib/postgresql").glob("*/bin/initdb"))
    if have or os.name == "nt" or which("apt-get") is None or os.geteuid() != 0:
        return
    cmd = ["apt-get", "install", "-y", "--no-install-recommends", "postgresql"]
    print("+", " ".join(cmd), flush=True)
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    if subprocess.run(cmd, cwd=ROOT, env=env, check=False).returncode != 0:
        print("+ apt-get update", flush=True)  # the package lists may be missing or stale
        subprocess.run(["apt-get", "update"], cwd=ROOT, env=env, check=False)
        subprocess.run(cmd, cwd=ROOT, env=env, check=False)


def test(args: list[str]) -> None:
    """Install the package with its dev tools and run format, lint, type and test checks."""
    _ensure_postgresql()
    _ensure_venv("-e", ".[plot,bag,viz,ros,pg]", "--group", "dev")
    _run(BIN / "ruff", "format", "--check", "src", "tests", "benchmarks", "tasks.py")
    _run(BIN / "ruff", "check", "src", "tests", "benchmarks", "tasks.py")
    _run(BIN / "mypy")
    _run(BIN / "python", "-m", "pytest", *args)


def main() -> int:
    """Dispatch ``demo`` or ``test``."""
    if len(sys.argv) < 2 or sys.argv[1] not in {"demo", "test"}:
        print(__doc__)
        return 2
    task = {"demo": demo, "test": test}[sys.argv[1]]
    try:
        task(sys.argv[2:])
    except subprocess.CalledProcessError as err:
        return err.returncode or 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
