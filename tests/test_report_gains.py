"""report.figures.gains: the OptiGainCheck heatmaps mark the optima recorded in /optima
(individual and joint) at their own gains (synthetic results files, no simulation)."""

import math

import numpy as np
import pandas as pd
import pytest
from test_heatmaps import make_sweep, spec_text

from caosweep.report import build_report, load_sweep
from caosweep.report.figures import gains
from caosweep.report.select import best_index
from caosweep.store import hdf5
from caosweep.store.heatmaps import read_optima, write_heatmaps

# gain1 factors in spec (not sorted) order, gain2 factors ascending
AXES = ('mag = [3.0, 9.0]\nsplit = [0.8]\ngain1_factor = [1.0, 0.8, 0.6]\n'
        'gain2_factor = [1.0, 1.25, 1.5]\nstages = [2]')


def test_axis_position_interpolates_extrapolates_and_clips():
    vals = [1.0, 0.8, 0.6]                          # cells 0, 1, 2
    assert gains.axis_position(vals, 0.8) == (pytest.approx(1.0), True)
    assert gains.axis_position(vals, 0.7) == (pytest.approx(1.5), True)
    assert gains.axis_position(vals, 0.95) == (pytest.approx(0.25), True)
    assert gains.axis_position(vals, 1.05) == (pytest.approx(-0.25), True)   # in cell 0
    assert gains.axis_position(vals, 1.3) == (pytest.approx(-0.5), False)    # clipped
    assert gains.axis_position(vals, 0.2) == (pytest.approx(2.5), False)
    assert gains.axis_position([1.0], 1.0) == (0.0, True)
    assert gains.axis_position([1.0], 1.2) == (0.0, False)
    p, inside = gains.axis_position(vals, math.nan)
    assert math.isnan(p) and not inside


def _with_joint(path):
    """Add the joint optimum of the coordinate descent to /optima: at I = 3 inside the
    grid (gain1 factor 0.7, gain2 factor 1.25), at I = 9 outside it (gain1 factor 0.4)."""
    opt = read_optima(path)
    cols = {c: list(opt[c]) for c in opt}
    g1 = np.asarray(cols["gain1_opt"], float)
    g2 = np.asarray(cols["gain2_opt"], float)
    faint = np.asarray(cols["mag"], float) > 5
    cols["gain1_joint"] = list(np.where(faint, 0.4, 0.7) * g1)
    cols["gain2_joint"] = list(1.25 * g2)
    cols["wfe_opt_nm"] = [120.0] * len(g1)
    cols["wfe_joint_nm"] = list(np.where(faint, 111.0, 101.0))
    hdf5.write_optima(path, cols)
    write_heatmaps(path)


def _panel_full(data, mag_index: int):
    fixed = {"mag": mag_index, "r0": 0, "split": 0, "stages": 0}
    fixed = {k: v for k, v in fixed.items() if data.has_axis(k)}
    return best_index(np.zeros(data.hm.shape), data.axes, ["gain1_factor", "gain2_factor"],
                      fixed)


def test_optimum_markers_from_optima(tmp_path):
    path = tmp_path / "g.h5"
    make_sweep(path, spec_text(AXES))
    data = load_sweep(path)
    # /optima without a joint optimum: only the individual one, at factors 1 x 1
    m = gains.optimum_markers(data, "gain1_factor", "gain2_factor", _panel_full(data, 0))
    assert set(m) == {"individual"}
    assert (m["individual"]["y"], m["individual"]["x"]) == (0.0, 0.0)
    assert m["individual"]["gain1"] == 0.5 and m["individual"]["inside"]
    _with_joint(path)
    data = load_sweep(path)
    bright = gains.optimum_markers(data, "gain1_factor", "gain2_factor", _panel_full(data, 0))
    faint = gains.optimum_markers(data, "gain1_factor", "gain2_factor", _panel_full(data, 1))
    j = bright["joint"]
    assert (j["y"], j["x"]) == (pytest.approx(1.5), pytest.approx(1.0)) and j["inside"]
    assert j["gain1"] == pytest.approx(0.35) and j["wfe_nm"] == 101.0
    j = faint["joint"]                           # factor 0.4: below the grid, at its edge
    assert (j["y"], j["x"]) == (pytest.approx(2.5), pytest.approx(1.0)) and not j["inside"]
    assert faint["individual"]["gain2"] == 0.4   # opt2 of make_sweep at I = 9


def test_heatmap_draws_the_joint_optimum_marker(tmp_path, monkeypatch):
    path = tmp_path / "g.h5"
    make_sweep(path, spec_text(AXES))
    _with_joint(path)
    figs = []
    real = gains.save_figure

    def keep(fig, out_dir, name, df):
        figs.append((name, fig))
        return real(fig, out_dir, name, df)

    monkeypatch.setattr(gains, "save_figure", keep)
    rep = build_report(path, tmp_path / "rep")
    name = "gains_r0-0.157_split-0.8" if any(
        f.name == "gains_r0-0.157_split-0.8" for f in rep.figures) else "gains_split-0.8"
    fig = dict(figs)[name]
    panels = [ax for ax in fig.axes if ax.get_visible() and ax.get_title().startswith("I =")]
    assert len(panels) == 2
    for ax, (y, x, filled) in zip(panels, ((1.5, 1.0, True), (2.5, 1.0, False))):
        joint = [ln for ln in ax.lines if ln.get_gid() == "joint_optimum_marker"]
        ind = [ln for ln in ax.lines if ln.get_gid() == "individual_optimum_marker"]
        assert len(joint) == 1 and len(ind) == 1
        assert joint[0].get_xdata()[0] == pytest.approx(x)
        assert joint[0].get_ydata()[0] == pytest.approx(y)
        assert (joint[0].get_markerfacecolor() != "none") == filled
        assert ind[0].get_xdata()[0] == 0.0 and ind[0].get_ydata()[0] == 0.0
        assert "joint search" in ax.get_title()
    labels = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    assert any("joint optimum of the coordinate descent" in t for t in labels)
    df = pd.read_csv(rep.out_dir / f"{name}.csv")
    mk = df[df["marker"] == "joint (/optima)"].sort_values("mag")
    assert list(mk["marker_y"]) == pytest.approx([1.5, 2.5])
    assert list(mk["marker_inside"]) == [True, False]
    assert list(mk["wfe_nm"]) == [101.0, 111.0]


def test_heatmap_without_optima_has_no_markers(tmp_path, monkeypatch):
    path = tmp_path / "g.h5"
    make_sweep(path, spec_text('mag = [3.0]\ngain1 = [0.3, 0.5]\ngain2 = [0.4, 0.6]\n'
                               'stages = [2]'))
    figs = []
    monkeypatch.setattr(gains, "save_figure",
                        lambda fig, *a: figs.append(fig) or ("x.png", "x.csv"))
    gains.fig_gains(load_sweep(path), tmp_path, [])
    assert figs
    for ax in figs[0].axes:
        assert not [ln for ln in ax.lines if str(ln.get_gid()).endswith("_optimum_marker")]
