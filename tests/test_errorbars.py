"""report.errorbars: error bars in the report, significance in the summary table, no
heatmap from a degenerate gain grid (synthetic results files, no simulation)."""

import h5py
import numpy as np
import pandas as pd
from test_heatmaps import make_sweep, spec_text

from caosweep.report import build_report, load_sweep
from caosweep.report.errorbars import degenerate_gain_grid, significant
from caosweep.report.figures import plan
from caosweep.store.heatmaps import write_heatmaps

AXES = "mag = [3.0, 9.0]\ngain1_factor = [1.0]\ngain2_factor = [1.0]\nstages = [1, 2]"


def _with_errors(path, wfe_se_nm: float):
    """Give every row of a synthetic file a WFE and contrast error."""
    with h5py.File(path, "a") as f:
        r = f["results"]
        n = r["key"].shape[0]
        for name in ("wfe_nm_stderr", "contrast_40mas_stderr"):
            if name in r:
                del r[name]
        r.create_dataset("wfe_nm_stderr", data=np.full(n, wfe_se_nm), maxshape=(None,))
        r.create_dataset("contrast_40mas_stderr", data=0.1 * r["contrast_40mas"][()],
                         maxshape=(None,))
        r.create_dataset("contrast_stderr", data=0.1 * r["contrast"][()],
                         maxshape=(None,) + r["contrast"].shape[1:])
    write_heatmaps(path)


def test_significance():
    assert significant(100.0, 1.0, 110.0, 1.0) is True
    assert significant(100.0, 5.0, 110.0, 5.0) is False      # 10 < 2 * 7.07
    assert significant(100.0, float("nan"), 110.0, 1.0) is None


def test_degenerate_gain_grid_is_a_table_row_and_bars_are_drawn(tmp_path):
    path = tmp_path / "d.h5"
    make_sweep(path, spec_text(AXES))
    _with_errors(path, 0.5)
    data = load_sweep(path)
    assert "1 x 1" in degenerate_gain_grid(data)
    why = {label: reason for label, func, reason in plan(data) if func is None}
    assert "degenerate" in why["OptiGainCheck"]
    rep = build_report(path, tmp_path / "rep")
    names = {f.name for f in rep.figures}
    assert not any(n.startswith("gains") for n in names)
    wv = pd.read_csv(rep.out_dir / "wfe_vs_mag.csv")
    assert (wv["wfe_nm_stderr"] == 0.5).all()
    cp = pd.read_csv(rep.out_dir / "contrast_psf_1.csv")
    assert np.allclose(cp["contrast_stderr"], 0.1 * cp["contrast"])
    s = rep.summary
    assert list(s["wfe_difference"]) == ["better", "better"]   # synthetic CAO 35 % lower
    assert (s["wfe_cao_stderr_nm"] == 0.5).all() and (s["rate2_hz"] == 4000.0).all()
    assert 'class="ns"' not in rep.index.read_text()


def test_non_significant_differences_are_greyed(tmp_path):
    path = tmp_path / "g.h5"
    make_sweep(path, spec_text(AXES))
    _with_errors(path, 200.0)
    rep = build_report(path, tmp_path / "rep")
    assert list(rep.summary["wfe_difference"]) == ["not significant"] * 2
    assert rep.index.read_text().count('class="ns"') == 2 * 4


def test_files_without_errors_still_report(tmp_path):
    path = tmp_path / "old.h5"
    make_sweep(path, spec_text("mag = [3.0, 9.0]\nstages = [1, 2]"))
    rep = build_report(path, tmp_path / "rep")
    assert list(rep.summary["wfe_difference"]) == ["n/a", "n/a"]
    assert pd.read_csv(rep.out_dir / "wfe_vs_mag.csv")["wfe_nm_stderr"].isna().all()


def test_paired_errors_of_jobs_on_the_same_turbulence(tmp_path):
    """With the jobs' WFE series stored, the summary's difference error is the paired one:
    the turbulence common to the CAO and stage-1 jobs cancels, and a difference that the
    per-job errors call not significant is significant."""
    path = tmp_path / "p.h5"
    make_sweep(path, spec_text(AXES))
    _with_errors(path, 200.0)
    rng = np.random.default_rng(1)
    n_frames = 400                                   # 0.4 s at 1 kHz, burn-in 0.05 s
    common = np.cumsum(rng.normal(0, 2.0, n_frames))  # slow common fluctuation [nm]
    with h5py.File(path, "a") as f:
        r = f["results"]
        wfe = r["wfe_nm"][()]
        series = np.zeros((len(wfe), n_frames, 3))
        for i, w in enumerate(wfe):
            x = w + common + rng.normal(0, 0.5, n_frames)
            series[i, :, 1] = series[i, :, 2] = x
        del r["wfe_series_nm"]
        r.create_dataset("wfe_series_nm", data=series, maxshape=(None, n_frames, 3))
        r["segment_s"][...] = 0.05
    rep = build_report(path, tmp_path / "rep")
    s = rep.summary
    assert (s["wfe_difference_stderr_nm"] < 5.0).all()     # paired, not hypot(200, 200)
    assert list(s["wfe_difference"]) == ["better", "better"]
