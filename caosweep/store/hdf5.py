"""The one HDF5 schema of cao-sweep results: the file layout, opening for reading and writing,
and the readers and writers of /jobs and /results (the other store/ modules open files here).

Layout (schema version ``SCHEMA_VERSION``; listing in docs/ARCHITECTURE.md)::

    /                       attrs: provenance (schema_version, package_version, git_commit,
                            git_dirty, spec_text, spec_hash, root_seed, created_utc, host,
                            python, packages (JSON), sweep_name, axes (JSON list), fidelity)
    /grid/<axis>            axis values in spec order (float, or strings for "beam" and
                            "controller2")
    /jobs/<column>          one row per job of the sweep, in expansion order: key, index,
                            seed, i_<axis> (index on the axis), <axis> (value), and every
                            other job parameter as a column
    /results/<column>       one row per finished job, in completion order: key, status,
                            message, scalar metrics (wfe_nm, ...), all resizable
    /results/separation_lambda_d, /results/separation_mas    (n_sep,) contrast abscissae
    /results/contrast, /results/contrast_mean                (n_rows, n_sep)
    /results/contrast_stderr, /results/wfe_nm_stderr         standard errors of contrast and
                                                             wfe_nm (engine.stats: jackknife
                                                             over n_segments of segment_s);
                                                             absent/NaN in older files
    /results/duration_used_s                                 simulated duration of the job
                                                             [s] (sweep.target_rel_stderr:
                                                             the ladder step that met it)
    /results/psf, /results/coronagraphic_psf                 (n_rows, ny, nx), one chunk per
                                                             job, gzip-compressed
    /results/wfe_series_nm                                   (n_rows, n_frames, 3)
    /results/budget_*                                        optional output "budget"
                                                             (record_from_budget)
    /heatmaps/<metric>      N-D arrays over the axes (written by store.heatmaps)

Every array is plain numbers or fixed-length UTF-8 strings: no pickled objects.  Writers
flush after every batch; the sweep layer keeps write-ahead part files (store.parts) so a
damaged file can be rebuilt.

Reading while a run writes.  Readers open the file without HDF5's own file locking
(:func:`open_read`): with it, a reader and the run's writer would each make the other fail
with ``BlockingIOError: unable to lock file``.  The run marks every write with the file
:func:`writing_marker`; :func:`read_consistent` reads while no write is going on and checks
that none happened meanwhile (retrying if one did), so a reader sees the file between two
writes, never half of one.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import h5py
import numpy as np
import pandas as pd

from caosweep.params import UNITS

SCHEMA_VERSION = 1
#: How long :func:`read_consistent` waits for a moment between two writes [s].
READ_WAIT_S = 60.0
T = TypeVar("T")

#: Scalar result columns and their units, in the order they are written.
RESULT_SCALARS = {
    "wfe_nm": "nm", "wfe_nm_stderr": "nm", "wfe_stage1_nm": "nm", "wfe_stage2_nm": "nm",
    "wfe_turbulence_nm": "nm",
    "stage1_photons_per_subap_frame": "photons", "stage2_photons_per_subap_frame": "photons",
    "optical_gain_compensation": "", "optical_gain_mean": "",
    "contrast_40mas": "", "contrast_40mas_stderr": "", "contrast_A1": "", "contrast_A2": "",
    "contrast_A3": "", "strehl": "", "diverged_at_s": "s", "stage1_frames": "",
    "n_psf": "", "segment_s": "s", "n_segments": "", "calibration_wall_s": "s",
    "loop_wall_s": "s", "wall_s": "s", "duration_used_s": "s",
}
#: Units of the job parameters (the /grid/<axis> values and the /jobs columns; from
#: caosweep.params); "" is dimensionless (gains, fractions, indices, counts) or not a
#: quantity (keys, labels).
PARAMETER_UNITS = dict(UNITS)
#: Units of the per-job array datasets under /results.
ARRAY_UNITS = {"contrast": "", "contrast_stderr": "", "contrast_mean": "", "psf": "",
               "coronagraphic_psf": "",
               "wfe_series_nm": "nm", "budget_wfe_nm": "nm", "budget_wfe_difference_nm": "nm",
               "budget_contrast": "", "budget_annulus_contrast": "",
               "budget_decorrelation_time_s": "s", "budget_runs_wfe_nm": "nm"}
#: Dimension labels of the per-job array datasets ("row" = the /results row); the
#: separation dimension of the curves also has /results/separation_* as dimension scales.
ARRAY_DIMS = {"contrast": ("row", "separation"), "contrast_stderr": ("row", "separation"),
              "contrast_mean": ("row", "separation"),
              "psf": ("row", "y", "x"), "coronagraphic_psf": ("row", "y", "x"),
              "wfe_series_nm": ("row", "frame", "turbulence|stage1|stage2"),
              "budget_wfe_nm": ("row", "term"), "budget_wfe_difference_nm": ("row", "term"),
              "budget_contrast": ("row", "term", "separation"),
              "budget_annulus_contrast": ("row", "term", "annulus"),
              "budget_decorrelation_time_s": ("row", "term", "annulus"),
              "budget_runs_wfe_nm": ("row", "run")}
_STR = h5py.string_dtype("utf-8")

#: The error budget's terms (rows of the /results/budget_* arrays; engine.budget: the total,
#: its four terms in stacking order, the quadrature sum of the four), its loops (columns of
#: budget_runs_wfe_nm) and the annuli (columns of the per-annulus arrays).
BUDGET_TERMS = ("total", "fitting", "servo_lag", "aliasing", "noise", "quadrature_sum")
BUDGET_RUNS = ("total", "no_noise", "no_noise_no_alias")
ANNULI = ("A1", "A2", "A3")
#: The budget arrays of a budget job's row (optional output "budget"; record_from_budget).
BUDGET_ARRAYS = ("budget_wfe_nm", "budget_wfe_difference_nm", "budget_contrast",
                 "budget_annulus_contrast", "budget_decorrelation_time_s",
                 "budget_runs_wfe_nm")

#: Per-job array datasets under /results (one row per job; NaN rows where absent).
#: All but the first six are optional outputs requested by a sweep's ``outputs``.
ROW_ARRAYS = ("contrast", "contrast_stderr", "contrast_mean", "psf", "coronagraphic_psf",
              "wfe_series_nm",
              "optical_gains", "speckle_corr", "decorrelation_time_s", *BUDGET_ARRAYS)
#: Vectors written once under /results by the first record holding them (the abscissae of
#: optional outputs): name -> (units, attributes).
ONCE_VECTORS = {"speckle_lag_s": ("s", {"annuli": " ".join(ANNULI)}),
                "budget_separation_lambda_d": ("lambda/D", {})}


def open_read(path: Path) -> h5py.File:
    """Open a results file read-only without HDF5 file locking (see module docstring)."""
    return h5py.File(path, "r", locking=False)


#: How long :func:`open_write` waits for another program to close the file [s].
WRITE_WAIT_S = 30.0


def open_write(path: Path, wait_s: float | None = None) -> h5py.File:
    """Open a results file for appending, with HDF5 file locking.  Another program that has
    it open with HDF5's lock (h5py's default, HDFView...) makes the open fail; it is retried
    for ``wait_s`` (default :data:`WRITE_WAIT_S`), then an OSError says what to close."""
    deadline = time.monotonic() + (WRITE_WAIT_S if wait_s is None else wait_s)
    while True:
        try:
            return h5py.File(path, "a")
        except BlockingIOError:
            if time.monotonic() > deadline:
                raise OSError(f"{path}: another program has it open (HDF5 file lock): close "
                              f"it, or open it with h5py.File(..., locking=False)") from None
            time.sleep(0.2)


def writing_marker(path: Path) -> Path:
    """``<file>.writing``: exists exactly while a run writes to ``path`` (or after a run was
    killed during a write: the next run then rebuilds the file from its parts)."""
    path = Path(path)
    return path.with_name(path.name + ".writing")


def _file_state(path: Path):
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def read_consistent(path: Path, read: Callable[[Path], T],
                    timeout_s: float = READ_WAIT_S) -> T:
    """``read(path)`` on a state of the file between two writes of a running sweep.

    Without a live run holding the file (store.lock.holder) this is just ``read(path)``.
    With one, the read starts when no write is going on (no :func:`writing_marker`) and is
    repeated if a write began or the file changed meanwhile, or if it failed (a write
    caught half-way), until ``timeout_s``; then a last plain attempt decides.
    """
    from caosweep.store.lock import holder

    path = Path(path)
    if holder(path) is None:
        return read(path)
    marker = writing_marker(path)
    deadline = time.monotonic() + timeout_s
    delay = 0.02
    while time.monotonic() < deadline:
        before = _file_state(path)
        if before is not None and not marker.exists():
            try:
                result = read(path)
            except (OSError, KeyError, ValueError, RuntimeError):
                pass
            else:
                if not marker.exists() and _file_state(path) == before:
                    return result
        time.sleep(delay)
        delay = min(2 * delay, 0.5)
    return read(path)


def column_units(name: str) -> str:
    """Units of the /grid or /jobs dataset ``name`` ("" for ``i_<axis>`` indices and any
    column not in :data:`PARAMETER_UNITS`)."""
    return PARAMETER_UNITS.get(name, "")


def write_columns(group: h5py.Group, columns: dict[str, list]) -> None:
    """Write ``columns`` as one dataset each into ``group``, with a ``units`` attribute."""
    for name, values in columns.items():
        data, dt = _column(values)
        group.create_dataset(name, data=data, dtype=dt).attrs["units"] = column_units(name)


def rewrite_jobs(path: Path, jobs: dict[str, list]) -> None:
    """Replace the /jobs table of the results file ``path`` by ``jobs``."""
    with open_write(path) as f:
        del f["jobs"]
        write_columns(f.create_group("jobs"), jobs)


def record_from_result(key: str, result) -> dict:
    """Flatten a JobResult into the plain record the store and the part files hold."""
    rec = {"key": key, "status": result.status, "message": result.message}
    s = result.summary()
    for name in RESULT_SCALARS:
        if name.startswith("contrast_A"):
            v = result.annulus_mean_contrast.get(name[-2:], math.nan)
        else:
            v = s.get(name, getattr(result, name, math.nan))
        rec[name] = math.nan if v is None else float(v)
    rec["separation_lambda_d"] = np.asarray(result.separation_lambda_d, float)
    rec["lambda_over_d_mas"] = float(result.lambda_over_d_mas)
    for name in ("contrast", "contrast_stderr", "contrast_mean", "psf", "coronagraphic_psf",
                 "wfe_series_nm"):
        v = getattr(result, name, None)
        rec[name] = None if v is None else np.asarray(v, float)
    if s.get("stage2_optical_gain_mean") is not None:
        rec["optical_gain_mean"] = float(s["stage2_optical_gain_mean"])
    og = getattr(result, "stage2_optical_gains", None)
    rec["optical_gains"] = None if og is None else np.asarray(og, float)
    rec["speckle_corr"] = rec["decorrelation_time_s"] = rec["speckle_lag_s"] = None
    return rec


def failed_record(key: str, message: str) -> dict:
    """Record of a job that raised: status "failed", NaN metrics, the error text."""
    rec = {"key": key, "status": "failed", "message": message[:2000]}
    rec.update({name: math.nan for name in RESULT_SCALARS})
    for name in (*ROW_ARRAYS, "separation_lambda_d", *ONCE_VECTORS):
        rec[name] = None
    rec["lambda_over_d_mas"] = math.nan
    return rec


def record_from_budget(key: str, budget: dict, section: str, wall_s: float) -> dict:
    """The record of a budget job: the ``section`` ("stage1" or "cao") of the JSON-ready
    budget summary (engine.budget.Budget.summary) as plain arrays, one row per term of
    :data:`BUDGET_TERMS` (None -> NaN).  Scalars: ``wfe_nm`` and ``contrast_A1..3`` are
    the total's, ``wall_s`` the budget's wall time; the rest NaN."""
    def num(v) -> float:
        return math.nan if v is None else float(v)

    terms = budget[section]
    rec = failed_record(key, "")
    rec["status"] = "ok"
    rec["budget_wfe_nm"] = np.array([num(terms[t]["wfe_nm"]) for t in BUDGET_TERMS])
    rec["budget_wfe_difference_nm"] = np.array([num(terms[t]["wfe_difference_nm"])
                                                for t in BUDGET_TERMS])
    rec["budget_contrast"] = np.array([[num(v) for v in terms[t]["contrast"]]
                                       for t in BUDGET_TERMS])
    for name, field in (("budget_annulus_contrast", "annulus_contrast"),
                        ("budget_decorrelation_time_s", "decorrelation_time_s")):
        rec[name] = np.array([[num(terms[t][field][a]) for a in ANNULI]
                              for t in BUDGET_TERMS])
    rec["budget_runs_wfe_nm"] = np.array([num(budget["runs_wfe_nm"][section][r])
                                          for r in BUDGET_RUNS])
    rec["budget_separation_lambda_d"] = np.asarray(budget["separation_lambda_d"], float)
    rec["wfe_nm"] = rec["budget_wfe_nm"][0]
    for i, a in enumerate(ANNULI):
        rec[f"contrast_{a}"] = rec["budget_annulus_contrast"][0, i]
    rec["wall_s"] = float(wall_s)
    return rec


def _column(values):
    arr = np.asarray(values)
    if arr.dtype.kind in "USO":
        return np.asarray([str(v) for v in values], dtype=object), _STR
    return arr, arr.dtype


def create_file(path: Path, attrs: dict, grid: dict[str, list], jobs: dict[str, list]) -> None:
    """Create a results file with provenance ``attrs``, the ``grid`` axes and the ``jobs``
    table, written to a temporary name and renamed (an existing file is never half-written).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        for k, v in attrs.items():
            f.attrs[k] = v
        f.attrs["schema_version"] = SCHEMA_VERSION
        write_columns(f.create_group("grid"), grid)
        write_columns(f.create_group("jobs"), jobs)
        r = f.create_group("results")
        r.create_dataset("key", shape=(0,), maxshape=(None,), dtype=_STR, chunks=(256,))
        r.create_dataset("status", shape=(0,), maxshape=(None,), dtype=_STR, chunks=(256,))
        r.create_dataset("message", shape=(0,), maxshape=(None,), dtype=_STR, chunks=(256,))
        for name, unit in RESULT_SCALARS.items():
            d = r.create_dataset(name, shape=(0,), maxshape=(None,), dtype="f8", chunks=(256,))
            d.attrs["units"] = unit
    tmp.replace(path)


