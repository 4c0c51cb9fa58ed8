"""One owner per chunk store: an OS lock on ``<root>/.rolling_bonxai.lock``.

A store that two processes write loses data: each one's index goes stale and each quarantines
the other's valid files as corrupt. :class:`StoreLock` takes ``fcntl.flock(LOCK_EX | LOCK_NB)``
on the lock file and holds it until :meth:`StoreLock.release` (or until the process dies: the
kernel drops the lock of a killed process, so a crash never leaves a store locked). ``flock``
locks belong to an open file, so a second ``StoreLock`` on the same root is refused inside one
process too.

The file's content (``pid``, ``host``, ``since`` and ``since_ns``, one ``key: value`` per
line) only says who holds the lock, for the error message; the lock itself is the ``flock``.
The file is never deleted (deleting a lock file races with a process about to lock it).
``flock`` is reliable on local filesystems; on NFS it depends on the server (see
``docs/storage.md``).
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from rolling_bonxai.errors import StorageError, StoreLockedError

__all__ = ["LOCK_FILE_NAME", "LockHolder", "StoreLock", "read_lock_holder"]

log = logging.getLogger(__name__)

LOCK_FILE_NAME: Final = ".rolling_bonxai.lock"
"""Name of the lock file in the store's root."""
_MAX_LOCK_FILE_BYTES: Final = 1024


@dataclass(frozen=True, slots=True)
class LockHolder:
    """Who holds (or last held) a store's lock, as its lock file says.

    Attributes:
        pid: Process id.
        host: Host name.
        since_ns: When it took the lock, wall clock ns since the Unix epoch.
    """

    pid: int
    host: str
    since_ns: int

    def describe(self) -> str:
        """E.g. ``"process 1234 on host 'robot' since 2026-12-15 08:30:00 UTC"``."""
        since = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(self.since_ns / 1e9))
        return f"process {self.pid} on host {self.host!r} since {since}"


def read_lock_holder(path: Path) -> LockHolder | None:
    """Parse a lock file's content; ``None`` if it is missing, empty or unreadable."""
    try:
        with path.open("rb") as stream:
            data = stream.read(_MAX_LOCK_FILE_BYTES)
    except OSError:
        return None
    fields: dict[str, str] = {}
    for line in data.decode("utf-8", "replace").splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields[key.strip()] = value.strip()
    try:
        return LockHolder(int(fields["pid"]), fields["host"][:100], int(fields["since_ns"]))
    except (KeyError, ValueError):
        return None


def _lock_error(root: Path, path: Path, holder: LockHolder | None) -> StoreLockedError:
    read_only = (
        "or open it read-only (FileChunkStore(root, read_only=True), as inspect and export do)"
    )
    if holder is not None and holder.pid == os.getpid() and holder.host == socket.gethostname():
        return StoreLockedError(
            f"chunk store {root} is already open in this process ({holder.describe()}; lock "
            f"file {path}): close the other FileChunkStore or RollingOccupancyMap on this "
            f"folder first, {read_only}"
        )
    who = (
        holder.describe()
        if holder is not None
        else "another process (its lock file does not say which yet)"
    )
    return StoreLockedError(
        f"chunk store {root} is in use by {who} (lock file {path}). Only one process may "
        "write a store: stop that process, choose another folder "
        f"(rolling.storage.full_save_folder_path), {read_only}"
    )


class StoreLock:
    """An exclusive, non-blocking ``flock`` on ``<root>/.rolling_bonxai.lock``.

    Args:
        root: The store folder (must exist).

    Raises:
        StoreLockedError: If another open store (this or another process) holds the lock; the
            message names the holder's pid, host and start time and what to do.
        StorageError: If the lock file cannot be opened or written (read-only folder, no
            permission), with the path and reason.
    """

    def __init__(self, root: Path) -> None:
        self._path = root / LOCK_FILE_NAME
        try:
            # Read-only descriptor: flock needs none other, and an open-for-writing file
            # would keep the filesystem from being remounted read-only.
            fd = os.open(self._path, os.O_RDONLY | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as err:
            raise _open_error(self._path, err) from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise _lock_error(root, self._path, read_lock_holder(self._path)) from None
            raise _open_error(self._path, err) from err
        self._fd: int | None = fd
        self.holder = LockHolder(os.getpid(), socket.gethostname(), time.time_ns())
        since = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.holder.since_ns / 1e9))
        text = (
            f"pid: {self.holder.pid}\nhost: {self.holder.host}\nsince: {since}\n"
            f"since_ns: {self.holder.since_ns}\n"
        ).encode()
        try:
            with self._path.open("wb") as stream:  # truncates; the flock is on the inode
                stream.write(text)
        except OSError as err:
            # The lock is held all the same; only the holder description is missing.
            log.warning("cannot record the lock holder in %s: %s", self._path, err)
        log.debug("locked %s", self._path)

    @property
    def path(self) -> Path:
        """The lock file."""
        return self._path

    @property
    def held(self) -> bool:
        """Whether this object still holds the lock."""
        return self._fd is not None

    def release(self) -> None:
        """Drop the lock (idempotent). The file stays, with the last holder's details."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        except OSError as err:  # closing the descriptor below drops it anyway
            log.debug("unlocking %s: %s", self._path, err)
        finally:
            os.close(fd)
        log.debug("unlocked %s", self._path)

    def __del__(self) -> None:
        fd = getattr(self, "_fd", None)
        if fd is not None:
            os.close(fd)


def _open_error(path: Path, err: OSError) -> StorageError:
    if err.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        reason = "read-only or not permitted"
    else:
        reason = err.strerror or type(err).__name__
    return StorageError(
        f"cannot lock the chunk store with {path}: {reason} ({err.strerror or err}); a store "
        "is written only by the process that holds this lock: check the permissions of "
        "rolling.storage.full_save_folder_path, or open the store read-only "
        "(FileChunkStore(root, read_only=True))"
    )
