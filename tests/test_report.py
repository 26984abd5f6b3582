"""``cao-sweep report``: every figure a sweep's axes allow, each a valid PNG linked from
index.html with its CSV; partial, empty and axis-less files; the best-configuration table;
the selection rules; bad input as one-line errors.  Synthetic results files (no simulation)
except one real tiny sweep (slow)."""

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
from conftest import SMALL_SYSTEM, run_cli
from matplotlib.image import imread
from test_heatmaps import make_sweep, spec_text, synthetic_record

from caosweep.report import build_report, default_out_dir, load_sweep
from caosweep.report.figures import plan
from caosweep.report.select import best_index, gather, reduced_status
from caosweep.report.tables import best_table, to_markdown
from caosweep.store import hdf5
from caosweep.store.heatmaps import write_heatmaps
from caosweep.sweep.spec import SpecError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links = set()

    def handle_starttag(self, tag, attrs):
        for k, v in attrs:
            if k in ("href", "src") and v and not v.startswith("#"):
                self.links.add(v)


def links(index: Path) -> set[str]:
    p = _Links()
    p.feed(index.read_text(encoding="utf-8"))
    return p.links


def check_report(rep) -> set[str]:
    """Every figure is a valid, non-trivial PNG linked from index.html, with its CSV; every
    local link resolves; no figure crashed.  Returns the figure names."""
    found = links(rep.index)
    for f in rep.figures:
        png = rep.out_dir / f.png
        assert png.read_bytes()[:8] == PNG_MAGIC
        img = imread(png)
        assert img.shape[0] > 200 and img.shape[1] > 300
        assert img[..., :3].std() > 0.05                      # not a blank canvas
        assert f.png in found and f.csv in found
        assert len(pd.read_csv(rep.out_dir / f.csv)) > 0
    for link in found:
        assert (rep.out_dir / link).is_file(), link
    for name in ("summary.csv", "summary.md", "heatmaps.csv"):
        assert name in found
    assert not [n for n in rep.notes if "could not be drawn" in n], rep.notes
    return {f.name for f in rep.figures}


FULL_AXES = ("mag = [3.0, 9.0]\nr0 = [0.1, 0.157]\nsplit = [0.5, 0.8]\n"
             "gain1 = [0.3, 0.5]\ngain2 = [0.4, 0.6]\nstages = [1, 2]")


@pytest.fixture(scope="module")
def full_sweep(tmp_path_factory):
    path = tmp_path_factory.mktemp("full") / "full.h5"
    make_sweep(path, spec_text(FULL_AXES, name="full"))
    write_heatmaps(path)
    return path


@pytest.fixture(scope="module")
def full_report(full_sweep):
    return build_report(full_sweep, full_sweep.parent / "rep")


def test_full_sweep_has_every_figure_its_axes_allow(full_report):
    rep = full_report
    names = check_report(rep)
    assert names == {"split_vs_mag", "wfe_vs_mag", "contrast_vs_mag", "wfe_vs_time",
                     "contrast_psf_1", "contrast_psf_2",
                     "gains_r0-0.1_split-0.5", "gains_r0-0.1_split-0.8",
                     "gains_r0-0.157_split-0.5", "gains_r0-0.157_split-0.8"}
    html = rep.index.read_text()
    assert "SplitVSMag" in html and "OptiGainCheck" in html and "RMS_STG1_STG2" in html
    assert "git_commit" in html and "[axes]" in html               # provenance + spec text
    absent = " ".join(rep.notes)
    assert "OpticalGain: not drawn" in absent and "CORRCOEFF: not drawn" in absent
    assert len(rep.summary) == 4                                  # (r0, mag) pairs


def test_split_vs_mag_csv_marks_the_best_split_per_magnitude(full_sweep, full_report):
    rep = full_report
    df = pd.read_csv(rep.out_dir / "split_vs_mag.csv")
    for (_, _), grp in df.groupby(["panel", "mag"]):
        assert grp["best_split_for_mag"].sum() == 1
        assert grp.loc[grp["best_split_for_mag"], "wfe_nm"].iloc[0] == grp["wfe_nm"].min()
    # each cell is the best CAO job over the gains: compare with the jobs table
    t = hdf5.read_table(full_sweep)
    cao = t[t["stages"] == 2]
    for _, row in df.iterrows():
        r0 = float(row["panel"].split("=")[1].split()[0])
        sel = cao[np.isclose(cao["r0"], r0) & (cao["mag"] == row["mag"])
                  & (cao["split"] == row["split"])]
        assert row["wfe_nm"] == pytest.approx(sel["wfe_nm"].min(), rel=1e-5)