def _ensure_array_dataset(r: h5py.Group, name: str, shape: tuple, compress: bool):
    if name in r:
        return r[name]
    n = r["key"].shape[0]
    kw = {"compression": "gzip", "compression_opts": 4} if compress else {}
    d = r.create_dataset(name, shape=(n,) + shape, maxshape=(None,) + shape, dtype="f8",
                         chunks=(1,) + shape, fillvalue=np.nan, **kw)
    d.attrs["units"] = ARRAY_UNITS.get(name, "")
    for dim, label in zip(d.dims, ARRAY_DIMS.get(name, ())):
        dim.label = label
    return d


def _attach_separation_scales(r: h5py.Group) -> None:
    """Make /results/separation_* dimension scales of the curves' separation dimension."""
    for curve in ("contrast", "contrast_stderr", "contrast_mean"):
        if curve not in r:
            continue
        for name in ("separation_lambda_d", "separation_mas"):
            if name in r and r[name].shape == r[curve].shape[1:]:
                if not h5py.h5ds.is_scale(r[name].id):
                    r[name].make_scale(name)
                if not h5py.h5ds.is_attached(r[curve].id, r[name].id, 1):
                    r[curve].dims[1].attach_scale(r[name])


def append_records(path: Path, records: list[dict]) -> None:
    """Append finished-job records to /results and flush."""
    if not records:
        return
    with open_write(path) as f:
        r = f["results"]
        n0 = r["key"].shape[0]
        n1 = n0 + len(records)
        for name in ("key", "status", "message"):
            r[name].resize((n1,))
            r[name][n0:n1] = [rec[name] for rec in records]
        for name, unit in RESULT_SCALARS.items():
            if name not in r:                    # a file from before this column existed
                d = r.create_dataset(name, shape=(n0,), maxshape=(None,), dtype="f8",
                                     chunks=(256,), fillvalue=np.nan)
                d.attrs["units"] = unit
            r[name].resize((n1,))
            r[name][n0:n1] = [rec.get(name, math.nan) for rec in records]
        for rec in records:
            if rec.get("separation_lambda_d") is not None and "separation_lambda_d" not in r:
                r.create_dataset("separation_lambda_d", data=rec["separation_lambda_d"])
                r["separation_lambda_d"].attrs["units"] = "lambda/D"
                r.create_dataset("separation_mas",
                                 data=rec["separation_lambda_d"] * rec["lambda_over_d_mas"])
                r["separation_mas"].attrs["units"] = "mas"
        for name, (unit, attrs) in ONCE_VECTORS.items():
            first = next((rec[name] for rec in records if rec.get(name) is not None), None)
            if first is not None and name not in r:
                r.create_dataset(name, data=np.asarray(first, float))
                r[name].attrs.update(units=unit, **attrs)
        if "budget_terms" not in r and any(rec.get("budget_wfe_nm") is not None
                                           for rec in records):
            for name, labels in (("budget_terms", BUDGET_TERMS), ("budget_runs", BUDGET_RUNS),
                                 ("budget_annuli", ANNULI)):
                r.create_dataset(name, data=np.array(labels, dtype=object), dtype=_STR)
        for name in ROW_ARRAYS:
            shapes = {rec[name].shape for rec in records if rec.get(name) is not None}
            if name in r:
                r[name].resize((n1,) + r[name].shape[1:])
            elif shapes:
                _ensure_array_dataset(r, name, shapes.pop(), name in ("psf",
                                                                      "coronagraphic_psf"))
                r[name].resize((n1,) + r[name].shape[1:])
            if name not in r:
                continue
            d = r[name]
            for i, rec in enumerate(records):
                v = rec.get(name)
                if v is not None and v.shape == d.shape[1:]:
                    d[n0 + i] = v
                else:
                    d[n0 + i] = np.nan
        _attach_separation_scales(r)
        f.flush()


