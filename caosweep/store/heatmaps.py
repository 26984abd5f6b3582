"""Heatmap tables: the sweep's scalar metrics as N-D arrays over its axes (``/heatmaps``).

Rebuilt from ``/grid``, ``/jobs``, ``/results`` and ``/optima`` by :func:`write_heatmaps`
(the sweep executor calls it after appended records, at most every
``sweep.executor.HEATMAPS_INTERVAL_S``, and at the end of every phase, so the tables of a
finished file match its results).  Layout::

    /heatmaps               attrs: axes (JSON list, spec order), metrics (JSON list),
                            codes (JSON), n_jobs, n_results, source_signature, version
    /heatmaps/<metric>      float64, shape (len(axis_1), ..., len(axis_n)), attrs units,
                            long_name, source; dimension i is labelled with its axis name
                            and has the dimension scale /grid/<axis_i> attached
    /heatmaps/contrast      the same plus a trailing separation dimension whose scales
    /heatmaps/contrast_mean are /results/separation_lambda_d and /results/separation_mas
    /heatmaps/status        int8 job status per cell, codes in its ``codes`` attribute

Only grid jobs (``kind == "grid"``) fill cells; their ``/jobs/i_<axis>`` columns give the
cell.  A metric is NaN where the cell's job is missing (not in ``/jobs`` or not finished),
failed or diverged.  Status codes (:data:`STATUS_CODES`): 0 ok, 1 diverged, 2 failed (any
other non-ok status counts as failed), -1 missing.  ``gain1_opt`` / ``gain2_opt`` are the
individual optimum gains of the cell's flux point (magnitude, r0, beam, split) from
``/optima``; they exist only in sweeps that searched them, and do not depend on the cell's
own job.

Heatmaps of a file that has none (or stale ones, e.g. a file being written by a running
sweep) are computed in memory by the readers, read-only: :func:`read_heatmaps` and
:func:`read_heatmap` always return tables matching the file's current results.

This module also holds the small read-only accessors the report needs (:func:`inventory`,
:func:`read_rows`, :func:`read_optima`, :func:`read_group`), so that the report never opens
an HDF5 file itself.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pandas as pd

from caosweep.params import FLUX_POINT
from caosweep.store.hdf5 import axis_names, grid_cells, open_read, open_write, strings

HEATMAPS_VERSION = 1

#: Job status -> integer code of ``/heatmaps/status``.
STATUS_CODES = {"missing": -1, "ok": 0, "diverged": 1, "failed": 2}

#: Scalar metrics: name -> (units, long name); each is the /results column of that name.
METRICS: dict[str, tuple[str, str]] = {
    "wfe_nm": ("nm", "residual WFE after the last active stage (RMS)"),
    "wfe_nm_stderr": ("nm", "standard error of wfe_nm (jackknife over segments)"),
    "wfe_stage1_nm": ("nm", "residual WFE after stage 1 (RMS)"),
    "wfe_stage2_nm": ("nm", "residual WFE after stage 2 (RMS)"),
    "wfe_turbulence_nm": ("nm", "uncorrected turbulence WFE (RMS)"),
    "stage1_photons_per_subap_frame": ("photons/subaperture/frame",
                                       "stage-1 WFS photons per subaperture per frame"),
    "stage2_photons_per_subap_frame": ("photons/subaperture/frame",
                                       "stage-2 WFS photons per subaperture per frame"),
    "contrast_40mas": ("1", "raw contrast at 40 mas"),
    "contrast_40mas_stderr": ("1", "standard error of contrast_40mas (jackknife)"),
    "contrast_A1": ("1", "mean raw contrast in annulus A1 (2-5 lambda/D)"),
    "contrast_A2": ("1", "mean raw contrast in annulus A2 (5-8 lambda/D)"),
    "contrast_A3": ("1", "mean raw contrast in annulus A3 (12-15 lambda/D)"),
    "strehl": ("1", "long-exposure Strehl ratio at the science wavelength"),
}

#: Optimum gains from /optima: heatmap name -> (/optima column, long name).
OPTIMA = {"gain1_opt": ("gain1_opt", "individual optimum stage-1 gain of the flux point"),
          "gain2_opt": ("gain2_opt", "individual optimum stage-2 gain of the flux point"),
          "rate2_opt": ("rate2_opt", "stage-2 frame rate [Hz] of the optimum (rate_search2)")}

#: Curves with a trailing separation dimension: name -> long name.
CURVES = {"contrast": "raw contrast (annulus standard deviation / PSF peak)",
          "contrast_mean": "mean coronagraphic intensity in the annulus / PSF peak",
          "contrast_stderr": "standard error of contrast (jackknife over segments)"}


@dataclass(frozen=True)
class HeatmapSet:
    """All heatmaps of one sweep.

    Attributes
    ----------
    axes : dict of str to numpy.ndarray
        Axis name -> values, in the spec's order (the array dimensions).
    status : numpy.ndarray
        int8 status code per cell (:data:`STATUS_CODES`).
    maps : dict of str to numpy.ndarray
        Metric name -> float array of the axes' shape (curves have a trailing separation
        dimension).
    units : dict of str to str
        Metric name -> units ("1" for dimensionless).
    separation_lambda_d, separation_mas : numpy.ndarray or None
        Abscissae of the curves' trailing dimension (None when no job has a curve).
    """

    axes: dict
    status: np.ndarray
    maps: dict
    units: dict
    separation_lambda_d: np.ndarray | None = None
    separation_mas: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(v) for v in self.axes.values())

    def counts(self) -> dict[str, int]:
        """Number of cells per status name."""
        return {name: int((self.status == code).sum()) for name, code in STATUS_CODES.items()}


# ---------------------------------------------------------------------------------------
# pure construction
# ---------------------------------------------------------------------------------------
def _flux_key(mag, r0, beam, split) -> tuple:
    return (round(float(mag), 9), round(float(r0), 9), str(beam), round(float(split), 9))


def build_heatmaps(axes: dict, jobs: dict, results: dict, curves: dict | None = None,
                   optima: dict | None = None, separation_lambda_d=None,
                   separation_mas=None) -> HeatmapSet:
    """Arrange per-job results on the sweep's grid (pure: plain arrays in, arrays out).

    Parameters
    ----------
    axes : dict of str to sequence
        Axis name -> values, in spec order.
    jobs : dict of str to numpy.ndarray
        The /jobs columns: at least ``key`` and ``i_<axis>`` for every axis; ``kind``
        (rows other than "grid" are ignored; absent = all grid), and ``mag``, ``r0``,
        ``beam``, ``split`` when ``optima`` is given.
    results : dict of str to numpy.ndarray
        The /results columns ``key``, ``status`` and any of :data:`METRICS`, one entry per
        finished job (a key repeated later replaces the earlier row).
    curves : dict of str to numpy.ndarray, optional
        Name -> (n_results, n_sep) arrays aligned with ``results`` rows.
    optima : dict of str to numpy.ndarray, optional
        The /optima columns mag, r0, beam, split, gain1_opt, gain2_opt.
    separation_lambda_d, separation_mas : array_like, optional
        Abscissae of the curves.

    Returns
    -------
    HeatmapSet
    """
    axes = {name: np.asarray(values) for name, values in axes.items()}
    shape = tuple(len(v) for v in axes.values())
    size = int(np.prod(shape, dtype=np.int64))
    keys = np.asarray(jobs["key"], dtype=object)
    rows, cells = grid_cells(jobs, axes)

    row_of = {str(k): i for i, k in enumerate(np.asarray(results["key"], dtype=object))}
    res_status = np.asarray(results["status"], dtype=object)
    job_row = np.array([row_of.get(str(keys[j]), -1) for j in rows], np.int64)

    status = np.full(size, STATUS_CODES["missing"], np.int8)
    done = job_row >= 0
    codes = np.array([STATUS_CODES.get(str(s), STATUS_CODES["failed"])
                      for s in res_status[job_row[done]]], np.int8)
    status[cells[done]] = codes
    ok = np.zeros(len(rows), bool)
    ok[done] = codes == STATUS_CODES["ok"]

    maps: dict[str, np.ndarray] = {}
    units: dict[str, str] = {}
    for name, (unit, _) in METRICS.items():
        if name not in results:
            continue
        values = np.asarray(results[name], float)
        out = np.full(size, np.nan)
        out[cells[ok]] = values[job_row[ok]]
        maps[name] = out.reshape(shape)
        units[name] = unit
    if optima is not None and len(optima.get("mag", ())):
        lookup = {_flux_key(*p): i for i, p in enumerate(zip(
            *(optima[c] for c in FLUX_POINT)))}
        where = np.array([lookup.get(_flux_key(*(jobs[c][j] for c in FLUX_POINT)), -1)
                          for j in rows], np.int64)
        hit = where >= 0
        for name, (col, _) in OPTIMA.items():
            if col not in optima:                 # rate2_opt: bounded / rate searches only
                continue
            out = np.full(size, np.nan)
            out[cells[hit]] = np.asarray(optima[col], float)[where[hit]]
            maps[name] = out.reshape(shape)
            units[name] = "Hz" if name == "rate2_opt" else "1"
    for name, values in (curves or {}).items():
        values = np.asarray(values, float)
        if values.ndim != 2 or values.shape[0] != len(res_status) or values.shape[1] == 0:
            continue
        out = np.full((size, values.shape[1]), np.nan)
        out[cells[ok]] = values[job_row[ok]]
        maps[name] = out.reshape(shape + (values.shape[1],))
        units[name] = "1"
    sep_l = None if separation_lambda_d is None else np.asarray(separation_lambda_d, float)
    sep_m = None if separation_mas is None else np.asarray(separation_mas, float)
    return HeatmapSet(axes=axes, status=status.reshape(shape), maps=maps, units=units,
                      separation_lambda_d=sep_l, separation_mas=sep_m)


# ---------------------------------------------------------------------------------------
# reading the inputs
# ---------------------------------------------------------------------------------------
def _signature(f: h5py.File) -> str:
    """Cheap fingerprint of what the heatmaps are built from."""
    h = hashlib.sha1()
    for name in ("key", "kind"):
        if name in f["jobs"]:
            h.update("|".join(map(str, strings(f["jobs"][name]))).encode())
    r = f["results"]
    n = r["key"].shape[0]
    h.update(f"results:{n}".encode())
    if n:
        h.update(str(strings(r["key"])[-1]).encode())
    if "optima" in f:
        for name in sorted(f["optima"]):
            if not isinstance(f["optima"][name], h5py.Dataset):
                continue
            h.update(np.ascontiguousarray(strings(f["optima"][name])).astype(str).tobytes())
    return h.hexdigest()


def _compute(f: h5py.File) -> HeatmapSet:
    names = axis_names(f)
    axes = {n: strings(f["grid"][n]) for n in names}
    j = f["jobs"]
    jobs = {c: strings(j[c]) for c in ("key", "kind", *FLUX_POINT) if c in j}
    for n in names:
        if f"i_{n}" in j:
            jobs[f"i_{n}"] = j[f"i_{n}"][()]
    r = f["results"]
    results = {"key": strings(r["key"]), "status": strings(r["status"])}
    for name in METRICS:
        if name in r:
            results[name] = r[name][()]
    curves = {name: r[name][()] for name in CURVES if name in r}
    optima = None
    if "optima" in f:
        optima = {c: strings(f["optima"][c]) for c in f["optima"]
                  if isinstance(f["optima"][c], h5py.Dataset)}
    sep_l = r["separation_lambda_d"][()] if "separation_lambda_d" in r else None
    sep_m = r["separation_mas"][()] if "separation_mas" in r else None
    return build_heatmaps(axes, jobs, results, curves, optima, sep_l, sep_m)


def compute_heatmaps(path: Path) -> HeatmapSet:
    """Heatmaps of the results file ``path``, computed from its tables (read-only)."""
    with open_read(path) as f:
        return _compute(f)


# ---------------------------------------------------------------------------------------
# writing /heatmaps
# ---------------------------------------------------------------------------------------
def _detach_all(ds: h5py.Dataset) -> None:
    for dim in ds.dims:
        for scale in list(dim.values()):
            dim.detach_scale(scale)


def _set_attr(obj, name: str, value) -> None:
    """Write an attribute only if it changed: steady-state rewrites then touch no string
    attributes (which live in the file's global heap), only numbers and fixed-size data."""
    old = obj.attrs.get(name)
    if isinstance(old, bytes):
        old = old.decode()
    if old is None or old != value:
        obj.attrs[name] = value


def _stored_signature(g: h5py.Group) -> str:
    v = g.attrs.get("source_signature")
    return v.decode() if isinstance(v, bytes) else str(v)


def _put(g: h5py.Group, name: str, data: np.ndarray, scales: list[list[h5py.Dataset]],
         labels: list[str], attrs: dict) -> None:
    """Write ``data`` as g[name], in place when the shape is unchanged (no file growth)."""
    if name in g and (g[name].shape != data.shape or g[name].dtype != data.dtype):
        _detach_all(g[name])
        del g[name]
    fresh = name not in g
    if fresh:
        ds = g.create_dataset(name, data=data)
    else:
        ds = g[name]
        ds[...] = data
    for k, v in attrs.items():
        _set_attr(ds, k, v)
    if fresh:
        for dim, (label, dim_scales) in enumerate(zip(labels, scales)):
            ds.dims[dim].label = label
            for scale in dim_scales:
                ds.dims[dim].attach_scale(scale)


def _as_scale(ds: h5py.Dataset, name: str) -> h5py.Dataset:
    if not h5py.h5ds.is_scale(ds.id):
        ds.make_scale(name)
    return ds


def write_heatmaps(path: Path) -> None:
    """Rewrite ``/heatmaps`` of the results file ``path`` from its /jobs and /results.

    Cheap (reads the scalar columns and the contrast curves, never the images) and
    idempotent; datasets are overwritten in place, so repeated calls do not grow the file.
    Does nothing when the tables it would write are already current.
    """
    with open_write(path) as f:
        sig = _signature(f)
        if "heatmaps" in f and _stored_signature(f["heatmaps"]) == sig \
                and f["heatmaps"].attrs.get("version") == HEATMAPS_VERSION:
            return
        hm = _compute(f)
        g = f.require_group("heatmaps")
        names = list(hm.axes)
        axis_scales = [[_as_scale(f["grid"][n], n)] for n in names]
        r = f["results"]
        sep_scales = [_as_scale(r[n], n) for n in ("separation_lambda_d", "separation_mas")
                      if n in r]
        long_names = {**{k: v[1] for k, v in METRICS.items()},
                      **{k: v[1] for k, v in OPTIMA.items()}, **CURVES}
        for name, data in hm.maps.items():
            trailing = data.ndim > len(names)
            source = "/optima" if name in OPTIMA else f"/results/{name}"
            _put(g, name, data, axis_scales + ([sep_scales] if trailing else []),
                 names + (["separation"] if trailing else []),
                 {"units": hm.units[name], "long_name": long_names[name], "source": source})
        _put(g, "status", hm.status, axis_scales, names,
             {"codes": json.dumps(STATUS_CODES), "units": "1",
              "long_name": "job status code (see attribute codes)"})
        for name in list(g):
            if name != "status" and name not in hm.maps:
                _detach_all(g[name])
                del g[name]
        _set_attr(g, "axes", json.dumps(names))
        _set_attr(g, "metrics", json.dumps(list(hm.maps)))
        _set_attr(g, "codes", json.dumps(STATUS_CODES))
        g.attrs["n_jobs"] = int(f["jobs"]["key"].shape[0])
        g.attrs["n_results"] = int(r["key"].shape[0])
        g.attrs["version"] = HEATMAPS_VERSION
        g.attrs["source_signature"] = np.bytes_(sig)      # fixed length: in the header
        f.flush()


# ---------------------------------------------------------------------------------------
# readers
# ---------------------------------------------------------------------------------------
def _fresh(f: h5py.File) -> bool:
    if "heatmaps" not in f:
        return False
    a = f["heatmaps"].attrs
    return a.get("version") == HEATMAPS_VERSION \
        and _stored_signature(f["heatmaps"]) == _signature(f)


def read_heatmaps(path: Path) -> HeatmapSet:
    """All heatmaps of ``path``: from ``/heatmaps`` when current, else computed in memory.

    Parameters
    ----------
    path : path-like
        A cao-sweep results file.

    Returns
    -------
    HeatmapSet
    """
    with open_read(path) as f:
        if not _fresh(f):
            return _compute(f)
        g = f["heatmaps"]
        names = json.loads(g.attrs["axes"])
        axes = {n: strings(f["grid"][n]) for n in names}
        maps = {m: np.asarray(g[m][()]) for m in json.loads(g.attrs["metrics"])}
        units = {m: str(g[m].attrs.get("units", "")) for m in maps}
        r = f["results"]
        return HeatmapSet(
            axes=axes, status=np.asarray(g["status"][()]), maps=maps, units=units,
            separation_lambda_d=r["separation_lambda_d"][()] if "separation_lambda_d" in r
            else None,
            separation_mas=r["separation_mas"][()] if "separation_mas" in r else None)


def read_heatmap(path: Path, metric: str) -> tuple[np.ndarray, dict]:
    """One heatmap of ``path`` and its axes.

    Parameters
    ----------
    path : path-like
        A cao-sweep results file.
    metric : str
        A metric name (:data:`METRICS`, ``gain1_opt``, ``gain2_opt``, ``contrast``,
        ``contrast_mean``) or ``"status"``.

    Returns
    -------
    array : numpy.ndarray
        Values over the axes (NaN where the job is missing, failed or diverged); the curves
        have a trailing separation dimension.
    axes : dict of str to numpy.ndarray
        Axis name -> values, in dimension order; curves end with ``separation_lambda_d``.

    Raises
    ------
    KeyError
        If the file holds no such metric (the message lists those it holds).
    """
    hm = read_heatmaps(path)
    if metric == "status":
        return hm.status, dict(hm.axes)
    if metric not in hm.maps:
        raise KeyError(f"{path}: no heatmap {metric!r}; available: "
                       f"{', '.join(['status', *hm.maps])}")
    axes = dict(hm.axes)
    if metric in CURVES:
        axes["separation_lambda_d"] = hm.separation_lambda_d
    return hm.maps[metric], axes


# ---------------------------------------------------------------------------------------
# read-only accessors for the report
# ---------------------------------------------------------------------------------------
def inventory(path: Path) -> dict:
    """What a results file holds, for deciding what can be reported.

    Returns
    -------
    dict
        ``results_arrays``: name -> shape of every non-scalar /results dataset;
        ``groups``: top-level group names; ``speckle``: name -> shape of the datasets
        under /speckle (empty when absent); ``n_jobs``, ``n_results``.

    Raises
    ------
    OSError
        If ``path`` is not an HDF5 file.
    ValueError
        If it is HDF5 but not a cao-sweep results file (no /jobs, /results).
    """
    with open_read(path) as f:
        if "jobs" not in f or "results" not in f or "key" not in f["results"]:
            raise ValueError("not a cao-sweep results file (no /jobs, /results)")
        r = f["results"]
        arrays = {n: r[n].shape for n in r if isinstance(r[n], h5py.Dataset)
                  and r[n].ndim > 1}
        speckle = {}
        if "speckle" in f and isinstance(f["speckle"], h5py.Group):
            f["speckle"].visititems(lambda n, o: speckle.__setitem__(n, o.shape)
                                    if isinstance(o, h5py.Dataset) else None)
        return {"results_arrays": arrays, "groups": sorted(f), "speckle": speckle,
                "n_jobs": int(f["jobs"]["key"].shape[0]), "n_results": int(r["key"].shape[0])}


def read_rows(path: Path, name: str, keys) -> dict[str, np.ndarray]:
    """Rows of the per-job array ``/results/<name>`` for the given job ``keys`` only.

    Returns
    -------
    dict of str to numpy.ndarray
        Key -> row (the last row of a repeated key); keys without a row are left out, and
        an absent dataset gives an empty dict.
    """
    with open_read(path) as f:
        r = f["results"]
        if name not in r:
            return {}
        all_keys = [str(k) for k in strings(r["key"])]
        last = {k: i for i, k in enumerate(all_keys)}
        want = {str(k) for k in keys}
        return {k: r[name][i] for k, i in last.items() if k in want}


def read_optima(path: Path) -> pd.DataFrame | None:
    """The /optima table (one row per flux point), or None when the sweep has none."""
    with open_read(path) as f:
        if "optima" not in f:
            return None
        return pd.DataFrame({c: strings(f["optima"][c]) for c in f["optima"]
                             if isinstance(f["optima"][c], h5py.Dataset)})


def read_optima_evaluations(path: Path) -> pd.DataFrame | None:
    """The points a bounded gain search evaluated (/optima/evaluations, one row per
    point in order; sweep.gainsearch), or None when the file has none."""
    with open_read(path) as f:
        if "optima" not in f or "evaluations" not in f["optima"]:
            return None
        g = f["optima"]["evaluations"]
        return pd.DataFrame({c: strings(g[c]) for c in g})


def read_group(path: Path, name: str) -> dict[str, tuple[np.ndarray, dict]]:
    """Every dataset under the group ``name`` (e.g. "speckle"): relative name ->
    (array, attributes).  Empty when the group is absent.  Strings are decoded."""
    out: dict[str, tuple[np.ndarray, dict]] = {}
    with open_read(path) as f:
        if name not in f or not isinstance(f[name], h5py.Group):
            return out

        def visit(n, obj):
            if isinstance(obj, h5py.Dataset):
                attrs = {k: (v.decode() if isinstance(v, bytes) else v)
                         for k, v in obj.attrs.items() if k not in ("DIMENSION_LIST",
                                                                    "REFERENCE_LIST")}
                out[n] = (strings(obj), attrs)

        f[name].visititems(visit)
    return out
