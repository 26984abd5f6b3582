"""/heatmaps tables (store.heatmaps): every cell equals its job's /results row, NaN and
status codes exactly where jobs are missing, failed or diverged, dimension scales, units,
in-place rewrites, readers.  Results files are built from synthetic records (no simulation).
"""

import json
import math

import h5py
import numpy as np
import pytest

from caosweep.store import hdf5
from caosweep.store.heatmaps import (
    METRICS,
    STATUS_CODES,
    build_heatmaps,
    compute_heatmaps,
    read_heatmap,
    read_heatmaps,
    write_heatmaps,
)
from caosweep.store.provenance import provenance
from caosweep.sweep.executor import SweepRunner, grid_axes, jobs_table
from caosweep.sweep.expand import flux_point, grid_jobs, n_grid_jobs, search1_jobs, search2_jobs
from caosweep.sweep.spec import parse_spec_text

N_SEP = 12
PSF_PX = 15


def spec_text(axes: str, name: str = "syn", extra: str = "") -> str:
    return (f'[sweep]\nname = "{name}"\nseed = 2\nduration_s = 0.1\nburn_in_s = 0.05\n'
            f'gain_search1 = [0.3, 0.5]\ngain_search2 = [0.4, 0.6]\n{extra}\n'
            f'[axes]\n{axes}\n')


def synthetic_values(p: dict, rng) -> dict:
    """Plausible metrics of a job with parameters ``p`` (stage 1 alone worse than CAO,
    fainter / worse seeing / off-optimum gains worse), plus a little noise."""
    r0_term = 60.0 * (0.157 / p["r0"])
    mag_term = 8.0 * max(p["mag"] - 3.0, 0.0)
    split = p["split"] if p["beam"] == "grey" else 0.9
    wfe1 = 40 + r0_term + mag_term / max(split, 0.05) + 80 * (p["gain1"] - 0.45) ** 2 \
        + rng.normal(0, 0.5)
    wfe2 = 0.65 * wfe1 + 0.1 * mag_term / max(1 - split, 0.05) \
        + 60 * (p["gain2"] - 0.55) ** 2 + rng.normal(0, 0.5)
    wfe = wfe2 if p["stages"] == 2 else wfe1
    c40 = 1e-7 * wfe ** 2
    return {"wfe_nm": wfe, "wfe_stage1_nm": wfe1,
            "wfe_stage2_nm": wfe2 if p["stages"] == 2 else math.nan,
            "wfe_turbulence_nm": 1200.0 * 0.157 / p["r0"],
            "stage1_photons_per_subap_frame": 2000 * 10 ** (-0.4 * (p["mag"] - 3)) * split,
            "stage2_photons_per_subap_frame": 2000 * 10 ** (-0.4 * (p["mag"] - 3))
            * (1 - split),
            "contrast_40mas": c40, "contrast_A1": c40 * 0.8, "contrast_A2": c40 * 0.3,
            "contrast_A3": c40 * 0.2, "strehl": math.exp(-(2 * math.pi * wfe / 760) ** 2),
            "diverged_at_s": math.nan, "stage1_frames": 100.0, "n_psf": 50.0,
            "calibration_wall_s": 0.0, "loop_wall_s": 1.0, "wall_s": 1.0}


def synthetic_record(job, rng, status: str = "ok") -> dict:
    """A store record for ``job`` (the shape record_from_result gives)."""
    if status == "failed":
        return hdf5.failed_record(job.key, "RuntimeError: synthetic failure")
    rec = {"key": job.key, "status": status, "message": "" if status == "ok" else
           "diverged at 0.05 s"}
    rec.update(synthetic_values(job.params, rng))
    if status == "diverged":
        rec.update({k: math.nan for k in hdf5.RESULT_SCALARS})
        rec["diverged_at_s"] = 0.05
    sep = np.arange(1, N_SEP + 1) * 0.5
    rec["separation_lambda_d"] = sep
    rec["lambda_over_d_mas"] = 19.6
    base = rec["contrast_40mas"] if status == "ok" else math.nan
    rec["contrast"] = base * 10 ** (-0.1 * np.arange(N_SEP)) * (1 + 0.01 * rng.random(N_SEP))
    rec["contrast_mean"] = rec["contrast"] * 0.5
    yy, xx = np.mgrid[:PSF_PX, :PSF_PX] - PSF_PX // 2
    halo = np.exp(-np.hypot(xx, yy) / 3.0) * (base if status == "ok" else 1e-3)
    rec["psf"] = halo + np.where((xx == 0) & (yy == 0), 1.0, 0.0)
    rec["coronagraphic_psf"] = halo * (1 + 0.2 * rng.random((PSF_PX, PSF_PX)))
    wfe = rec["wfe_nm"] if status == "ok" else 300.0
    t = np.arange(20)
    rec["wfe_series_nm"] = np.column_stack([np.full(20, 1500.0),
                                            1500 * np.exp(-t / 3) + wfe,
                                            1500 * np.exp(-t / 2) + wfe])
    return rec


