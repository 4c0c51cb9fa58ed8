"""A throwaway PostgreSQL server for the tests: initdb + pg_ctl in a temporary folder.

The server listens on 127.0.0.1 on a free port, runs as a non-root user (``postgres`` when
the tests run as root), trusts local connections (loopback only) and is stopped when the
session ends, whatever happens (``atexit`` as well as the fixture's finaliser).
"""

from __future__ import annotations

import atexit
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

_PG_BIN_DIRS = (
    "/usr/lib/postgresql/17/bin",
    "/usr/lib/postgresql/16/bin",
    "/usr/lib/postgresql/15/bin",
)


def find_pg_bin() -> Path | None:
    """The folder holding ``initdb`` and ``pg_ctl``, or None."""
    found = shutil.which("pg_ctl")
    if found and shutil.which("initdb"):
        return Path(os.path.realpath(found)).parent
    for folder in _PG_BIN_DIRS:
        if (Path(folder) / "pg_ctl").is_file() and (Path(folder) / "initdb").is_file():
            return Path(folder)
    return None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class PgServer:
    """A running test server; :meth:`stop` and :meth:`start` restart it (outage tests)."""

    bin_dir: Path
    data_dir: Path
    port: int
    user: str | None  # run the server commands as this user (when we are root)

    @property
    def base_url(self) -> str:
        """``postgresql://postgres@127.0.0.1:<port>/postgres``."""
        return f"postgresql://postgres@127.0.0.1:{self.port}/postgres"

    def url(self, map_name: str) -> str:
        """The URL of map ``map_name``."""
        return f"{self.base_url}?map={map_name}"

    def _run(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        cmd = [str(self.bin_dir / args[0]), *args[1:]]
        if self.user is not None:
            cmd = ["runuser", "-u", self.user, "--", *cmd]
        return subprocess.run(cmd, check=check, capture_output=True, text=True, timeout=120)

    def start(self) -> None:
        """Start the server and wait until it accepts connections."""
        self._run(
            "pg_ctl",
            "-D",
            str(self.data_dir),
            "-w",
            "-t",
            "60",
            "-l",
            str(self.data_dir / "server.log"),
            "-o",
            f"-p {self.port} -h 127.0.0.1 -k {self.data_dir} -F",
            "start",
        )

    def stop(self) -> None:
        """Stop the server (fast shutdown: open connections are cut)."""
        self._run("pg_ctl", "-D", str(self.data_dir), "-w", "-m", "fast", "stop", check=False)

    def running(self) -> bool:
        """Whether the server is up."""
        return self._run("pg_ctl", "-D", str(self.data_dir), "status", check=False).returncode == 0


def launch() -> tuple[PgServer, Path]:
    """initdb a new cluster in a temporary folder and start it; returns (server, folder)."""
    bin_dir = find_pg_bin()
    assert bin_dir is not None
    user: str | None = None
    top = Path(tempfile.mkdtemp(prefix="rb-pg-"))
    data = top / "data"
    if os.geteuid() == 0:
        user = "postgres"
        try:
            ids = pwd.getpwnam(user)
        except KeyError as err:
            raise RuntimeError("running as root and there is no 'postgres' user") from err
        os.chown(top, ids.pw_uid, ids.pw_gid)
    server = PgServer(bin_dir, data, _free_port(), user)
    server._run(
        "initdb", "-D", str(data), "-U", "postgres", "-A", "trust", "--no-sync", "-E", "UTF8"
    )
    with (data / "postgresql.conf").open("a", encoding="utf-8") as conf:
        conf.write("\nfsync = off\nmax_connections = 200\nlisten_addresses = '127.0.0.1'\n")
    server.start()
    atexit.register(lambda: shutdown(server, top))
    return server, top


def shutdown(server: PgServer, top: Path) -> None:
    """Stop the server (idempotent) and delete its folder."""
    if server.data_dir.is_dir():
        server.stop()
    shutil.rmtree(top, ignore_errors=True)