def finished_keys(path: Path) -> set[str]:
    """Keys of the jobs already in /results."""
    with open_read(path) as f:
        return {k.decode() if isinstance(k, bytes) else str(k) for k in f["results/key"][:]}


def read_attrs(path: Path) -> dict:
    with open_read(path) as f:
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}


def strings(ds: h5py.Dataset) -> np.ndarray:
    """A dataset's values, strings decoded to a ``str`` object array (other dtypes as
    stored)."""
    if ds.dtype.kind in "OS" or h5py.check_string_dtype(ds.dtype) is not None:
        return np.asarray(ds.asstr()[()], dtype=object)
    return ds[()]


def axis_names(f: h5py.File) -> list[str]:
    """The sweep's axes in spec order: the root attribute ``axes`` (JSON list), or, in a
    file without it, the names under /grid in sorted order; only names /grid holds."""
    raw = f.attrs.get("axes")
    if raw is not None:
        names = json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
    else:
        names = sorted(f["grid"]) if "grid" in f else []
    return [n for n in names if "grid" in f and n in f["grid"]]


def grid_cells(jobs: dict, axes: dict) -> tuple[np.ndarray, np.ndarray]:
    """(rows of the grid jobs, their flat cell index over ``axes``, C order).

    ``jobs``: the /jobs columns (arrays) ``key``, ``i_<axis>`` for every axis and, optionally,
    ``kind`` (rows other than "grid" are not cells; absent: every row is).  With no axes
    every grid job is the one cell 0.  Raises ValueError if a column is missing or a grid
    job's index lies outside its axis.
    """
    grid = np.ones(len(jobs["key"]), bool)
    if "kind" in jobs:
        grid = np.asarray(jobs["kind"], dtype=object) == "grid"
    rows = np.flatnonzero(grid)
    shape = tuple(len(v) for v in axes.values())
    idx = []
    for name, n in zip(axes, shape):
        col = f"i_{name}"
        if col not in jobs:
            raise ValueError(f"/jobs has no column {col} for the axis {name!r}")
        i = np.asarray(jobs[col], np.int64)[rows]
        bad = (i < 0) | (i >= n)
        if bad.any():
            raise ValueError(f"/jobs/{col}: index {int(i[bad][0])} outside the axis "
                             f"{name!r} (length {n})")
        idx.append(i)
    flat = np.ravel_multi_index(tuple(idx), shape) if idx else np.zeros(len(rows), np.int64)
    return rows, np.asarray(flat, np.int64)


