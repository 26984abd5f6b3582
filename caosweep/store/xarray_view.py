"""A results file as labelled N-D data: :func:`open_sweep` returns an ``xarray.Dataset``.

The dataset's dimensions are the sweep's axes, in spec order (``mag``, ``r0``, ``split`` or
``beam``, ``gain1``, ``gain2``, ``gain1_factor``, ``gain2_factor``, ``stages``: only those the
spec varies), with the axis values of ``/grid/<axis>`` as coordinates.  Every cell is the
grid job (``/jobs/kind == "grid"``) whose ``/jobs/i_<axis>`` indices point at it; gain-search
jobs are not cells.  Variables:

- ``status`` (str): ``ok``, ``diverged``, ``failed`` or ``missing`` (no job in ``/jobs``
  for the cell, or not finished yet); ``key`` and ``message`` (str, "" where missing).
- one float variable per scalar result (``wfe_nm``, ``contrast_40mas``, ``strehl``, ...,
  :data:`caosweep.store.hdf5.RESULT_SCALARS`), NaN unless the cell's job finished ``ok``;
  the exception is ``diverged_at_s``, given for the diverged jobs (NaN elsewhere).
- ``contrast`` and ``contrast_mean`` over the axes and a trailing ``separation`` dimension,
  whose coordinates are ``separation_lambda_d`` (lambda/D, indexed: ``.sel`` works) and
  ``separation_mas`` (mas).
- with ``images=True``: ``psf`` and ``coronagraphic_psf`` over the axes and ``y``, ``x``
  (offsets from the optical axis in mas, with ``x_lambda_d`` / ``y_lambda_d`` beside them).

Job parameters that are not axes are coordinates too: a scalar coordinate when one value
holds for every cell (e.g. ``beam = "grey"`` for a split sweep), else a coordinate over the
axes (e.g. the actual ``gain1`` of a gain-factor sweep), with NaN (integers: -1, strings: "")
in cells without a job.
Every variable and coordinate has a ``units`` attribute; the dataset's attributes are the
file's provenance (root attributes) plus ``source_file``.

Only this module (and the rest of ``caosweep.store``) opens the file; xarray is an optional
dependency (``pip install 'caosweep[xarray]'``) imported when :func:`open_sweep` is called.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from caosweep.params import JOB_PARAMETERS
from caosweep.store.hdf5 import (
    PARAMETER_UNITS,
    RESULT_SCALARS,
    axis_names,
    grid_cells,
    open_read,
    strings,
)
from caosweep.store.images import config_from_attrs, image_geometry

#: Message of the ImportError raised when xarray is missing.
MISSING_MESSAGE = ("open_sweep needs xarray, the optional extra 'xarray': "
                   "pip install 'caosweep[xarray]'")

#: Job parameters that become coordinates when they are not axes.
PARAMETERS = (*JOB_PARAMETERS, "seed")

#: Per-job curves along the separation dimension.
CURVES = ("contrast", "contrast_stderr", "contrast_mean")

#: Per-job images (``images=True``).
IMAGES = ("psf", "coronagraphic_psf")


def _attr(value):
    """A root attribute as a netCDF-friendly Python value."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def _cells(f: h5py.File, axes: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(rows of /jobs that are grid jobs, their flat cell index); one job per cell."""
    j = f["jobs"]
    cols = ["key", "kind"] + [f"i_{n}" for n in axes]
    rows, flat = grid_cells({c: strings(j[c]) for c in cols if c in j}, axes)
    if len(np.unique(flat)) != len(flat):
        raise ValueError("/jobs: two grid jobs point at the same cell")
    return rows, flat


def _last_rows(keys: np.ndarray) -> dict[str, int]:
    """Key -> index of its last row in /results (a rerun job replaces its earlier row)."""
    return {str(k): i for i, k in enumerate(keys)}


