"""Fixtures of the storage tests: a real PostgreSQL server for the database store."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator

import pytest

from tests.storage.pg_server import PgServer, find_pg_bin, launch, shutdown

_names = itertools.count()


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PgServer]:
    """A PostgreSQL server on 127.0.0.1 for this session (skips without the binaries)."""
    pytest.importorskip("psycopg", reason="psycopg is not installed (rolling-bonxai[pg])")
    if find_pg_bin() is None:
        pytest.skip(
            "PostgreSQL server binaries (initdb, pg_ctl) not found: apt-get install postgresql"
        )
    server, top = launch()
    try:
        yield server
    finally:
        shutdown(server, top)


@pytest.fixture
def pg_url(pg_server: PgServer) -> str:
    """The URL of a fresh map name on the test server."""
    return pg_server.url(f"t{os.getpid()}_{next(_names)}")