def make_sweep(path, text: str, status_of=None, skip=(), seed: int = 0,
               search_records: bool = True):
    """Write a results file for the spec ``text`` with synthetic records.

    ``status_of(job) -> "ok" | "failed" | "diverged"``; grid jobs whose index is in ``skip`` get
    no record (missing), nor does a search job of the same key.  Gain-factor specs get search
    jobs and /optima as the executor writes them.  Records are appended in a shuffled order.
    Returns (spec, grid jobs).
    """
    spec = parse_spec_text(text, "syn.toml")
    rng = np.random.default_rng(seed)
    n = n_grid_jobs(spec)
    s1, s2, opt1, opt2 = [], [], None, None
    if spec.uses_factors:
        s1 = search1_jobs(spec, n)
        opt1 = {fp: 0.5 for fp in {flux_point(j.params) for j in s1}}
        s2 = search2_jobs(spec, n + len(s1), opt1)
        opt2 = {fp: (0.6 if fp[0] < 5 else 0.4) for fp in {flux_point(j.params) for j in s2}}
    grid = grid_jobs(spec, opt1, opt2)
    attrs = provenance(text, spec.seed, spec.name)
    attrs.update(axes=json.dumps(list(spec.axes)), base_config_json=spec.base.to_json(),
                 spec_path="syn.toml", fidelity="physical")
    hdf5.create_file(path, attrs, grid_axes(spec), jobs_table(grid + s1 + s2))
    if spec.uses_factors:
        SweepRunner(spec, path)._write_optima(opt1, opt2)
    todo, seen = [], set()                            # one record per key: a grid job
    for j in grid + (s1 + s2 if search_records else []):   # equal to a search job shares it
        if j.key not in seen and not (j.kind == "grid" and j.index in set(skip)):
            todo.append(j)
        seen.add(j.key)
    order = rng.permutation(len(todo))
    recs = [synthetic_record(todo[i], rng, status_of(todo[i]) if status_of and
                             todo[i].kind == "grid" else "ok") for i in order]
    for k in range(0, len(recs), 5):                  # several batches, as a sweep appends
        hdf5.append_records(path, recs[k:k + 5])
    return spec, grid


def cell_of(job, spec) -> tuple:
    return tuple(job.axis_index[a] for a in spec.axes)


def results_rows(path) -> dict:
    """key -> {column: value} of /results, read with plain h5py."""
    with h5py.File(path, "r") as f:
        r = f["results"]
        keys = r["key"].asstr()[()]
        cols = {c: r[c][()] for c in ("status", *METRICS, "contrast") if c in r}
    out = {}
    for i, k in enumerate(keys):
        out[k] = {c: (v[i].decode() if isinstance(v[i], bytes) else v[i])
                  for c, v in cols.items()}
    return out


# ---------------------------------------------------------------------------------------
def test_two_axis_heatmaps_equal_results_rows(tmp_path):
    path = tmp_path / "two.h5"
    spec, grid = make_sweep(path, spec_text("mag = [3.0, 7.0, 9.0]\nstages = [1, 2]"))
    write_heatmaps(path)
    rows = results_rows(path)
    with h5py.File(path, "r") as f:
        g = f["heatmaps"]
        assert json.loads(g.attrs["axes"]) == ["mag", "stages"]
        assert g["wfe_nm"].shape == (3, 2)
        assert g["contrast"].shape == (3, 2, N_SEP)
        for job in grid:
            row, cell = rows[job.key], cell_of(job, spec)
            for m in METRICS:
                np.testing.assert_equal(g[m][cell], row[m])
            np.testing.assert_array_equal(g["contrast"][cell], row["contrast"])
            assert g["status"][cell] == STATUS_CODES["ok"]
        # plain-h5py metadata: units, dimension labels and scales
        assert g["wfe_nm"].attrs["units"] == "nm"
        assert g["contrast_40mas"].attrs["units"] == "1"
        assert g["stage1_photons_per_subap_frame"].attrs["units"].startswith("photons")
        assert [d.label for d in g["wfe_nm"].dims] == ["mag", "stages"]
        assert g["wfe_nm"].dims[0][0].name == "/grid/mag"
        np.testing.assert_array_equal(g["wfe_nm"].dims[0][0][()], [3.0, 7.0, 9.0])
        assert g["wfe_nm"].dims[1][0].name == "/grid/stages"
        assert {s.name for s in g["contrast"].dims[2].values()} == {
            "/results/separation_lambda_d", "/results/separation_mas"}
        assert json.loads(g["status"].attrs["codes"]) == STATUS_CODES