def results_file_ok(path: Path) -> bool:
    """True if ``path`` opens and its /results columns are consistent (same length, no
    empty key)."""
    try:
        with open_read(path) as f:
            r = f["results"]
            n = r["key"].shape[0]
            for name in ("status", "message", *RESULT_SCALARS):
                # a scalar column newer than the file is added by its next append
                if (name in r or name in ("status", "message")) and r[name].shape[0] != n:
                    return False
            keys = r["key"][:]
            return all(len(k) > 0 for k in keys)
    except Exception:
        return False


def has_tables(path: Path) -> bool:
    """True if the HDF5 file ``path`` has the /results and /jobs groups (OSError if it is
    not HDF5); safe while a run writes it."""
    def groups(q: Path) -> bool:
        with open_read(q) as f:
            return "results" in f and "jobs" in f

    return read_consistent(path, groups)


def write_optima(path: Path, columns: dict[str, list],
                 evaluations: dict[str, list] | None = None) -> None:
    """Replace /optima by ``columns`` (mag, r0, beam, split, gain1_opt, gain2_opt: one
    entry per flux point; ``beam`` as strings; the bounded search adds rate2_opt,
    wfe_stage1_opt_nm, wfe_opt_nm, stage2_off, n_eval1, n_eval2; the analytic-seeded one
    gain1/2_analytic, analytic1/2_status (strings), n_analytic1/2, refine1/2_lo/hi) and, if
    given, the group
    /optima/evaluations by ``evaluations`` (one entry per evaluated point:
    sweep.gainsearch)."""
    with open_write(path) as f:
        if "optima" in f:
            del f["optima"]
        g = f.create_group("optima")
        for group, cols in ((g, columns), (g.create_group("evaluations")
                                           if evaluations else None, evaluations or {})):
            for name, values in cols.items():
                if name in ("beam", "key", "search") or name.endswith("_status"):
                    group.create_dataset(name, data=[str(v) for v in values], dtype=_STR)
                else:
                    group.create_dataset(name, data=values)


