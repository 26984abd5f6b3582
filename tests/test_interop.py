"""Interoperability (issue 10): open_sweep, units and dimension scales in the HDF5 layout,
FITS export, --version, --help examples, --quiet/--verbose and the NO_COLOR plain mode.

Results files are built from synthetic records with store.hdf5.create_file/append_records:
every value is known, so each view of the file can be compared with what went in.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import select
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
from conftest import SMALL_SYSTEM, run_cli

from caosweep import __version__
from caosweep.config import SystemConfig, apply_overrides
from caosweep.store import hdf5
from caosweep.store.images import config_from_attrs, image_geometry

ROOT = Path(__file__).resolve().parents[1]
AXES = {"mag": [3.0, 7.0], "beam": ["dichroic", "grey:0.8"], "stages": [1, 2]}
ALL_AXES = ("mag", "r0", "split", "beam", "gain1", "gain2", "gain1_factor", "gain2_factor",
            "stages")
N_SEP, IMG, FRAMES = 5, 7, 4


@pytest.fixture(autouse=True)
def _normal_verbosity():
    from caosweep.cli import output

    output.set_verbosity(output.NORMAL)
    yield
    output.set_verbosity(output.NORMAL)


# ---------------------------------------------------------------------------------------
# a synthetic sweep: 8 grid cells (mag x beam x stages) + 2 search jobs
# ---------------------------------------------------------------------------------------
def _config():
    return apply_overrides(SystemConfig(), SMALL_SYSTEM)


def _record(key: str, status: str, v: float) -> dict:
    """A record whose every number derives from ``v`` (images only when ok)."""
    rec = hdf5.failed_record(key, "" if status == "ok" else f"{status} on purpose")
    rec["status"] = status
    for i, name in enumerate(hdf5.RESULT_SCALARS):
        rec[name] = v + i / 100
    rec["diverged_at_s"] = 0.05 + v if status == "diverged" else math.nan
    cfg = _config()
    geom = image_geometry(json.loads(cfg.to_json()))
    if status in ("ok", "diverged"):
        rec["separation_lambda_d"] = 0.5 * np.arange(1, N_SEP + 1)
        rec["lambda_over_d_mas"] = geom.lambda_over_d_mas
        rec["contrast"] = v * 1e-4 * np.arange(1, N_SEP + 1)
        rec["contrast_mean"] = v * 1e-5 * np.arange(1, N_SEP + 1)
        rec["wfe_series_nm"] = np.full((FRAMES, 3), v)
    if status == "ok":
        rec["psf"] = v + np.arange(IMG * IMG, dtype=float).reshape(IMG, IMG)
        rec["coronagraphic_psf"] = v * 1e-3 + np.zeros((IMG, IMG))
    return rec


def _jobs():
    rows = []
    for im, mag in enumerate(AXES["mag"]):
        for ib, beam in enumerate(AXES["beam"]):
            for ist, st in enumerate(AXES["stages"]):
                rows.append(dict(kind="grid", mag=mag, beam=beam.split(":")[0], split=0.8,
                                 stages=st, seed=2**62 + im, i_mag=im, i_beam=ib,
                                 i_stages=ist))
    rows += [dict(kind="search1", mag=3.0, beam="grey", split=0.8, stages=1, seed=2**62,
                  gain1=g) for g in (0.3, 0.6)]
    table = {c: [] for c in ("key", "index", "kind", "seed", "mag", "r0", "beam", "split",
                             "gain1", "gain2", "stages", "gain1_factor", "gain2_factor")}
    for c in ALL_AXES:
        table[f"i_{c}"] = []
    for i, r in enumerate(rows):
        full = {"key": f"job{i:02d}", "index": i, "r0": 0.157, "gain1": 0.5, "gain2": 0.5,
                "gain1_factor": math.nan, "gain2_factor": math.nan, **r}
        for c in table:
            table[c].append(full.get(c, -1 if c.startswith("i_") else None))
    return table


#: Status per job index (jobs 0-7 grid, 8-9 search); job 6 is not in /jobs (left out as by
#: --select), so its cell is "missing" too.
STATUS = {0: "ok", 1: "ok", 2: "diverged", 3: "ok", 4: "failed", 5: "ok", 7: "ok", 8: "ok",
          9: "ok"}


@pytest.fixture
def synthetic(tmp_path):
    """(path, last record per key) of a partial synthetic sweep."""
    cfg = _config()
    attrs = {"axes": json.dumps(list(AXES)), "base_config_json": cfg.to_json(),
             "sweep_name": "syn", "spec_text": '[sweep]\nname = "syn"\nduration_s = 0.3\n',
             "package_version": __version__, "git_commit": "0" * 40, "git_dirty": False}
    path = tmp_path / "syn.h5"
    jobs = {c: [v for i, v in enumerate(col) if i != 6] for c, col in _jobs().items()}
    hdf5.create_file(path, attrs, AXES, jobs)
    recs = {i: _record(f"job{i:02d}", s, 10.0 * (i + 1)) for i, s in STATUS.items()}
    # job 3 first failed, then was run again: its last row counts
    first = _record("job03", "failed", 999.0)
    order = [5, 0, 8, 2, 4, 7, 1, 9]
    hdf5.append_records(path, [first] + [recs[i] for i in order[:4]])
    hdf5.append_records(path, [recs[i] for i in order[4:]] + [recs[3]])
    return path, {r["key"]: r for r in recs.values()}


def _cell_of(i: int) -> dict:
    return {"mag": AXES["mag"][i // 4], "beam": AXES["beam"][(i // 2) % 2],
            "stages": AXES["stages"][i % 2]}


# ---------------------------------------------------------------------------------------
# open_sweep
# ---------------------------------------------------------------------------------------
def test_open_sweep_cells_equal_results_rows(synthetic):
    pytest.importorskip("xarray")
    import caosweep

    path, recs = synthetic
    ds = caosweep.open_sweep(path)
    assert tuple(ds.sizes.items())[:3] == (("mag", 2), ("beam", 2), ("stages", 2))
    assert list(ds.beam.values) == AXES["beam"] and ds.mag.attrs["units"] == "mag"
    table = hdf5.read_table(path).set_index("key")
    for i in range(8):
        cell = ds.sel(**_cell_of(i))
        key = f"job{i:02d}"
        status = STATUS.get(i, "missing")
        assert cell.status.item() == status
        if i == 6:
            assert cell.key.item() == "" and key not in table.index
            assert all(math.isnan(float(cell[n])) for n in hdf5.RESULT_SCALARS)
            continue
        assert cell.key.item() == key and table.loc[key, "status"] == status
        for name in hdf5.RESULT_SCALARS:
            got = float(cell[name])
            if name == "diverged_at_s":
                want = recs[key][name] if status == "diverged" else math.nan
            else:
                want = recs[key][name] if status == "ok" else math.nan
            assert got == want or (math.isnan(got) and math.isnan(want)), (key, name)
            if status == "ok":
                assert np.array_equal(got, table.loc[key, name], equal_nan=True)
        curve = cell.contrast.values
        if status == "ok":
            assert np.array_equal(curve, recs[key]["contrast"])
            assert np.array_equal(cell.contrast_mean.values, recs[key]["contrast_mean"])
        else:
            assert np.all(np.isnan(curve))
    assert ds.wfe_nm.attrs["units"] == "nm" and ds.strehl.attrs["units"] == ""
    assert ds.status.sel(mag=7.0, beam="grey:0.8", stages=1).item() == "missing"
    assert "failed on purpose" in ds.message.sel(**_cell_of(4)).item()


def test_open_sweep_separation_coordinates_and_parameters(synthetic):
    pytest.importorskip("xarray")
    from caosweep.store.xarray_view import open_sweep

    path, recs = synthetic
    ds = open_sweep(path)
    geom = image_geometry(json.loads(_config().to_json()))
    assert ds.contrast.dims == ("mag", "beam", "stages", "separation")
    assert np.array_equal(ds.separation_lambda_d.values, 0.5 * np.arange(1, N_SEP + 1))
    assert np.allclose(ds.separation_mas.values,
                       ds.separation_lambda_d.values * geom.lambda_over_d_mas)
    assert ds.separation_mas.attrs["units"] == "mas"
    assert ds.separation_lambda_d.attrs["units"] == "lambda/D"
    picked = ds.contrast.sel(mag=3.0, beam="dichroic", stages=1).sel(
        separation_lambda_d=1.4, method="nearest")
    assert float(picked) == recs["job00"]["contrast"][2]
    # the separation axis is indexed on the whole Dataset too
    near = ds.sel(separation_lambda_d=1.4, method="nearest")
    assert float(near.separation_lambda_d) == 1.5
    assert float(near.contrast.sel(mag=3.0, beam="dichroic", stages=1)) == float(picked)
    # issue 20's example, verbatim (an int beyond the last separation: the last one)
    assert float(ds.sel(separation_lambda_d=5, method="nearest").separation_lambda_d) == 2.5
    assert "separation_lambda_d" in ds.indexes
    # parameters that are not axes: constants are scalar coordinates, the rest N-D
    assert ds.r0.ndim == 0 and float(ds.r0) == 0.157 and ds.r0.attrs["units"] == "m"
    assert ds.split.ndim == 0 and "gain1_factor" not in ds.coords
    assert ds.seed.dims == ("mag", "beam", "stages")
    assert ds.seed.sel(mag=7.0, beam="dichroic", stages=1).item() == 2**62 + 1   # exact
    assert ds.seed.sel(mag=7.0, beam="grey:0.8", stages=1).item() == -1         # job 6
    # the search jobs are not cells; the provenance is in the attributes
    assert set(ds.key.values.ravel()) == {f"job{i:02d}" for i in range(8)} - {"job06"} | {""}
    assert ds.attrs["sweep_name"] == "syn" and ds.attrs["git_dirty"] == 0


def test_open_sweep_agrees_with_heatmaps(synthetic):
    pytest.importorskip("xarray")
    from caosweep.store.heatmaps import STATUS_CODES, compute_heatmaps
    from caosweep.store.xarray_view import open_sweep

    path, _ = synthetic
    ds, hm = open_sweep(path), compute_heatmaps(path)
    for name, values in hm.maps.items():
        if name in ds:
            assert np.array_equal(ds[name].values, values, equal_nan=True), name
    codes = np.vectorize(STATUS_CODES.get)(ds.status.values)
    assert np.array_equal(codes, hm.status)


def test_open_sweep_images_have_mas_coordinates(synthetic):
    pytest.importorskip("xarray")
    from caosweep.store.xarray_view import open_sweep

    path, recs = synthetic
    ds = open_sweep(path, images=True)
    geom = image_geometry(json.loads(_config().to_json()))
    assert ds.psf.dims == ("mag", "beam", "stages", "y", "x")
    assert np.array_equal(ds.psf.sel(**_cell_of(7)).values, recs["job07"]["psf"])
    assert np.all(np.isnan(ds.psf.sel(**_cell_of(2)).values))      # diverged
    assert float(ds.x[IMG // 2]) == 0.0
    assert math.isclose(float(ds.x[1] - ds.x[0]), geom.pixel_scale_mas)
    assert math.isclose(float(ds.x_lambda_d[1] - ds.x_lambda_d[0]), 0.5)
    assert ds.attrs["pixel_scale_mas"] == geom.pixel_scale_mas
    assert "psf" not in open_sweep(path)


def test_open_sweep_single_job_file_is_zero_dimensional(tmp_path):
    pytest.importorskip("xarray")
    from caosweep.store.xarray_view import open_sweep

    cfg = _config()
    path = tmp_path / "one.h5"
    hdf5.create_file(path, {"axes": "[]", "config_json": cfg.to_json()}, {},
                     {"key": ["k1"], "index": [0], "seed": [1], "mag": [7.0], "r0": [0.1],
                      "beam": ["grey"], "split": [0.8], "gain1": [0.5], "gain2": [0.4],
                      "stages": [2]})
    rec = _record("k1", "ok", 3.0)
    hdf5.append_records(path, [rec])
    ds = open_sweep(path, images=True)
    assert ds.wfe_nm.ndim == 0 and float(ds.wfe_nm) == rec["wfe_nm"]
    assert float(ds.gain2) == 0.4 and ds.status.item() == "ok"
    assert np.array_equal(ds.psf.values, rec["psf"])


def test_open_sweep_rejects_inconsistent_indices(tmp_path):
    pytest.importorskip("xarray")
    from caosweep.store.xarray_view import open_sweep

    jobs = _jobs()
    jobs["i_mag"][0] = 5
    path = tmp_path / "bad.h5"
    hdf5.create_file(path, {"axes": json.dumps(list(AXES))}, AXES, jobs)
    with pytest.raises(ValueError, match="i_mag: index 5 outside the axis 'mag'"):
        open_sweep(path)


def test_grid_cells_and_axis_names_are_the_one_grid_reader(tmp_path):
    """store.hdf5.grid_cells / axis_names, used by the heatmaps, open_sweep and the report."""
    jobs = {"key": np.array(["a", "s", "b"], object),
            "kind": np.array(["grid", "search1", "grid"], object), "i_mag": np.array([1, 7, 0])}
    rows, flat = hdf5.grid_cells(jobs, {"mag": [3.0, 9.0]})
    assert rows.tolist() == [0, 2] and flat.tolist() == [1, 0]     # search row not a cell
    rows, flat = hdf5.grid_cells({"key": np.array(["a"], object)}, {})
    assert rows.tolist() == [0] and flat.tolist() == [0]            # no axes: one cell
    with pytest.raises(ValueError, match="no column i_r0 for the axis 'r0'"):
        hdf5.grid_cells(jobs, {"mag": [3.0, 9.0], "r0": [0.1]})
    with pytest.raises(ValueError, match="i_mag: index 1 outside the axis 'mag'"):
        hdf5.grid_cells(jobs, {"mag": [3.0]})
    # a file without the "axes" attribute: the /grid names, sorted
    path = tmp_path / "no-axes.h5"
    hdf5.create_file(path, {}, AXES, _jobs())
    with hdf5.open_read(path) as f:
        assert hdf5.axis_names(f) == sorted(AXES)
        assert hdf5.strings(f["grid"]["beam"]).tolist() == AXES["beam"]


def test_open_sweep_without_xarray_names_the_extra(synthetic, monkeypatch):
    import caosweep

    monkeypatch.setitem(sys.modules, "xarray", None)
    with pytest.raises(ImportError, match=r"caosweep\[xarray\]"):
        caosweep.open_sweep(synthetic[0])


def test_importing_the_package_and_cli_loads_no_optional_extra():
    code = ("import sys, caosweep, caosweep.cli; "
            "print(sorted(m for m in ('xarray', 'astropy') if m in sys.modules))")
    # a fresh interpreter: this process has imported the extras already
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


# ---------------------------------------------------------------------------------------
# units and dimension scales in the file itself
# ---------------------------------------------------------------------------------------
def test_grid_and_jobs_datasets_carry_units(synthetic):
    path, _ = synthetic
    with h5py.File(path, "r") as f:
        for group in ("grid", "jobs"):
            for name, ds in f[group].items():
                assert "units" in ds.attrs, f"/{group}/{name}"
        assert f["grid/mag"].attrs["units"] == "mag" and f["jobs/r0"].attrs["units"] == "m"
        assert f["jobs/split"].attrs["units"] == "" and f["jobs/i_mag"].attrs["units"] == ""
    hdf5.rewrite_jobs(path, _jobs())                 # what the executor does on resume
    with h5py.File(path, "r") as f:
        assert f["jobs/mag"].attrs["units"] == "mag"
        assert all("units" in ds.attrs for ds in f["jobs"].values())


def test_result_arrays_have_units_labels_and_separation_scales(synthetic):
    path, _ = synthetic
    with h5py.File(path, "r") as f:
        r = f["results"]
        for name in hdf5.RESULT_SCALARS:
            assert r[name].attrs["units"] == hdf5.RESULT_SCALARS[name]
        assert r["wfe_series_nm"].attrs["units"] == "nm"
        for name in ("contrast", "contrast_mean"):
            d = r[name]
            assert [dim.label for dim in d.dims] == ["row", "separation"]
            scales = [s.name for s in d.dims[1].values()]
            assert scales == ["/results/separation_lambda_d", "/results/separation_mas"]
            assert np.array_equal(d.dims[1][0][()], 0.5 * np.arange(1, N_SEP + 1))
        assert [dim.label for dim in r["psf"].dims] == ["row", "y", "x"]
    # appending more rows keeps exactly one attachment of each scale
    hdf5.append_records(path, [_record("extra", "ok", 1.0)])
    with h5py.File(path, "r") as f:
        assert len(f["results/contrast"].dims[1]) == 2


# ---------------------------------------------------------------------------------------
# FITS
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("pupil_px,sampling", [(72, 2.0), (72, 2.5), (216, 1.7)])
def test_image_geometry_is_the_science_camera(pupil_px, sampling):
    from caosweep.optics.pupil import make_pupil
    from caosweep.optics.science import make_science_camera

    cfg = apply_overrides(SystemConfig(), {"telescope.pupil_px": pupil_px,
                                           "science.sampling_px_per_lambda_d": sampling})
    geom = image_geometry(json.loads(cfg.to_json()))
    tel, sci = cfg.telescope, cfg.science
    cam = make_science_camera(make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px),
                              sci.wavelength_m, sci.sampling_px_per_lambda_d,
                              sci.field_lambda_d)
    assert math.isclose(geom.px_per_lambda_d, cam.px_per_lambda_d, rel_tol=1e-12)
    assert math.isclose(geom.lambda_over_d_mas, cam.lambda_over_d_mas, rel_tol=1e-12)
    m = cam.shape[0]
    off = geom.offsets_lambda_d(m)
    assert off[cam.center[1]] == 0.0
    assert np.allclose(np.hypot(off[None, :], off[:, None]), cam.radius_lambda_d)


def test_config_from_attrs_prefers_the_recorded_configuration():
    cfg = _config()
    assert config_from_attrs({"base_config_json": cfg.to_json()}) == json.loads(cfg.to_json())
    assert config_from_attrs({"config_json": cfg.to_json().encode()})["telescope"][
        "pupil_px"] == 72
    assert config_from_attrs({}) == SystemConfig().to_dict()


@pytest.mark.parametrize("sweep_table", ["", "duration_s = 0.3\n", "duration_s = 0.1\n",
                                         "duration_s = 2.0\nburn_in_s = 0.5\n"])
def test_fits_run_times_follow_the_spec_rules(sweep_table):
    from caosweep.store.fits_export import run_times
    from caosweep.sweep.spec import parse_spec_text

    text = f'[sweep]\nname = "x"\n{sweep_table}'
    spec = parse_spec_text(text)
    assert run_times({"spec_text": text}) == {"duration_s": spec.duration_s,
                                              "burn_in_s": spec.burn_in_s}


def test_fits_export_images_headers_and_wcs(synthetic, tmp_path):
    pytest.importorskip("astropy")
    from astropy.io import fits
    from astropy.wcs import WCS

    from caosweep.store.fits_export import export_fits, read_config

    path, recs = synthetic
    out = tmp_path / "fits"
    res = export_fits(path, out)
    ok_keys = sorted(k for k, r in recs.items() if r["status"] == "ok")
    assert sorted(p.name.split("_")[2].removesuffix(".fits") for p in res.files) == ok_keys
    assert res.skipped == 9 - len(ok_keys) and res.notes == []
    geom = image_geometry(json.loads(_config().to_json()))
    target = next(p for p in res.files if "job07" in p.name)
    assert target.name == "syn_0007_job07.fits"
    rec = recs["job07"]
    with fits.open(target) as hdul:
        assert [h.name for h in hdul] == ["PSF", "CORONAGRAPHIC", "CONTRAST"]
        h = hdul[0].header
        assert np.array_equal(hdul[0].data, rec["psf"])
        assert np.array_equal(hdul["CORONAGRAPHIC"].data, rec["coronagraphic_psf"])
        t = hdul["CONTRAST"].data
        assert np.array_equal(t["SEP_LD"], rec["separation_lambda_d"])
        assert np.allclose(t["SEP_MAS"], rec["separation_lambda_d"] * geom.lambda_over_d_mas)
        assert np.array_equal(t["CONTRAST"], rec["contrast"])
        assert np.array_equal(t["CONTRAST_MEAN"], rec["contrast_mean"])
        assert h["PIXSCALE"] == geom.pixel_scale_mas
        assert math.isclose(h["PIXSCALE"], geom.lambda_over_d_mas / 2.0)
        assert h["WAVELEN"] == 760e-9 and h["CUNIT1"] == "mas"
        assert (h["MAG"], h["BEAM"], h["SPLIT"], h["STAGES"], h["R0"]) == (
            7.0, "grey", 0.8, 2, 0.157)
        assert (h["JOBKEY"], h["JOBINDEX"], h["KIND"], h["STATUS"]) == ("job07", 7, "grid",
                                                                        "ok")
        assert h["WFE"] == rec["wfe_nm"] and h["SEED"] == 2**62 + 1
        assert (h["DURATION"], h["BURNIN"]) == (0.3, 0.1)
        assert h["WFE2"] == rec["wfe_stage2_nm"] and h["SWEEP"] == "syn"
        assert read_config(h) == json.loads(_config().to_json())
        c = IMG // 2                                  # optical axis, 0-based pixel
        for hdr in (h, hdul["CORONAGRAPHIC"].header):
            w = WCS(hdr)
            assert np.allclose(w.pixel_to_world_values(c, c), (0.0, 0.0))
            assert np.allclose(w.pixel_to_world_values(c + 1, c - 2),
                               (geom.pixel_scale_mas, -2 * geom.pixel_scale_mas))
            assert np.allclose(WCS(hdr, key="A").pixel_to_world_values(c + 2, c), (1.0, 0.0))
    rows = list(csv.DictReader(open(res.index)))
    assert [r["file"] for r in rows] == [p.name for p in res.files]
    row = next(r for r in rows if r["key"] == "job07")
    assert float(row["wfe_nm"]) == rec["wfe_nm"] and row["beam"] == "grey"


def test_cli_export_fits(synthetic, tmp_path, monkeypatch):
    pytest.importorskip("astropy")
    path, _ = synthetic
    code, out, err = run_cli(["export", str(path), "--fits", str(tmp_path / "f"),
                              "--csv", str(tmp_path / "t.csv")])
    assert code == 0, err
    assert "7 FITS files (2 jobs without images skipped)" in out and "t.csv: 9 rows" in out
    assert len(list((tmp_path / "f").glob("*.fits"))) == 7
    from caosweep.store import fits_export

    monkeypatch.setattr(fits_export, "available", lambda: False)
    code, out, err = run_cli(["export", str(path), "--fits", str(tmp_path / "g")])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "caosweep[fits]" in err
    assert not (tmp_path / "g").exists()
    code, out, err = run_cli(["export", str(path)])
    assert code == 2 and "--csv OUT.csv and/or --fits DIR" in err


# ---------------------------------------------------------------------------------------
# --version, --help, --quiet/--verbose, NO_COLOR
# ---------------------------------------------------------------------------------------
def test_version_from_the_console_entry_point():
    # a real process: the `python -m caosweep` entry itself (caosweep/__main__.py)
    r = subprocess.run([sys.executable, "-m", "caosweep", "--version"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stdout == f"cao-sweep {__version__}\n"
    from importlib.metadata import version

    assert version("caosweep") == __version__


def _commands() -> list[str]:
    import typer

    from caosweep.cli import app

    return sorted(typer.main.get_command(app).commands)


def test_every_command_has_help_with_an_example():
    names = _commands()
    assert {"run", "status", "export", "simulate", "system"} <= set(names)
    for args in [[]] + [[n] for n in names]:
        code, out, err = run_cli(args + ["--help"])
        assert code == 0, (args, err)
        flat = " ".join(out.replace("│", " ").split())
        want = "Example: cao-sweep" + (f" {args[0]}" if args else "")
        assert want in flat, f"cao-sweep {' '.join(args)} --help has no '{want} ...' line"


def test_quiet_and_verbose_root_options():
    from caosweep.cli import output

    code, out, err = run_cli(["--quiet", "--verbose", "system"])
    assert code == 2 and err.strip() == ("cao-sweep: error: --quiet and --verbose: give one "
                                         "or the other")
    code, out, _ = run_cli(["--quiet", "system"])
    assert code == 0 and "[atmosphere]" in out and output.is_quiet()
    code, _, _ = run_cli(["-v", "system"])
    assert code == 0 and output.is_verbose()
    code, _, _ = run_cli(["system"])
    assert code == 0 and output.verbosity() == output.NORMAL


class _FakeTTY(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_plain_mode_rules(monkeypatch):
    from caosweep.cli import output

    monkeypatch.delenv("NO_COLOR", raising=False)
    monkeypatch.setenv("TERM", "xterm-256color")
    assert not output.plain(_FakeTTY()) and output.plain(io.StringIO())
    monkeypatch.setenv("NO_COLOR", "")                 # empty: not set (no-color.org)
    assert not output.plain(_FakeTTY())
    monkeypatch.setenv("NO_COLOR", "1")
    assert output.plain(_FakeTTY()) and output.plain_env()
    monkeypatch.delenv("NO_COLOR")
    monkeypatch.setenv("TERM", "dumb")
    assert output.plain(_FakeTTY())


def _job_events(printer):
    prog = SimpleNamespace(elapsed_s=3.0, done=0, skipped=0, total=2, failed=0, diverged=0)
    printer("calibrate", {"key": "abc"})
    for i in (1, 2):
        prog.done = i
        printer("job", {"progress": prog, "record": {"key": f"key{i}", "status": "ok",
                                                     "wfe_nm": 100.0 + i, "wall_s": 1.5,
                                                     "message": ""}})
    printer.close()


@pytest.mark.parametrize("no_color", [False, True])
def test_progress_printer_redraws_only_on_a_colour_terminal(monkeypatch, no_color):
    from caosweep.cli.run import ProgressPrinter

    monkeypatch.setenv("TERM", "xterm-256color")
    if no_color:
        monkeypatch.setenv("NO_COLOR", "1")
    else:
        monkeypatch.delenv("NO_COLOR", raising=False)
    fake = _FakeTTY()
    monkeypatch.setattr(sys, "stderr", fake)
    _job_events(ProgressPrinter())
    text = fake.getvalue()
    if no_color:
        assert "\r" not in text and "\033" not in text
        assert text.splitlines()[1:] == [
            "1/2 done, 0 failed, 0 diverged  elapsed 00:03  remaining 00:03  last: ok 101.0 nm",
            "2/2 done, 0 failed, 0 diverged  elapsed 00:03  remaining 00:00  last: ok 102.0 nm"]
    else:
        assert "\r\033[K|" in text and "2/2 done" in text


def test_progress_printer_quiet_and_verbose(monkeypatch):
    from caosweep.cli import output
    from caosweep.cli.run import ProgressPrinter

    fake = io.StringIO()
    monkeypatch.setattr(sys, "stderr", fake)
    output.set_verbosity(output.QUIET)
    _job_events(ProgressPrinter())
    assert fake.getvalue() == ""
    output.set_verbosity(output.VERBOSE)
    _job_events(ProgressPrinter())
    assert "  job key1: ok 101.0 nm, 1.5 s" in fake.getvalue().splitlines()


def test_simulate_progress_is_off_in_plain_mode(monkeypatch):
    from caosweep.cli.simulate import _Progress

    monkeypatch.setattr(sys, "stderr", _FakeTTY())
    monkeypatch.setenv("TERM", "xterm-256color")
    monkeypatch.delenv("NO_COLOR", raising=False)
    assert _Progress(1.0).enabled
    monkeypatch.setenv("NO_COLOR", "1")
    assert not _Progress(1.0).enabled


def _run_in_pty(args: list[str], env: dict) -> bytes:
    """Run ``args`` in a real process on a pseudo-terminal (the help's styling is decided
    at import from the terminal and NO_COLOR): its output."""
    import pty

    master, slave = pty.openpty()
    p = subprocess.Popen(args, stdin=slave, stdout=slave, stderr=slave, env=env,
                         close_fds=True)
    os.close(slave)
    out = b""
    try:
        while select.select([master], [], [], 120)[0]:
            try:
                chunk = os.read(master, 65536)
            except OSError:                       # the child closed the terminal
                break
            if not chunk:
                break
            out += chunk
    finally:
        p.wait(timeout=120)
        os.close(master)
    assert p.returncode == 0, out
    return out


def test_no_color_gives_plain_help_on_a_terminal():
    env = dict(os.environ, TERM="xterm-256color", COLUMNS="100")
    env.pop("NO_COLOR", None)
    args = [sys.executable, "-m", "caosweep", "run", "--help"]
    styled = _run_in_pty(args, env)
    assert b"\x1b[" in styled                     # the check below can fail
    plain = _run_in_pty(args, dict(env, NO_COLOR="1"))
    assert b"\x1b[" not in plain and "╭".encode() not in plain
    assert b"Example: cao-sweep run" in plain