def _read(path: Path, images: bool) -> dict:
    """Everything the Dataset is built from, as plain arrays (the file is closed after)."""
    with open_read(path) as f:
        if "jobs" not in f or "results" not in f:
            raise ValueError(f"{path}: not a cao-sweep results file (no /jobs, /results)")
        attrs = {k: _attr(v) for k, v in f.attrs.items()}
        names = axis_names(f)
        axes = {n: strings(f["grid"][n]) for n in names}
        axis_units = {n: str(_attr(f["grid"][n].attrs.get("units", PARAMETER_UNITS.get(n, ""))))
                      for n in names}
        rows, flat = _cells(f, axes)
        j = f["jobs"]
        params = {p: strings(j[p])[rows] for p in PARAMETERS if p in j and p not in axes}
        job_keys = strings(j["key"])[rows]
        r = f["results"]
        last = _last_rows(strings(r["key"]))
        res_row = np.array([last.get(str(k), -1) for k in job_keys], np.int64)
        status, message = strings(r["status"]), strings(r["message"])
        out = {"attrs": attrs, "axes": axes, "axis_units": axis_units, "flat": flat,
               "params": params, "keys": job_keys, "res_row": res_row,
               "status": np.array([status[i] if i >= 0 else "missing" for i in res_row] or [],
                                  dtype=object),
               "message": np.array([message[i] if i >= 0 else "" for i in res_row] or [],
                                   dtype=object),
               "scalars": {}, "units": {}, "curves": {}, "images": {}}
        for name, unit in RESULT_SCALARS.items():
            if name in r:
                out["scalars"][name] = r[name][()]
                out["units"][name] = str(_attr(r[name].attrs.get("units", unit)))
        for name in CURVES:
            if name in r and r[name].ndim == 2 and r[name].shape[1]:
                out["curves"][name] = r[name][()]
        for name in ("separation_lambda_d", "separation_mas"):
            out[name] = r[name][()] if name in r else None
        if images:
            for name in IMAGES:
                if name in r and r[name].ndim == 3:
                    done = res_row[res_row >= 0]
                    arr = np.full((len(res_row),) + r[name].shape[1:], np.nan)
                    if len(done):
                        rows_needed = np.unique(done)        # h5py: increasing indices
                        block = r[name][rows_needed, ...]
                        arr[res_row >= 0] = block[np.searchsorted(rows_needed, done)]
                    out["images"][name] = arr
    return out


def _uniform(values: np.ndarray):
    """The single value of ``values`` if all are equal (NaN-aware), else None."""
    if len(values) == 0:
        return None
    if values.dtype.kind == "f":
        first = values[0]
        if np.all(np.isnan(values)) or np.all(values == first):
            return float(first)
        return None
    first = values[0]
    return first if all(v == first for v in values) else None


