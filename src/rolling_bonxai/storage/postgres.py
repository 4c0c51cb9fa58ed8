"""``PostgresChunkStore``: the chunks of one map in PostgreSQL tables several robots share.

URL: ``postgresql://user@host:port/dbname?map=building_a[&sslmode=verify-full&...]``. The
``map`` parameter (``[a-z0-9_]{1,48}``, default ``default``) names the map; every other
parameter goes to libpq unchanged (TLS: ``sslmode``, ``sslrootcert``, ``sslcert``,
``sslkey``, ...). The password comes from libpq's usual places (``PGPASSWORD``,
``PGPASSFILE`` / ``~/.pgpass``, ``PGSERVICE`` / ``pg_service.conf``); a URL is logged with
its password removed.

Tables of map ``m`` (created on first open, under an advisory lock)::

    rb_m_manifest    one row: the manifest text (storage/manifest.py), checked as for folders
    rb_m_chunks      (cx, cy, cz) primary key, version, data (Bonxai bytes), nbytes, crc32,
                     creation_ns, modified_ns, accessed_ns, access_count, writer, seq
    rb_m_quarantine  rows set aside (corrupt or stale), never deleted

A write is one transaction (the file store's stamp-first protocol becomes ``BEGIN ...
COMMIT``): the row is locked (``SELECT ... FOR UPDATE``), and

* if its version is the one this store loaded or last wrote (the *base*) and the base bytes
  are what is stored, the new bytes replace it (version + 1);
* otherwise another robot saved the chunk meanwhile: this robot's evidence since its base
  (per-cell log-odds deltas) is added to the stored cells and clamped
  (:func:`~rolling_bonxai.storage.merge.merge_evidence`), and the merged chunk is written.

Either way the robot's new base is what it just saved, at the new version. Robots learn of
other robots' saves by version polling (a daemon thread, every ``poll_interval_s``): the key
index (``keys``, ``contains``, ``timestamp``) follows the database, and
:meth:`PostgresChunkStore.changed_elsewhere` names chunks this robot holds that another robot
saved since. The mapping thread never talks to the database: ChunkIO's workers and the
poller do.

Each thread gets its own connection (psycopg 3). A lost connection is dropped and reopened on
the thread's next call; a failing call raises :class:`StorageError`, which ChunkIO turns
into a failed save kept in memory and retried.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from importlib import metadata
from types import TracebackType
from typing import Any, Final
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import numpy as np

from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.errors import ChunkFormatError, MissingExtraError, StorageError
from rolling_bonxai.grid.bonxai_format import decode_cells, encode_cells
from rolling_bonxai.storage.manifest import StoreManifest
from rolling_bonxai.storage.merge import merge_evidence

__all__ = ["DEFAULT_CLAMP", "MAP_NAME_RE", "PostgresChunkStore", "parse_store_url"]

log = logging.getLogger(__name__)

MAP_NAME_RE: Final = re.compile(r"^[a-z0-9_]{1,48}$")
"""Allowed map names (they become part of table names)."""
DEFAULT_CLAMP: Final = (-1_992_430, 3_476_099)
"""Log-odds clamp (scale 1e6) of the default sensor model (p = 0.12 and 0.97)."""
_CONNECT_TIMEOUT_S: Final = "5"
_REDACTED: Final = "***"
Key = tuple[int, int, int]


def _psycopg() -> Any:
    try:
        import psycopg
    except ImportError as err:
        raise MissingExtraError(
            "psycopg is not installed: install rolling-bonxai[pg] to use a postgresql:// store"
        ) from err
    return psycopg


def parse_store_url(url: str) -> tuple[str, str, str]:
    """Split a store URL into (libpq conninfo URL, map name, URL safe to log).

    Raises:
        ValueError: If the map name is not ``[a-z0-9_]{1,48}`` or the URL is not
            ``postgresql://``.
    """
    parts = urlsplit(url)
    if parts.scheme.lower() not in ("postgresql", "postgres"):
        raise ValueError(f"not a postgresql:// URL: {parts.scheme!r}")
    query = parse_qsl(parts.query, keep_blank_values=True)
    names = [v for k, v in query if k == "map"]
    libpq = [(k, v) for k, v in query if k != "map"]
    name = names[-1] if names else "default"
    if not MAP_NAME_RE.fullmatch(name):
        shown = name[:60].encode("unicode_escape").decode("ascii")
        raise ValueError(
            f"map name {shown!r} is not allowed: use 1 to 48 characters from a-z, 0-9 and _ "
            "(it becomes part of table names), e.g. ?map=building_a"
        )
    if not any(k == "connect_timeout" for k, _ in libpq):
        libpq.append(("connect_timeout", _CONNECT_TIMEOUT_S))
    conninfo = urlunsplit(parts._replace(query=urlencode(libpq)))
    netloc = parts.netloc
    if parts.password is not None:
        user_host = netloc.rsplit("@", 1)
        netloc = f"{parts.username}:{_REDACTED}@{user_host[-1]}"
    safe_query = urlencode(
        [(k, _REDACTED if k == "password" else v) for k, v in query if k != "connect_timeout"]
    )
    safe = urlunsplit(parts._replace(netloc=netloc, query=safe_query))
    return conninfo, name, safe


def _key_hash(key: Key) -> int:
    """A stable int32 of a chunk key (for the per-key advisory lock; collisions only wait)."""
    h = zlib.crc32(f"{key[0]},{key[1]},{key[2]}".encode("ascii"))
    return h - (1 << 32) if h >= (1 << 31) else h


def _writer_name() -> str:
    try:
        version = metadata.version("rolling-bonxai")
    except metadata.PackageNotFoundError:
        version = "(development)"
    return f"rolling-bonxai {version}"


class PostgresChunkStore:
    """A chunk store in PostgreSQL; several robots (processes, hosts) may share one map.

    Args:
        url: ``postgresql://user@host:port/db?map=name&...`` (see the module docstring).
        resolution: Voxel edge in metres, checked against the manifest row (or recorded);
            ``None`` with ``chunk_size=None`` checks nothing.
        chunk_size: Chunk edge in metres.
        read_only: Never write (no tables created, no access stamps, no quarantine).
        clamp: (min, max) log-odds (scale 1e6) for merges; default :data:`DEFAULT_CLAMP`.
        poll_interval_s: Seconds between version polls (other robots' saves); 0 = no poller
            (call :meth:`refresh` yourself).
        clock_ns: Wall clock, ns since the Unix epoch (manifest ``created_ns``).

    Raises:
        MissingExtraError: Without psycopg (``rolling-bonxai[pg]``).
        ValueError: For a bad map name, or only one of resolution and chunk_size.
        StorageError: If the server cannot be reached (names host and port) or refuses us.
        StoreMismatchError: If the map was made with another geometry.
    """

    def __init__(
        self,
        url: str,
        *,
        resolution: float | None = None,
        chunk_size: float | None = None,
        read_only: bool = False,
        clamp: tuple[int, int] | None = None,
        poll_interval_s: float = 1.0,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if (resolution is None) != (chunk_size is None):
            raise ValueError(
                "PostgresChunkStore needs both resolution and chunk_size (or neither), got "
                f"resolution={resolution!r}, chunk_size={chunk_size!r}"
            )
        self._pg = _psycopg()
        self._conninfo, self._name, self._safe_url = parse_store_url(url)
        parts = urlsplit(url)
        self._host = parts.hostname or "(libpq default host)"
        self._port = parts.port or "(libpq default port, 5432)"
        self._coords = (
            ChunkCoordinateSystem(resolution, chunk_size)
            if resolution is not None and chunk_size is not None
            else None
        )
        self._read_only = bool(read_only)
        self._clamp = clamp if clamp is not None else DEFAULT_CLAMP
        self._clock_ns = clock_ns
        self._writer = f"{_writer_name()} pid {os.getpid()}"
        self._lock = threading.Lock()
        self._local = threading.local()
        self._conns: list[Any] = []
        self._index: dict[Key, tuple[int, ChunkTimestamp]] = {}  # key -> (version, stamp)
        self._base: dict[Key, tuple[int, bytes, bool]] = {}  # key -> (version, bytes, exact)
        self._changed: set[Key] = set()  # see changed_elsewhere()
        # key -> (version, bytes, writes of the key when read): a read not yet taken as base
        self._candidate: dict[Key, tuple[int, bytes, int]] = {}
        self._writes: dict[Key, int] = {}  # key -> saves by this store (see adopt())
        self._seq_seen = 0
        self._bytes_written = 0
        self._bytes_read = 0
        self._quarantined = 0
        self._merges = 0
        self._foreign_updates = 0
        self._closed = False
        self._manifest: StoreManifest | None = None
        t = {
            "chunks": f"rb_{self._name}_chunks",
            "manifest": f"rb_{self._name}_manifest",
            "quarantine": f"rb_{self._name}_quarantine",
            "seq": f"rb_{self._name}_seq",
        }
        sql = self._pg.sql
        self._t = {k: sql.Identifier(v) for k, v in t.items()}
        self._seq_name = t["seq"]
        log.info("chunk store: database %s, map %r", self._safe_url, self._name)
        try:
            if not self._read_only:
                self._create_tables()
            self._manifest = self._open_manifest()
            self.refresh()
        except BaseException:
            self._close_connections()
            raise
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        if poll_interval_s > 0:
            self._poller = threading.Thread(
                target=self._poll_loop,
                args=(float(poll_interval_s),),
                name="rolling-bonxai-pg-poll",
                daemon=True,
            )
            self._poller.start()

    # ------------------------------------------------------------------ connections

    def _connect(self) -> Any:
        try:
            conn = self._pg.connect(self._conninfo, autocommit=True)
        except self._pg.OperationalError as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise StorageError(
                f"cannot reach the PostgreSQL server at host {self._host} port {self._port} "
                f"({self._safe_url}): {first}. Start the server, check the host, port and "
                "credentials (PGPASSWORD, ~/.pgpass or a service file), or map into a folder"
            ) from None
        with self._lock:
            self._conns.append(conn)
        return conn

    @contextmanager
    def _conn(self, action: str) -> Iterator[Any]:
        """This thread's connection; a failure drops it and becomes a ``StorageError``."""
        conn = getattr(self._local, "conn", None)
        if conn is None or conn.closed:
            conn = self._local.conn = self._connect()
        try:
            yield conn
        except self._pg.Error as err:
            if conn.closed or isinstance(err, self._pg.OperationalError):
                self._local.conn = None
                with self._lock:
                    if conn in self._conns:
                        self._conns.remove(conn)
                try:
                    conn.close()
                except self._pg.Error:
                    log.debug("closing a broken connection failed", exc_info=True)
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise StorageError(
                f"cannot {action} in {self._safe_url} (host {self._host} port {self._port}): "
                f"{first}"
            ) from None

    def _close_connections(self) -> None:
        with self._lock:
            conns, self._conns = self._conns, []
        for conn in conns:
            try:
                conn.close()
            except self._pg.Error:
                log.debug("closing a connection failed", exc_info=True)

    # ------------------------------------------------------------------ schema, manifest

    def _create_tables(self) -> None:
        sql = self._pg.sql
        with self._conn("create the map's tables") as conn, conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(hashtext(%s))", (self._name,))
            conn.execute(
                sql.SQL(
                    "CREATE TABLE IF NOT EXISTS {} (id int PRIMARY KEY CHECK (id = 1), "
                    "text text NOT NULL)"
                ).format(self._t["manifest"])
            )
            conn.execute(sql.SQL("CREATE SEQUENCE IF NOT EXISTS {}").format(self._t["seq"]))
            conn.execute(
                sql.SQL(
                    "CREATE TABLE IF NOT EXISTS {} (cx int NOT NULL, cy int NOT NULL, "
                    "cz int NOT NULL, version bigint NOT NULL, data bytea NOT NULL, "
                    "nbytes int NOT NULL, crc bigint NOT NULL, creation_ns bigint NOT NULL, "
                    "modified_ns bigint NOT NULL, accessed_ns bigint NOT NULL, "
                    "access_count bigint NOT NULL, writer text NOT NULL, seq bigint NOT NULL, "
                    "PRIMARY KEY (cx, cy, cz))"
                ).format(self._t["chunks"])
            )
            conn.execute(
                sql.SQL(
                    "CREATE TABLE IF NOT EXISTS {} (id bigserial PRIMARY KEY, cx int NOT NULL, "
                    "cy int NOT NULL, cz int NOT NULL, reason text NOT NULL, at_ns bigint "
                    "NOT NULL, version bigint NOT NULL, data bytea NOT NULL, crc bigint "
                    "NOT NULL)"
                ).format(self._t["quarantine"])
            )

    def _open_manifest(self) -> StoreManifest | None:
        sql = self._pg.sql
        with self._conn("read the manifest") as conn:
            exists = conn.execute("SELECT to_regclass(%s)", (f"rb_{self._name}_manifest",))
            if exists.fetchone()[0] is None:  # read-only on a map nobody created
                if self._read_only:
                    raise StorageError(
                        f"map {self._name!r} does not exist in {self._safe_url}: check ?map= "
                        "or open it writable once to create it"
                    )
                return None
            row = conn.execute(
                sql.SQL("SELECT text FROM {} WHERE id = 1").format(self._t["manifest"])
            ).fetchone()
            source = f"{self._safe_url} (map {self._name})"
            if row is None:
                if self._coords is None or self._read_only:
                    return None
                manifest = StoreManifest.for_geometry(
                    self._coords.resolution,
                    self._coords.chunk_size,
                    created_ns=self._clock_ns(),
                    created_by=_writer_name(),
                )
                conn.execute(
                    sql.SQL(
                        "INSERT INTO {} (id, text) VALUES (1, %s) ON CONFLICT DO NOTHING"
                    ).format(self._t["manifest"]),
                    (manifest.to_text(),),
                )
                row = conn.execute(
                    sql.SQL("SELECT text FROM {} WHERE id = 1").format(self._t["manifest"])
                ).fetchone()
                log.info("map %r: new manifest written to %s", self._name, self._safe_url)
        stored = StoreManifest.from_text(str(row[0]), source=source)
        if self._coords is not None:
            try:
                stored.check(self._coords.resolution, self._coords.chunk_size, store=source)
            except StorageError as err:
                err.add_note("for a database store: use another ?map= name for the new geometry")
                raise
        return stored

    # ------------------------------------------------------------------ properties

    def close(self) -> None:
        """Stop the poller and close every connection (idempotent)."""
        if self._closed:
            return
        self._closed = True
        stop = getattr(self, "_stop", None)
        if stop is not None:
            stop.set()
        poller = getattr(self, "_poller", None)
        if poller is not None and poller is not threading.current_thread():
            poller.join(timeout=10.0)
        self._close_connections()

    def __enter__(self) -> PostgresChunkStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def location(self) -> str:
        """The URL without its password."""
        return self._safe_url

    @property
    def map_name(self) -> str:
        """The map's name (``?map=``)."""
        return self._name

    @property
    def read_only(self) -> bool:
        """Whether writes are refused."""
        return self._read_only

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    @property
    def manifest(self) -> StoreManifest | None:
        """The map's manifest row, or None for a map without one opened without a geometry."""
        return self._manifest

    @property
    def bytes_written(self) -> int:
        """Chunk bytes written by this store."""
        return self._bytes_written

    @property
    def bytes_read(self) -> int:
        """Chunk bytes read by this store."""
        return self._bytes_read

    @property
    def quarantined_count(self) -> int:
        """Chunks set aside by this store."""
        return self._quarantined

    @property
    def merges(self) -> int:
        """Saves that found another robot's newer version and merged into it."""
        return self._merges

    @property
    def foreign_updates(self) -> int:
        """Chunk versions written by other robots seen by the poller."""
        return self._foreign_updates

    def describe_key(self, key: Key) -> str:
        """``"<table> chunk (x, y, z)"`` for messages."""
        return f"{self._safe_url} table rb_{self._name}_chunks chunk {tuple(key)}"

    def keys(self) -> frozenset[Key]:
        """Keys of every chunk, as of the last poll or own write (no database access)."""
        with self._lock:
            return frozenset(self._index)

    def contains(self, key: Key) -> bool:
        """Whether ``key`` has a row, as of the last poll or own write."""
        with self._lock:
            return key in self._index

    def contains_many(self, keys: Iterable[Key]) -> list[bool]:
        """``contains`` of each key, in order, under one lock."""
        with self._lock:
            index = self._index
            return [key in index for key in keys]

    def timestamp(self, key: Key) -> ChunkTimestamp | None:
        """The chunk's stamps, as of the last poll or own write."""
        with self._lock:
            entry = self._index.get(key)
        return None if entry is None else entry[1]

    def version(self, key: Key) -> int | None:
        """The chunk's version in the index (0 = none), as of the last poll or own write."""
        with self._lock:
            entry = self._index.get(key)
        return None if entry is None else entry[0]

    def changed_elsewhere(self) -> frozenset[Key]:
        """Keys whose stored version holds evidence this robot lacks (no database access).

        Another robot saved them since this robot's base (seen by the poller), or this
        robot's last save of them merged with another robot's version.
        """
        with self._lock:
            return frozenset(self._changed)

    def adopt(self, key: Key) -> bool:
        """Take the chunk's last read as this robot's base: the map now holds those cells.

        Called by the map when it puts a loaded chunk into memory. Refused (False) when this
        store saved the key after that read: the read is older than what the map holds, so
        the map must not use it either. True when there is nothing to adopt.
        """
        k: Key = (int(key[0]), int(key[1]), int(key[2]))
        with self._lock:
            candidate = self._candidate.pop(k, None)
            if candidate is None:
                return True
            version, data, writes = candidate
            if writes != self._writes.get(k, 0):
                return False
            self._base[k] = (version, data, True)
            if self._index.get(k, (0,))[0] <= version:
                self._changed.discard(k)
            return True

    def forget(self, key: Key) -> None:
        """Drop the remembered base of ``key`` (its next save merges against empty)."""
        with self._lock:
            self._base.pop(key, None)
            self._changed.discard(key)

    # ------------------------------------------------------------------ polling

    def refresh(self) -> int:
        """Read every row changed since the last refresh into the index.

        Returns:
            How many rows changed.

        Raises:
            StorageError: If the database cannot be read.
        """
        sql = self._pg.sql
        with self._conn("poll chunk versions") as conn:
            if (
                conn.execute("SELECT to_regclass(%s)", (f"rb_{self._name}_chunks",)).fetchone()[0]
                is None
            ):
                return 0
            rows = conn.execute(
                sql.SQL(
                    "SELECT cx, cy, cz, version, creation_ns, modified_ns, accessed_ns, "
                    "access_count, writer, seq FROM {} WHERE seq > %s"
                ).format(self._t["chunks"]),
                (self._seq_seen,),
            ).fetchall()
        with self._lock:
            for cx, cy, cz, version, c_ns, m_ns, a_ns, count, writer, seq in rows:
                key = (int(cx), int(cy), int(cz))
                old = self._index.get(key)
                if writer != self._writer and (old is None or old[0] < version):
                    self._foreign_updates += 1 if self._seq_seen else 0
                self._index[key] = (int(version), ChunkTimestamp(c_ns, m_ns, a_ns, count))
                base = self._base.get(key)
                if base is not None and base[0] < int(version):
                    self._changed.add(key)
                self._seq_seen = max(self._seq_seen, int(seq))
        return len(rows)

    def _poll_loop(self, interval_s: float) -> None:
        while not self._stop.wait(interval_s):
            try:
                self.refresh()
            except StorageError as err:
                log.debug("version poll failed: %s", err)
            except Exception:  # the poller must not die silently on a bug
                log.exception("version poll crashed")

    # ------------------------------------------------------------------ operations

    def _check_writable(self, action: str) -> None:
        if self._read_only:
            raise StorageError(f"cannot {action} in {self._safe_url}: the store is read-only")
        if self._closed:
            raise StorageError(f"cannot {action} in {self._safe_url}: the store is closed")

    def read(self, key: Key, now_ns: int) -> bytes:
        """The chunk's bytes, checked against their crc32; records the access (one statement).

        Raises:
            KeyError: If there is no row for ``key``.
            ChunkFormatError: If the bytes do not match their crc32.
            StorageError: If the database cannot be read.
        """
        sql = self._pg.sql
        k: Key = (int(key[0]), int(key[1]), int(key[2]))
        with self._conn("read a chunk") as conn:
            if self._read_only or self._closed:
                query = sql.SQL(
                    "SELECT data, crc, version, creation_ns, modified_ns, accessed_ns, "
                    "access_count FROM {} WHERE cx = %s AND cy = %s AND cz = %s"
                ).format(self._t["chunks"])
                row = conn.execute(query, k).fetchone()
            else:
                query = sql.SQL(
                    "UPDATE {} SET accessed_ns = %s, access_count = access_count + 1 "
                    "WHERE cx = %s AND cy = %s AND cz = %s RETURNING data, crc, version, "
                    "creation_ns, modified_ns, accessed_ns, access_count"
                ).format(self._t["chunks"])
                row = conn.execute(query, (int(now_ns), *k)).fetchone()
        if row is None:
            with self._lock:
                self._index.pop(k, None)
            raise KeyError(key)
        data = bytes(row[0])
        if zlib.crc32(data) != int(row[1]):
            raise ChunkFormatError(
                f"{self.describe_key(k)}: checksum mismatch: expected crc32 {int(row[1]):#010x}, "
                f"got {zlib.crc32(data):#010x} ({len(data)} bytes)"
            )
        version = int(row[2])
        with self._lock:
            self._bytes_read += len(data)
            if not self._read_only:
                self._candidate[k] = (version, data, self._writes.get(k, 0))
            self._index[k] = (version, ChunkTimestamp(*(int(v) for v in row[3:7])))
        return data

    def write(
        self, key: Key, data: bytes, now_ns: int, *, overwrite: bool = False
    ) -> ChunkTimestamp:
        """Save a chunk in one transaction, merging if another robot saved it since our base.

        Args:
            key: Chunk coordinate (x, y, z).
            data: The chunk's Bonxai bytes.
            now_ns: Wall clock, ns since the Unix epoch (``modified_ns``).
            overwrite: Store ``data`` as it is, never merging (``store copy --replace``).

        Raises:
            StorageError: If the database cannot be written (nothing changed), or the store
                is read-only or closed.
        """
        self._check_writable("write a chunk")
        sql = self._pg.sql
        k: Key = (int(key[0]), int(key[1]), int(key[2]))
        mine = bytes(data)
        with self._lock:
            base = self._base.get(k)
        base_version = base[0] if base is not None else 0
        with self._conn("write a chunk") as conn, conn.transaction():
            # Serializes writers of this key, including two first inserts (no row to lock).
            conn.execute(
                "SELECT pg_advisory_xact_lock(hashtext(%s), %s)", (self._name, _key_hash(k))
            )
            row = conn.execute(
                sql.SQL(
                    "SELECT version, data, creation_ns, accessed_ns, access_count FROM {} "
                    "WHERE cx = %s AND cy = %s AND cz = %s FOR UPDATE"
                ).format(self._t["chunks"]),
                k,
            ).fetchone()
            current_version = int(row[0]) if row is not None else 0
            exact = base is None or base[2]
            merged = False
            payload = mine
            if not overwrite and row is not None and (current_version != base_version or not exact):
                payload = self._merge(k, base[1] if base is not None else None, mine, bytes(row[1]))
                merged = True
            seq = conn.execute("SELECT nextval(%s)", (self._seq_name,)).fetchone()[0]
            crc = zlib.crc32(payload)
            if row is None:
                stamp = ChunkTimestamp(int(now_ns), int(now_ns), int(now_ns), 0)
                conn.execute(
                    sql.SQL(
                        "INSERT INTO {} (cx, cy, cz, version, data, nbytes, crc, creation_ns, "
                        "modified_ns, accessed_ns, access_count, writer, seq) VALUES "
                        "(%s, %s, %s, 1, %s, %s, %s, %s, %s, %s, 0, %s, %s)"
                    ).format(self._t["chunks"]),
                    (*k, payload, len(payload), crc, now_ns, now_ns, now_ns, self._writer, seq),
                )
            else:
                stamp = ChunkTimestamp(int(row[2]), int(now_ns), int(row[3]), int(row[4]))
                conn.execute(
                    sql.SQL(
                        "UPDATE {} SET version = %s, data = %s, nbytes = %s, crc = %s, "
                        "modified_ns = %s, writer = %s, seq = %s "
                        "WHERE cx = %s AND cy = %s AND cz = %s"
                    ).format(self._t["chunks"]),
                    (
                        current_version + 1,
                        payload,
                        len(payload),
                        crc,
                        now_ns,
                        self._writer,
                        seq,
                        *k,
                    ),
                )
        new_version = current_version + 1
        with self._lock:
            self._bytes_written += len(payload)
            self._merges += merged
            # What this robot holds is ``mine``; the stored row is the merge when it differs.
            self._base[k] = (new_version, mine, not merged)
            self._writes[k] = self._writes.get(k, 0) + 1
            if merged:
                self._changed.add(k)
            else:
                self._changed.discard(k)
            self._index[k] = (new_version, stamp)
        if merged:
            log.info(
                "chunk %s: another robot saved version %d since ours (%d); merged our evidence "
                "into it as version %d",
                k,
                current_version,
                base_version,
                new_version,
            )
        return stamp

    def _merge(self, key: Key, base: bytes | None, mine: bytes, current: bytes) -> bytes:
        """``current + (mine - base)`` clamped, as Bonxai bytes."""
        where = self.describe_key(key)
        m = decode_cells(mine, source=f"{where} (this robot's snapshot)")
        c = decode_cells(current, source=where)
        if base is not None:
            b = decode_cells(base, source=f"{where} (this robot's base)")
            b_cells = (b.voxels, b.logodds)
        else:
            b_cells = (np.zeros((0, 3), np.int32), np.zeros(0, np.int32))
        vox, lo = merge_evidence(b_cells, (m.voxels, m.logodds), (c.voxels, c.logodds), self._clamp)
        return encode_cells(vox, lo, m.resolution)

    def quarantine(self, key: Key, reason: str, now_ns: int) -> str:
        """Move the chunk's row into ``rb_<map>_quarantine`` (one transaction).

        Returns:
            ``"<quarantine table> id <n>"``.

        Raises:
            KeyError: If there is no row for ``key``.
            StorageError: If the database cannot be written.
        """
        self._check_writable("quarantine a chunk")
        sql = self._pg.sql
        k: Key = (int(key[0]), int(key[1]), int(key[2]))
        label = re.sub(r"[^A-Za-z0-9_-]+", "_", str(reason)).strip("_") or "unspecified"
        with self._conn("quarantine a chunk") as conn, conn.transaction():
            row = conn.execute(
                sql.SQL(
                    "WITH moved AS (DELETE FROM {} WHERE cx = %s AND cy = %s AND cz = %s "
                    "RETURNING cx, cy, cz, version, data, crc) INSERT INTO {} (cx, cy, cz, "
                    "reason, at_ns, version, data, crc) SELECT cx, cy, cz, %s, %s, version, "
                    "data, crc FROM moved RETURNING id"
                ).format(self._t["chunks"], self._t["quarantine"]),
                (*k, label, int(now_ns)),
            ).fetchone()
        with self._lock:
            self._index.pop(k, None)
            self._base.pop(k, None)
            self._changed.discard(k)
        if row is None:
            raise KeyError(key)
        with self._lock:
            self._quarantined += 1
        where = f"table rb_{self._name}_quarantine id {int(row[0])}"
        log.warning("quarantined chunk %s (%s) to %s", k, reason, where)
        return where
