"""cao-sweep: parameter sweeps of a two-stage cascade adaptive-optics (CAO) system.

Layers (imports point downward only): cli -> report -> sweep -> store -> engine ->
control, optics -> config.  See docs/ARCHITECTURE.md.
"""

import os as _os
import sys as _sys

__version__ = "0.1.0"


def source_digest() -> str:
    """SHA-1 (first 16 hex digits) of every ``.py`` file of the package, names included."""
    import hashlib
    from pathlib import Path

    root = Path(__file__).parent
    h = hashlib.sha1()
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _numba_cache_per_source() -> None:
    """Point numba's on-disk cache at a folder named by :func:`source_digest`.

    numba's cache (``cache=True``) is keyed by the source file of each kernel only: a
    kernel that calls (or inlines) a kernel of another file keeps its stale machine code
    after that other file changes (e.g. ``optics/detector.py`` inlines
    ``optics/lanes.py``).  One folder per state of the package's sources rules that out:
    ``$NUMBA_CACHE_DIR/<digest>``, or ``~/.cache/caosweep/numba/<digest>`` without it.
    Done at import, before numba reads its configuration; left alone if numba is already
    imported (its configuration is then fixed) or the variable already ends in the digest.
    """
    if "numba" in _sys.modules:
        return
    digest = source_digest()
    base = _os.environ.get("NUMBA_CACHE_DIR") or _os.path.join(
        _os.path.expanduser("~"), ".cache", "caosweep", "numba")
    if _os.path.basename(_os.path.normpath(base)) != digest:
        _os.environ["NUMBA_CACHE_DIR"] = _os.path.join(base, digest)


_numba_cache_per_source()


def open_sweep(path, *, images: bool = False):
    """Open a results file as an ``xarray.Dataset`` over the sweep's axes.

    A thin wrapper of :func:`caosweep.store.xarray_view.open_sweep` (see it for the
    variables and coordinates); xarray, an optional extra (``pip install
    'caosweep[xarray]'``), is imported only when this is called.

    Parameters
    ----------
    path : path-like
        A cao-sweep results file (``.h5``).
    images : bool, optional
        Also load the PSF and coronagraphic image of every cell.

    Returns
    -------
    xarray.Dataset
    """
    from caosweep.store.xarray_view import open_sweep as _open_sweep

    return _open_sweep(path, images=images)