def test_gain_heatmap_marks_individual_and_joint_optimum(full_sweep, full_report):
    rep = full_report
    df = pd.read_csv(rep.out_dir / "gains_r0-0.1_split-0.8.csv")
    t = hdf5.read_table(full_sweep)
    for mag, grp in df.groupby("mag"):
        assert grp["joint_optimum"].sum() == 1 and grp["individual_optimum"].sum() == 1
        joint = grp[grp["joint_optimum"]].iloc[0]
        assert joint["wfe_nm"] == grp["wfe_nm"].min()
        # individual: the stage-1 gain of lowest stage-1 WFE, then the best stage-2 gain
        sub = t[(t["stages"] == 2) & np.isclose(t["r0"], 0.1) & (t["mag"] == mag)
                & (t["split"] == 0.8)]
        g1 = sub.groupby("gain1")["wfe_stage1_nm"].mean().idxmin()
        g2 = sub[sub["gain1"] == g1].set_index("gain2")["wfe_nm"].idxmin()
        ind = grp[grp["individual_optimum"]].iloc[0]
        assert (ind["gain1"], ind["gain2"]) == (g1, g2)


def test_best_table_is_the_lowest_wfe_cao_job_and_its_improvement(full_sweep):
    data = load_sweep(full_sweep)
    tab = best_table(data)
    t = hdf5.read_table(full_sweep)
    for _, row in tab.iterrows():
        at = t[np.isclose(t["r0"], row["r0_m"]) & (t["mag"] == row["mag_I"])]
        cao = at[at["stages"] == 2]
        best = cao.loc[cao["wfe_nm"].idxmin()]
        st1 = at[at["stages"] == 1]
        best1 = st1.loc[st1["wfe_nm"].idxmin()]
        assert row["wfe_cao_nm"] == best["wfe_nm"]
        assert (row["gain1"], row["gain2"]) == (best["gain1"], best["gain2"])
        pct = round(best["split"] * 100)
        assert row["beam"] == f"grey {pct}/{round(100 - best['split'] * 100)}"
        assert row["contrast_40mas_cao"] == best["contrast_40mas"]
        assert row["wfe_improvement"] == pytest.approx(best1["wfe_nm"] / best["wfe_nm"])
        assert row["contrast_improvement"] == pytest.approx(
            best1["contrast_40mas"] / best["contrast_40mas"])
        assert row["jobs_ok"] == "16/16"
    md = to_markdown(tab)
    assert md.count("\n") == len(tab) + 2 and "| r0_m | mag_I |" in md


def test_gain_factor_and_beam_sweeps(tmp_path):
    path = tmp_path / "fac.h5"
    make_sweep(path, spec_text('mag = [3.0, 7.0, 9.0]\nbeam = ["dichroic", 0.8]\n'
                               'gain1_factor = [0.5, 1.0]\ngain2_factor = [1.0, 1.5]'))
    rep = build_report(path, tmp_path / "rep")
    names = check_report(rep)
    assert {"gains_beam-dichroic", "gains_beam-grey0.8", "wfe_vs_mag",
            "contrast_vs_mag", "contrast_psf_1", "contrast_psf_2"} <= names
    assert "split_vs_mag" not in names
    df = pd.read_csv(rep.out_dir / "gains_beam-dichroic.csv")
    ind = df[df["individual_optimum"]]                     # factors 1 x 1 = the optimum
    assert len(ind) == 3 and (ind["gain1_factor"] == 1).all() and (ind["gain2_factor"] == 1).all()
    assert (ind["gain1"] == 0.5).all()                      # opt1 of make_sweep
    # no stages axis: the stage-1 curve is the stage-1 residual inside the CAO runs
    wv = pd.read_csv(rep.out_dir / "wfe_vs_mag.csv")
    assert set(wv["system"]) == {"CAO (stage 1 + stage 2)",
                                 "stage 1 (residual inside the CAO runs)"}
    assert set(wv["beam"]) == {"dichroic (J to stage 1, I to stage 2)", "grey 80/20"}


