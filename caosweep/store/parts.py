"""Write-ahead part files: one ``<key>.npz`` per finished job beside the results file.

A part is written to a temporary file, fsynced and renamed, so it is either complete or
absent; the results file can always be rebuilt from its parts.  Parts hold plain arrays and
strings only and are read with ``allow_pickle=False``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from caosweep.atomic import atomic_write


def sidecar_path(results_path: Path, ext: str) -> Path:
    """A file or folder beside a results file: ``<stem><ext>`` for ``<stem>.h5`` (the
    default suffix, so existing sweeps resume), ``<name><ext>`` for any other suffix, so that
    ``r.h5`` and ``r.hdf5`` in one folder never share their part files or lock."""
    p = Path(results_path)
    return p.with_name((p.stem if p.suffix == ".h5" else p.name) + ext)


def parts_dir(results_path: Path) -> Path:
    """``<sweep>.parts/`` beside ``<sweep>.h5`` (:func:`sidecar_path`)."""
    return sidecar_path(results_path, ".parts")


def write_part(directory: Path, record: dict) -> Path:
    """Atomically write ``record`` (a store record) as ``<key>.npz``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    arrays = {}
    for k, v in record.items():
        if v is None:
            continue
        arrays[k] = np.asarray(v)
    path = directory / f"{record['key']}.npz"
    atomic_write(path, lambda fh: np.savez(fh, **arrays))
    return path


def read_part(path: Path) -> dict:
    """Read a part back into a record (missing arrays become None)."""
    with np.load(path, allow_pickle=False) as z:
        rec = {}
        for k in z.files:
            v = z[k]
            if v.ndim == 0:
                v = v.item()
            rec[k] = v
    from caosweep.store.hdf5 import ONCE_VECTORS, ROW_ARRAYS

    for name in (*ROW_ARRAYS, "separation_lambda_d", *ONCE_VECTORS):
        rec.setdefault(name, None)
    return rec


def list_parts(directory: Path) -> dict[str, Path]:
    """key -> path of every complete part in ``directory``."""
    d = Path(directory)
    if not d.is_dir():
        return {}
    return {p.stem: p for p in sorted(d.glob("*.npz"))}