def read_jobs(path: Path) -> pd.DataFrame:
    with open_read(path) as f:
        return pd.DataFrame({k: strings(f["jobs"][k]) for k in f["jobs"]})


def read_table(path: Path) -> pd.DataFrame:
    """One row per job (parameters from /jobs, scalar results from /results; NaN and
    status "missing" for jobs not yet finished)."""
    jobs = read_jobs(path)
    with open_read(path) as f:
        r = f["results"]
        cols = ["key", "status", "message"] + list(RESULT_SCALARS)
        res = pd.DataFrame({k: strings(r[k]) for k in cols if k in r})
    res = res.drop_duplicates("key", keep="last")
    df = jobs.merge(res, on="key", how="left")
    df["status"] = df["status"].fillna("missing")
    df["message"] = df["message"].fillna("")
    return df


def read_array(path: Path, name: str) -> tuple[list[str], np.ndarray]:
    """(keys, array) of a per-job array dataset under /results (e.g. "contrast")."""
    with open_read(path) as f:
        keys = list(strings(f["results/key"]))
        if name not in f["results"]:
            return keys, np.zeros((len(keys), 0))
        return keys, f["results"][name][:]


def read_vector(path: Path, name: str) -> np.ndarray | None:
    with open_read(path) as f:
        return f["results"][name][:] if name in f["results"] else None