def test_partial_sweep_reports_what_is_there(tmp_path):
    path = tmp_path / "part.h5"
    fail, diverge = {1}, {7}          # CAO jobs (stage-1 jobs share keys over gain2)
    spec, grid = make_sweep(
        path, spec_text(FULL_AXES, name="part"), skip=set(range(10, 64)),
        status_of=lambda j: "failed" if j.index in fail else
        "diverged" if j.index in diverge else "ok")
    rep = build_report(path, tmp_path / "rep")          # no /heatmaps: computed on read
    names = check_report(rep)
    assert "split_vs_mag" in names and "wfe_vs_mag" in names
    notes = " ".join(rep.notes)
    # stage-1-alone jobs ignore gain2, so they share keys across the gain2 axis: a skipped
    # cell whose key equals a finished one's is not missing
    done_keys = {j.key for j in grid if j.index < 10}
    n_missing = sum(j.key not in done_keys for j in grid)
    assert f"Partial sweep: {n_missing} of 64 grid cells" in notes
    assert "1 grid jobs failed and 1 diverged" in notes
    html = rep.index.read_text()
    assert "synthetic failure" in html                    # the failed job's message
    sv = pd.read_csv(rep.out_dir / "split_vs_mag.csv")
    assert sv["wfe_nm"].isna().any() and sv["wfe_nm"].notna().any()
    assert (rep.summary["jobs_ok"] != "16/16").any()


def test_sweep_with_nothing_finished_and_file_without_axes(tmp_path):
    path = tmp_path / "empty.h5"
    make_sweep(path, spec_text("mag = [3.0, 9.0]\nstages = [1, 2]"), skip={0, 1, 2, 3})
    rep = build_report(path, tmp_path / "rep0")
    check_report(rep)
    assert rep.figures == [] and "No figure could be drawn" in rep.index.read_text()
    assert any("4 of 4 grid cells" in n for n in rep.notes)
    # a single-job file as `cao-sweep simulate` writes it: no axes, no kind column
    one = tmp_path / "one.h5"
    spec, grid = make_sweep(tmp_path / "src.h5", spec_text("mag = [7.0]"))
    job = grid[0]
    hdf5.create_file(one, {"axes": "[]", "sweep_name": "simulate", "spec_text": "{}"}, {},
                     {"key": [job.key], "index": [0], "seed": [1], "mag": [7.0], "r0": [0.157],
                      "beam": ["grey"], "split": [0.8], "gain1": [0.5], "gain2": [0.5],
                      "stages": [2]})
    hdf5.append_records(one, [synthetic_record(job, np.random.default_rng(0))])
    rep = build_report(one, tmp_path / "rep1")
    names = check_report(rep)
    assert {"contrast_psf_1", "wfe_vs_time"} <= names and len(rep.summary) == 1


def test_optional_optical_gains_and_speckle_are_plotted_when_present(tmp_path):
    path = tmp_path / "og.h5"
    spec, grid = make_sweep(path, spec_text("mag = [3.0, 9.0]\nr0 = [0.1, 0.157]"))
    # the layout the optical-gain / speckle outputs may take (written here by hand)
    with h5py.File(path, "a") as f:
        n = f["results/key"].shape[0]
        modes = np.arange(1, 21)
        f["results"].create_dataset("optical_gains", data=np.array(
            [0.95 - 0.1 * (k % 2) - 0.004 * modes for k in range(n)]))
        g = f.create_group("speckle")
        lag = np.arange(1, 200) * 2.5e-4
        g.create_dataset("lag_s", data=lag).attrs["units"] = "s"
        for run, tau in (("stage1", 0.15), ("cao", 0.004)):
            g.create_dataset(f"{run}/A1", data=np.exp(-lag / tau))
    rep = build_report(path, tmp_path / "rep")
    names = check_report(rep)
    assert {"optical_gains", "speckle"} <= names
    og = pd.read_csv(rep.out_dir / "optical_gains.csv")
    assert og["mode"].max() == 20
    sp = pd.read_csv(rep.out_dir / "speckle.csv")
    assert set(sp["curve"]) == {"stage1/A1", "cao/A1"}
    # an unknown /speckle layout is a note, not an error
    with h5py.File(path, "a") as f:
        del f["speckle/lag_s"]
    rep = build_report(path, tmp_path / "rep2")
    assert any("layout is not recognised" in n for n in rep.notes)