def test_four_axis_partial_sweep_nan_exactly_where_missing_failed_diverged(tmp_path):
    path = tmp_path / "four.h5"
    text = spec_text("mag = [3.0, 9.0]\nr0 = [0.1, 0.157]\n"
                     "gain1_factor = [0.5, 0.75, 1.0]\ngain2_factor = [1.0, 1.5]")
    fail = {3, 10}
    diverge = {5}
    skip = {0, 7, 8, 20}
    spec, grid = make_sweep(
        path, text, skip=skip,
        status_of=lambda j: "failed" if j.index in fail else
        "diverged" if j.index in diverge else "ok")
    write_heatmaps(path)
    rows = results_rows(path)
    with h5py.File(path, "r") as f:
        g = f["heatmaps"]
        assert json.loads(g.attrs["axes"]) == ["mag", "r0", "gain1_factor", "gain2_factor"]
        assert g["wfe_nm"].shape == (2, 2, 3, 2)
        status = g["status"][()]
        wfe = g["wfe_nm"][()]
        g1o, g2o = g["gain1_opt"][()], g["gain2_opt"][()]
        for job in grid:
            cell = cell_of(job, spec)
            if job.index in skip:
                assert status[cell] == -1 and np.isnan(wfe[cell])
                assert np.isnan(g["contrast"][cell]).all()
            elif job.index in fail:
                assert status[cell] == 2 and np.isnan(wfe[cell])
            elif job.index in diverge:
                assert status[cell] == 1 and np.isnan(wfe[cell])
            else:
                assert status[cell] == 0
                for m in ("wfe_nm", "wfe_stage1_nm", "contrast_40mas", "contrast_A2"):
                    assert g[m][cell] == rows[job.key][m]
            # optimum gains of the flux point, whatever the cell's own job did
            assert g1o[cell] == 0.5
            assert g2o[cell] == (0.6 if job.params["mag"] < 5 else 0.4)
        assert (status == 0).sum() == len(grid) - len(skip | fail | diverge)
        assert np.isnan(wfe).sum() == len(skip | fail | diverge)
        assert [d.label for d in g["gain1_opt"].dims] == list(spec.axes)


def test_beam_axis_of_strings_is_a_dimension_scale(tmp_path):
    path = tmp_path / "beam.h5"
    spec, grid = make_sweep(path, spec_text('beam = ["dichroic", 0.8]\nmag = [3.0, 9.0]'))
    write_heatmaps(path)
    arr, axes = read_heatmap(path, "wfe_nm")
    assert list(axes) == ["mag", "beam"]                     # spec (AXES_ORDER) order
    assert list(axes["beam"]) == ["dichroic", "grey:0.8"]
    rows = results_rows(path)
    for job in grid:
        assert arr[cell_of(job, spec)] == rows[job.key]["wfe_nm"]
    with h5py.File(path, "r") as f:
        assert f["heatmaps/wfe_nm"].dims[1][0].name == "/grid/beam"


def test_rewrites_in_place_do_not_grow_the_file_and_follow_new_results(tmp_path):
    text = spec_text("mag = [3.0, 5.0, 7.0, 9.0]\nsplit = [0.5, 0.8]\nstages = [1, 2]")
    sizes = {}
    for every_batch in (True, False):
        path = tmp_path / f"grow-{every_batch}.h5"
        spec, grid = make_sweep(path, text, skip=set(range(16)))     # nothing finished yet
        write_heatmaps(path)
        assert (read_heatmap(path, "status")[0] == -1).all()
        rng = np.random.default_rng(1)
        for job in grid:                              # one job per batch, as the executor
            hdf5.append_records(path, [synthetic_record(job, rng)])
            if every_batch:
                write_heatmaps(path)
                arr, _ = read_heatmap(path, "wfe_nm")
                assert np.isfinite(arr).sum() == job.index + 1
        write_heatmaps(path)
        sizes[every_batch] = path.stat().st_size
        with h5py.File(path, "r") as f:
            hm_bytes = sum(f["heatmaps"][n].id.get_storage_size() for n in f["heatmaps"])
    # 16 rewrites cost no more than one set of tables: datasets are overwritten in place
    assert sizes[True] - sizes[False] < 2 * hm_bytes
    before = sizes[False]
    for _ in range(3):
        write_heatmaps(path)                            # already current: nothing written
    assert path.stat().st_size == before


