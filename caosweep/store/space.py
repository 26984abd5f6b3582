"""Room left for writing: free disk space and the file-size limit, and whether an output path
can be written at all (checked before a command does any work)."""

from __future__ import annotations

import os
import resource
import shutil
import tempfile
from pathlib import Path


def _existing_dir(path: Path) -> Path:
    d = Path(path).absolute().parent
    while not d.exists() and d != d.parent:
        d = d.parent
    return d


def headroom_bytes(path: Path) -> tuple[int, str]:
    """How many bytes ``path`` may still grow by, and what limits it.

    Returns
    -------
    (int, str)
        The smaller of the free space on the disk holding ``path`` (for this user) and, when
        the process has a file-size limit (``ulimit -f``, RLIMIT_FSIZE), that limit minus
        the current size of ``path``; and ``"free disk space"`` or ``"the file-size limit
        (ulimit -f)"``.
    """
    path = Path(path)
    room, why = shutil.disk_usage(_existing_dir(path)).free, "free disk space"
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    if soft != resource.RLIM_INFINITY:
        size = path.stat().st_size if path.exists() else 0
        if soft - size < room:
            room, why = max(soft - size, 0), "the file-size limit (ulimit -f)"
    return int(room), why


def fmt_bytes(n: int) -> str:
    """``1.5 MB`` (decimal units)."""
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def _probe_dir(d: Path) -> str | None:
    """None if a file can be created in the existing folder ``d``, else why not."""
    try:
        fd, tmp = tempfile.mkstemp(dir=d, prefix=".cao-sweep-probe-")
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(tmp)
    return None


def unwritable_file(path: Path) -> str | None:
    """None if ``path`` can be created or replaced, else the reason (one phrase).

    The folder is created if missing (as the command would), then a probe file is created
    and removed in it; an existing ``path`` must be a writable file."""
    path = Path(path)
    if path.is_dir():
        return "is a directory"
    if path.exists() and not os.access(path, os.W_OK):
        return "file is not writable"
    try:
        path.absolute().parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot create its folder: {exc.strerror or exc}"
    why = _probe_dir(path.absolute().parent)
    return None if why is None else f"cannot create files in its folder: {why}"


def unwritable_dir(path: Path) -> str | None:
    """None if files can be written into the folder ``path`` (created if missing), else the
    reason (one phrase)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        return "exists and is not a directory"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot create it: {exc.strerror or exc}"
    why = _probe_dir(path)
    return None if why is None else f"cannot create files in it: {why}"