def test_plan_names_what_each_absent_figure_needs(tmp_path):
    path = tmp_path / "p.h5"
    make_sweep(path, spec_text("r0 = [0.1, 0.157]\nstages = [1, 2]"))
    why = {label: reason for label, func, reason in plan(load_sweep(path)) if func is None}
    assert why["SplitVSMag"] == "needs the axes split and mag"
    assert "gain1 and gain2" in why["OptiGainCheck"]
    assert why["RMS_STG1_STG2"] == "needs the axis mag"
    assert "contrast_and_psf" not in why


# ---- pure selection --------------------------------------------------------------------
def test_best_index_gather_and_reduced_status():
    axes = ["mag", "split", "gain"]
    wfe = np.array([[[5.0, 3.0], [4.0, np.nan]],
                    [[np.nan, np.nan], [9.0, 7.0]]])
    idx = best_index(wfe, axes, ["mag"], {})
    np.testing.assert_array_equal(idx, [[0, 0, 1], [1, 1, 1]])
    np.testing.assert_array_equal(gather(wfe, idx), [3.0, 7.0])
    idx = best_index(wfe, axes, ["split", "mag"], {"gain": 1})
    np.testing.assert_array_equal(gather(wfe, idx), [[3.0, np.nan], [np.nan, 7.0]])
    assert (idx[0, 1] == -1).all()
    curves = np.arange(wfe.size * 3, dtype=float).reshape(wfe.shape + (3,))
    np.testing.assert_array_equal(gather(curves, best_index(wfe, axes, [], {"mag": 1})),
                                  curves[1, 1, 1])
    status = np.array([[[0, 0], [0, -1]], [[2, 1], [0, 0]]])
    lab = reduced_status(status, axes, ["mag", "split"], {})
    assert lab[1, 0] == "diverged" and lab[0, 1] == "n/a"
    lab = reduced_status(status, axes, ["split", "mag"], {"gain": 1})
    assert lab[1, 0] == "missing"
    with pytest.raises(ValueError):
        best_index(wfe, axes, ["mag"], {"mag": 0})


# ---- errors and the command line -------------------------------------------------------
def test_bad_input_is_a_one_line_spec_error(tmp_path):
    with pytest.raises(SpecError, match="no such results file"):
        build_report(tmp_path / "nope.h5", tmp_path / "r")
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    with pytest.raises(SpecError, match="cannot be opened as HDF5"):
        build_report(junk, tmp_path / "r")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = [1, 2]
    with pytest.raises(SpecError, match="not a cao-sweep results file") as e:
        build_report(other, tmp_path / "r")
    assert "\n" not in str(e.value)


def test_cli_report_default_dir_and_exit_codes(full_sweep, tmp_path):
    assert default_out_dir("results/default.h5") == Path("results/default-report")
    p = run_cli(["report", full_sweep], cwd=tmp_path)
    assert p.code == 0, p.err
    out = tmp_path / "results" / "full-report"
    assert re.search(r"index\.html: 10 figures", p.out) and (out / "index.html").is_file()
    bad = run_cli(["report", tmp_path / "missing.h5"])
    assert bad.code == 2
    assert bad.err.strip().count("\n") == 0 and "no such results file" in bad.err


@pytest.mark.slow
def test_real_tiny_sweep_writes_heatmaps_and_reports(tmp_path):
    """A real two-job sweep through the executor (which keeps /heatmaps current)."""
    system = "\n".join(f"{k} = {json.dumps(v)}" for k, v in SMALL_SYSTEM.items())
    spec = tmp_path / "t.toml"
    spec.write_text('[sweep]\nname = "t"\nseed = 1\nduration_s = 0.03\nburn_in_s = 0.01\n'
                    f'[system]\n{system}\n[axes]\nmag = [4.0, 9.0]\nstages = [2]\n')
    out = tmp_path / "t.h5"
    r = run_cli(["run", spec, "--out", out, "--jobs", "1", "--quiet"],
                env={"CAOSWEEP_CACHE": tmp_path / "cache"})
    assert r.code == 0, r.err
    with h5py.File(out, "r") as f:
        assert f["heatmaps/wfe_nm"].shape == (2, 1)
        assert (f["heatmaps/status"][()] == 0).all()
        np.testing.assert_array_equal(np.sort(f["heatmaps/wfe_nm"][()].ravel()),
                                      np.sort(f["results/wfe_nm"][()]))
    rep = build_report(out, tmp_path / "rep")
    assert {"wfe_vs_mag", "contrast_vs_mag", "contrast_psf_1"} <= check_report(rep)