def open_sweep(path, *, images: bool = False):
    """Open a cao-sweep results file as an ``xarray.Dataset`` over the sweep's axes.

    Parameters
    ----------
    path : path-like
        A results file written by ``cao-sweep run`` (complete or partial) or by
        ``cao-sweep simulate --out`` (a 0-dimensional dataset).
    images : bool, optional
        Also load the long-exposure ``psf`` and ``coronagraphic_psf`` of every cell (in
        memory: 2 x 81 x 81 doubles per job at the default sampling).

    Returns
    -------
    xarray.Dataset
        See the module docstring for the variables, coordinates and attributes.

    Raises
    ------
    ImportError
        If xarray is not installed (the message names the extra to install).
    ValueError
        If the file is not a cao-sweep results file or its /jobs indices are inconsistent.

    Examples
    --------
    >>> ds = open_sweep("results/default.h5")                       # doctest: +SKIP
    >>> ds.wfe_nm.sel(r0=0.157, stages=2)                           # doctest: +SKIP
    >>> ds.contrast.sel(mag=7.0, separation_lambda_d=5.0, method="nearest")  # doctest: +SKIP
    """
    try:
        import xarray as xr
    except ImportError:
        raise ImportError(MISSING_MESSAGE) from None
    path = Path(path)
    d = _read(path, images)
    axes = d["axes"]
    dims = tuple(axes)
    shape = tuple(len(v) for v in axes.values())
    size = int(np.prod(shape, dtype=np.int64))
    flat, res_row = d["flat"], d["res_row"]
    status_cells = d["status"]
    ok = status_cells == "ok"
    diverged = status_cells == "diverged"

    def cells(values, fill, dtype, where=None):
        out = np.full(size, fill, dtype=dtype)
        sel = np.ones(len(flat), bool) if where is None else where
        out[flat[sel]] = values[sel]
        return out.reshape(shape)

    coords = {n: xr.Variable((n,), np.asarray(v, dtype=str if v.dtype == object else None),
                             {"units": d["axis_units"][n]}) for n, v in axes.items()}
    for p, values in d["params"].items():
        unit = {"units": PARAMETER_UNITS.get(p, "")}
        one = _uniform(values)
        if one is not None:
            if isinstance(one, float) and np.isnan(one):
                continue                       # e.g. gain factors of a plain-gain sweep
            coords[p] = xr.Variable((), one, unit)
        elif values.dtype.kind in "iu":              # seeds need all 64 bits: no float
            coords[p] = xr.Variable(dims, cells(values.astype(np.int64), -1, np.int64), unit)
        elif values.dtype.kind == "f":
            coords[p] = xr.Variable(dims, cells(values, np.nan, float), unit)
        else:
            coords[p] = xr.Variable(dims, cells(values.astype(str), "", object), unit)

    data_vars = {
        "status": xr.Variable(dims, cells(status_cells.astype(str), "missing", object),
                              {"units": "", "values": "ok, diverged, failed, missing"}),
        "key": xr.Variable(dims, cells(d["keys"].astype(str), "", object),
                           {"units": "", "source": "/jobs/key"}),
        "message": xr.Variable(dims, cells(d["message"].astype(str), "", object),
                               {"units": "", "source": "/results/message"}),
    }
    done = res_row >= 0
    for name, col in d["scalars"].items():
        valid = (diverged if name == "diverged_at_s" else ok) & done
        vals = np.full(len(res_row), np.nan)
        vals[done] = col[res_row[done]]
        data_vars[name] = xr.Variable(dims, cells(vals, np.nan, float, valid),
                                      {"units": d["units"][name],
                                       "source": f"/results/{name}"})
    sep_l, sep_m = d["separation_lambda_d"], d["separation_mas"]
    if d["curves"] and sep_l is not None:
        coords["separation_lambda_d"] = xr.Variable(("separation",), sep_l,
                                                    {"units": "lambda/D"})
        if sep_m is not None:
            coords["separation_mas"] = xr.Variable(("separation",), sep_m, {"units": "mas"})
    for name, arr in d["curves"].items():
        if sep_l is None or arr.shape[1] != len(sep_l):
            continue
        n_sep = arr.shape[1]
        vals = np.full((len(res_row), n_sep), np.nan)
        vals[done] = arr[res_row[done]]
        out = np.full((size, n_sep), np.nan)
        sel = ok & done
        out[flat[sel]] = vals[sel]
        data_vars[name] = xr.Variable(dims + ("separation",), out.reshape(shape + (n_sep,)),
                                      {"units": "", "source": f"/results/{name}",
                                       "normalisation": "PSF peak"})
    attrs = dict(d["attrs"], source_file=str(path))
    if d["images"]:
        geom = image_geometry(config_from_attrs(d["attrs"]))
        ny, nx = next(iter(d["images"].values())).shape[1:]
        coords["y"] = xr.Variable(("y",), geom.offsets_mas(ny), {"units": "mas"})
        coords["x"] = xr.Variable(("x",), geom.offsets_mas(nx), {"units": "mas"})
        coords["y_lambda_d"] = xr.Variable(("y",), geom.offsets_lambda_d(ny),
                                           {"units": "lambda/D"})
        coords["x_lambda_d"] = xr.Variable(("x",), geom.offsets_lambda_d(nx),
                                           {"units": "lambda/D"})
        attrs.update(pixel_scale_mas=geom.pixel_scale_mas, wavelength_m=geom.wavelength_m,
                     px_per_lambda_d=geom.px_per_lambda_d,
                     lambda_over_d_mas=geom.lambda_over_d_mas)
        for name, arr in d["images"].items():
            out = np.full((size,) + arr.shape[1:], np.nan)
            sel = ok & done
            out[flat[sel]] = arr[sel]
            data_vars[name] = xr.Variable(dims + ("y", "x"), out.reshape(shape + arr.shape[1:]),
                                          {"units": "", "source": f"/results/{name}",
                                           "normalisation": "diffraction-limited PSF peak"})
    ds = xr.Dataset(data_vars, coords=coords, attrs=attrs)
    if "separation_lambda_d" in ds.coords:
        ds = ds.set_xindex("separation_lambda_d")
    return ds
