"""The lock of a results file: one ``cao-sweep run`` at a time writes ``<sweep>.h5`` and its
``<sweep>.parts/`` folder.

The lock is the file ``<sweep>.lock`` beside them (named by the stem, as the parts folder is,
so two results files sharing one parts folder share one lock), held with an exclusive
``flock`` for the whole run and holding the holder's pid, host and start time as JSON.  The
kernel releases a ``flock`` when its holder dies, however it dies; a lock file left behind by
a killed run is therefore stale exactly when it can be locked, and is taken over (with a note
naming the dead holder).  Readers never lock: :func:`holder` only reads the file, so that
``status``, ``export`` and ``report`` can say a run is in progress without ever blocking a
run from starting.  On a filesystem without ``flock`` the holder's pid decides (alive on this
host: held).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from caosweep.store.parts import sidecar_path


class LockHeld(Exception):
    """Another run holds the results file (one-line message naming it and the holder)."""


def lock_path(results_path: Path) -> Path:
    """``<sweep>.lock`` beside ``<sweep>.h5`` (and ``<sweep>.parts/``;
    :func:`caosweep.store.parts.sidecar_path`)."""
    return sidecar_path(results_path, ".lock")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _parse(text: str) -> dict | None:
    try:
        info = json.loads(text)
    except json.JSONDecodeError:
        return None
    return info if isinstance(info, dict) and isinstance(info.get("pid"), int) else None


def _read_info(path: Path) -> dict | None:
    try:
        return _parse(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError):
        return None


def holder(results_path: Path) -> dict | None:
    """The run holding the lock of ``results_path`` (pid, host, started_utc), or None.

    Reads the lock file only (never locks it).  A holder on this host counts if its pid is
    alive; one on another host always counts (it cannot be checked from here)."""
    info = _read_info(lock_path(results_path))
    if info is None:
        return None
    if info.get("host") == socket.gethostname() and not _alive(info["pid"]):
        return None
    return info


def describe(info: dict | None) -> str:
    """``pid 123 on host h, since 2026-01-01T00:00:00Z`` (or ``an unknown process``)."""
    if not info:
        return "an unknown process"
    return (f"pid {info.get('pid')} on host {info.get('host')}"
            + (f", since {info['started_utc']}" if info.get("started_utc") else ""))


class ResultsLock:
    """The exclusive lock of one results file (see module docstring)."""

    def __init__(self, results_path: Path):
        self.results = Path(results_path)
        self.path = lock_path(self.results)
        self.fd: int | None = None

    def _held_error(self) -> LockHeld:
        info = None
        for _ in range(20):             # the holder writes its details right after locking
            info = _read_info(self.path)
            if info:
                break
            time.sleep(0.05)
        return LockHeld(f"{self.results}: in use by another cao-sweep run ({describe(info)}; "
                        f"lock {self.path.name}); wait until it ends, or write elsewhere "
                        f"with --out")

    def _open_locked(self) -> int:
        """An fd of the lock file with the flock taken (raises LockHeld if held)."""
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise self._held_error() from None
            except OSError as exc:      # no flock on this filesystem: the pid decides
                if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS,
                                     errno.EINVAL):
                    os.close(fd)
                    raise
                if holder(self.results) is not None:
                    os.close(fd)
                    raise self._held_error() from None
                return fd
            # a run that ended may have removed the file between our open and flock
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                return fd
            os.close(fd)

    def acquire(self) -> str | None:
        """Take the lock; return a note if a stale lock (dead holder) was taken over.

        Raises
        ------
        LockHeld
            If another live run holds it.
        OSError
            If the lock file cannot be created (unwritable folder).
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = self._open_locked()
        old = _parse(os.pread(fd, 4096, 0).decode("utf-8", "replace"))
        mine = {"pid": os.getpid(), "host": socket.gethostname(),
                "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "command": " ".join(sys.argv)[:500]}
        data = json.dumps(mine).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        os.fsync(fd)
        self.fd = fd
        if old and old.get("pid") != os.getpid():
            return (f"{self.results}: took over the lock of a run that is no longer running "
                    f"({describe(old)})")
        return None

    def release(self) -> None:
        """Remove the lock file and release the lock."""
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            self.path.unlink()
        os.close(self.fd)
        self.fd = None


@contextlib.contextmanager
def results_lock(results_path: Path) -> Iterator[str | None]:
    """Hold the lock of ``results_path`` for the ``with`` block; yields the stale-lock note
    (or None)."""
    lock = ResultsLock(results_path)
    note = lock.acquire()
    try:
        yield note
    finally:
        lock.release()