def test_a_repeated_key_uses_its_last_row(tmp_path):
    path = tmp_path / "dup.h5"
    spec, grid = make_sweep(path, spec_text("mag = [3.0, 9.0]"))
    rec = synthetic_record(grid[1], np.random.default_rng(3))
    rec["wfe_nm"] = 123.25
    hdf5.append_records(path, [rec])
    write_heatmaps(path)
    assert read_heatmap(path, "wfe_nm")[0][1] == 123.25


def test_readers_compute_missing_or_stale_heatmaps_read_only(tmp_path):
    path = tmp_path / "stale.h5"
    spec, grid = make_sweep(path, spec_text("mag = [3.0, 9.0]\nstages = [1, 2]"), skip={3})
    computed = compute_heatmaps(path)
    with h5py.File(path, "r") as f:
        assert "heatmaps" not in f                      # readers never write
    arr, axes = read_heatmap(path, "wfe_nm")
    np.testing.assert_array_equal(arr, computed.maps["wfe_nm"])
    write_heatmaps(path)
    hdf5.append_records(path, [synthetic_record(grid[3], np.random.default_rng(4))])
    # /heatmaps is now stale: the reader recomputes and sees the new job
    assert read_heatmaps(path).status[1, 1] == 0
    with h5py.File(path, "r") as f:
        assert f["heatmaps/status"][1, 1] == -1
    c, axes = read_heatmap(path, "contrast")
    assert list(axes) == ["mag", "stages", "separation_lambda_d"] and c.shape == (2, 2, N_SEP)
    with pytest.raises(KeyError, match="no heatmap 'nope'"):
        read_heatmap(path, "nope")


def test_factor_sweep_before_its_grid_is_known_is_all_missing(tmp_path):
    """In phase 1 of a gain-factor sweep /jobs holds search jobs only."""
    text = spec_text("mag = [3.0]\ngain1_factor = [0.5, 1.0]\ngain2_factor = [1.0]")
    spec = parse_spec_text(text, "syn.toml")
    s1 = search1_jobs(spec, n_grid_jobs(spec))
    path = tmp_path / "phase1.h5"
    attrs = dict(provenance(text, 2, "syn"), axes=json.dumps(list(spec.axes)))
    hdf5.create_file(path, attrs, grid_axes(spec), jobs_table(s1))
    rng = np.random.default_rng(0)
    hdf5.append_records(path, [synthetic_record(j, rng) for j in s1])
    write_heatmaps(path)
    hm = read_heatmaps(path)
    assert hm.shape == (1, 2, 1) and (hm.status == -1).all()
    assert np.isnan(hm.maps["wfe_nm"]).all() and "gain1_opt" not in hm.maps


def test_build_heatmaps_pure_cases():
    # no axes: the one job is the one cell (the single-result file of `simulate`)
    hm = build_heatmaps({}, {"key": np.array(["a"], object)},
                        {"key": np.array(["a"], object), "status": np.array(["ok"], object),
                         "wfe_nm": np.array([80.0])})
    assert hm.shape == () and float(hm.maps["wfe_nm"]) == 80.0 and int(hm.status) == 0
    # an unknown status counts as failed; non-grid jobs are ignored
    jobs = {"key": np.array(["a", "b", "s"], object), "kind": np.array(["grid", "grid",
                                                                         "search1"], object),
            "i_mag": np.array([0, 1, 0])}
    res = {"key": np.array(["s", "b", "a"], object),
           "status": np.array(["ok", "weird", "ok"], object), "wfe_nm": np.array([1., 2., 3.])}
    hm = build_heatmaps({"mag": [3.0, 9.0]}, jobs, res)
    np.testing.assert_array_equal(hm.status, [0, 2])
    np.testing.assert_array_equal(hm.maps["wfe_nm"], [3.0, np.nan])
    assert hm.counts() == {"missing": 0, "ok": 1, "diverged": 0, "failed": 1}
    with pytest.raises(ValueError, match="i_mag"):
        build_heatmaps({"mag": [3.0]}, jobs, res)
