"""Checks on the files the commands read and write, shared by the commands: a results file
that exists, a run in progress on it, an output file or folder that can be written (each a
one-line :class:`~caosweep.sweep.spec.SpecError`, before any work)."""

from __future__ import annotations

from pathlib import Path

from caosweep.sweep.spec import SpecError


def existing_results(path: str) -> Path:
    """``path`` as a Path if it is a cao-sweep results file; else a one-line SpecError."""
    from caosweep.store.hdf5 import has_tables

    p = Path(path)
    if not p.exists():
        raise SpecError(f"{p}: no such results file")
    try:
        ok = has_tables(p)
    except OSError:
        raise SpecError(f"{p}: cannot be opened as HDF5 (damaged? `cao-sweep run` "
                        f"rebuilds it from its parts)") from None
    if not ok:
        raise SpecError(f"{p}: not a cao-sweep results file (no /jobs, /results)")
    return p


def in_progress(path: Path) -> str | None:
    """``in progress: a run (pid .. on host ..) is writing this file``, or None."""
    from caosweep.store.lock import describe, holder

    info = holder(path)
    return None if info is None else f"in progress: a run ({describe(info)}) is writing it"


def check_writable_file(path: Path, option: str) -> None:
    """One-line SpecError if the file ``path`` cannot be created or replaced."""
    from caosweep.store.space import unwritable_file

    why = unwritable_file(path)
    if why:
        raise SpecError(f"{option} {path}: cannot write there ({why})")


def check_writable_dir(path: Path, option: str) -> None:
    """One-line SpecError if files cannot be written into the folder ``path``."""
    from caosweep.store.space import unwritable_dir

    why = unwritable_dir(path)
    if why:
        raise SpecError(f"{option} {path}: cannot write there ({why})")
