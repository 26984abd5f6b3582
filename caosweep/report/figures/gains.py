"""Fig. "OptiGainCheck": WFE over the two stages' gains, with the individual and the joint
optimum.

Each panel outlines two grid cells: the individual optimum (red) and the cell of lowest WFE
(green).  Where the file has /optima (gain factor axes: the searches of sweep.gainsearch),
the optima it records for the panel's flux point are also marked at their own gains, which
need not be grid cells (:func:`optimum_markers`): the individual optimum (gain1_opt,
gain2_opt; red +) and, with ``joint_gains``, the joint optimum of the coordinate descent
(gain1_joint, gain2_joint; green star).  A marker whose gains lie outside the grid is drawn
hollow at the edge of the panel.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.lines import Line2D

from caosweep.params import FLUX_POINT
from caosweep.report.data import SweepData
from caosweep.report.figures.common import (
    FigureOut,
    beam_label,
    beam_variants,
    cell_fmt,
    color_norm,
    draw_cells,
    fmt_value,
    new_figure,
    outline_cell,
    r0_panels,
    save_figure,
    split_label,
    stage_views,
    suptitle,
)
from caosweep.report.select import best_index, gather, gather_objects, nearest_index, reduced_status


def gain_axes(data: SweepData) -> tuple[str, str] | None:
    """The sweep's (stage-1, stage-2) gain axes, or None."""
    for pair in (("gain1", "gain2"), ("gain1_factor", "gain2_factor")):
        if data.has_axis(pair[0]) and data.has_axis(pair[1]):
            return pair
    return None


def _individual_cell(data: SweepData, g1ax: str, g2ax: str, fixed: dict,
                     wfe: np.ndarray) -> tuple[int, int] | None:
    """(i_gain1, i_gain2) of the individual optimum within a gain panel, or None."""
    ax1, ax2 = data.values(g1ax), data.values(g2ax)
    if g1ax == "gain1_factor":                 # factors are relative to the optimum
        if np.any(np.isclose(ax1, 1.0)) and np.any(np.isclose(ax2, 1.0)):
            return int(np.argmin(np.abs(ax1 - 1))), int(np.argmin(np.abs(ax2 - 1)))
        return None
    g1o, g2o = data.metric("gain1_opt"), data.metric("gain2_opt")
    if g1o is not None and g2o is not None:
        full = best_index(np.zeros(data.hm.shape), data.axes, [g1ax, g2ax], fixed)
        a, b = gather(g1o, full), gather(g2o, full)
        if np.isfinite(a).any() and np.isfinite(b).any():
            return (nearest_index(ax1, float(np.nanmean(a))),
                    nearest_index(ax2, float(np.nanmean(b))))
    s1 = data.metric("wfe_stage1_nm")             # the paper's individual optimisation:
    if s1 is None:                               # stage 1 on its own WFE, then stage 2
        return None
    full = best_index(np.zeros(data.hm.shape), data.axes, [g1ax, g2ax], fixed)
    s1 = gather(s1, full)
    with np.errstate(all="ignore"):
        per_g1 = np.array([np.nanmean(r) if np.isfinite(r).any() else np.inf for r in s1])
    if not np.isfinite(per_g1).any():
        return None
    i = int(np.argmin(per_g1))
    row = np.where(np.isfinite(wfe[i]), wfe[i], np.inf)
    return (i, int(np.argmin(row))) if np.isfinite(row).any() else None


def _flux_key(mag, r0, beam, split) -> tuple:
    return (round(float(mag), 9), round(float(r0), 9), str(beam), round(float(split), 9))


def _panel_optima(data: SweepData, full: np.ndarray) -> dict | None:
    """The /optima row (as a dict) of the flux point of a panel's grid cells ``full``
    (best_index over the gain axes), or None (no /optima, no job, or no such row)."""
    opt = data.optima
    if opt is None or not len(opt) or not all(c in opt for c in FLUX_POINT):
        return None
    cells = [gather_objects(data.job_values(c), full).ravel() for c in FLUX_POINT]
    fps = {_flux_key(*v) for v in zip(*cells) if all(x is not None for x in v)}
    if len(fps) != 1:                      # no job yet, or a panel over several points
        return None
    fp = fps.pop()
    for row in opt.to_dict("records"):
        if _flux_key(*(row[c] for c in FLUX_POINT)) == fp:
            return row
    return None


def axis_position(values, v: float) -> tuple[float, bool]:
    """(position in cell units, inside) of the value ``v`` on a heatmap axis whose cell
    ``k`` holds ``values[k]`` (any order, distinct): piecewise-linear between the cells,
    extrapolated from the end cells; outside the panel ([-0.5, n - 0.5]) the position is
    clipped to its edge and ``inside`` is False.  NaN -> (NaN, False)."""
    vals = np.asarray(values, float)
    n = len(vals)
    if not math.isfinite(v) or n == 0:
        return math.nan, False
    if n == 1:
        return 0.0, bool(np.isclose(v, vals[0], rtol=1e-6, atol=1e-9))
    order = np.argsort(vals)
    sv, si = vals[order], order.astype(float)
    if v < sv[0]:
        pos = si[0] + (v - sv[0]) * (si[1] - si[0]) / (sv[1] - sv[0])
    elif v > sv[-1]:
        pos = si[-1] + (v - sv[-1]) * (si[-1] - si[-2]) / (sv[-1] - sv[-2])
    else:
        pos = float(np.interp(v, sv, si))
    inside = -0.5 - 1e-9 <= pos <= n - 0.5 + 1e-9
    return float(np.clip(pos, -0.5, n - 0.5)), bool(inside)


def optimum_markers(data: SweepData, g1ax: str, g2ax: str, full: np.ndarray) -> dict:
    """The optima /optima records for a panel's flux point, placed on its axes: name
    ("individual", "joint") -> dict(y, x: positions in cell units on the stage-1 / stage-2
    gain axis (:func:`axis_position`), inside: both inside the panel, gain1, gain2,
    wfe_nm).  On gain factor axes a gain sits at factor = gain / individual optimum (a
    stage-2 optimum of 0, "stage 2 off": factor 1 for a gain of 0).  Empty without
    /optima for the panel; "joint" only where the file has gain1_joint and gain2_joint."""
    row = _panel_optima(data, full)
    if row is None:
        return {}
    g1o, g2o = float(row.get("gain1_opt", math.nan)), float(row.get("gain2_opt", math.nan))
    factors = g1ax.endswith("_factor")

    def coord(g: float, opt: float) -> float:
        if not factors:
            return g
        if opt == 0:
            return 1.0 if g == 0 else math.inf
        return g / opt

    out = {}
    for name, k1, k2, kw in (("individual", "gain1_opt", "gain2_opt", "wfe_opt_nm"),
                             ("joint", "gain1_joint", "gain2_joint", "wfe_joint_nm")):
        g1, g2 = float(row.get(k1, math.nan)), float(row.get(k2, math.nan))
        if not (math.isfinite(g1) and math.isfinite(g2)):
            continue
        y, in1 = axis_position(data.values(g1ax), coord(g1, g1o))
        x, in2 = axis_position(data.values(g2ax), coord(g2, g2o))
        out[name] = {"y": y, "x": x, "inside": in1 and in2, "gain1": g1, "gain2": g2,
                     "wfe_nm": float(row.get(kw, math.nan))}
    return out


#: Marker style of each /optima optimum (optimum_markers): (marker, colour, size, label).
MARKERS = {"individual": ("P", "red", 11, "individual optimum of the searches (/optima)"),
           "joint": ("*", "limegreen", 16, "joint optimum of the coordinate descent "
                                           "(/optima)")}


def draw_optimum_markers(ax, markers: dict) -> None:
    """Draw :func:`optimum_markers` on a panel (gid ``<name>_optimum_marker``)."""
    for name, m in markers.items():
        shape, color, size, _ = MARKERS[name]
        ax.plot([m["x"]], [m["y"]], ls="", marker=shape, ms=size, mec="black", mew=0.8,
                mfc=color if m["inside"] else "none", zorder=5, gid=f"{name}_optimum_marker")


def _gain_ticks(data: SweepData, axis: str, gain_col: str, full: np.ndarray,
                along: int) -> list[str]:
    values = data.values(axis)
    if not axis.endswith("_factor"):
        return [f"{v:g}" for v in values]
    gains = gather_objects(data.job_values(gain_col), full)
    out = []
    for k, f in enumerate(values):
        line = gains[k, :] if along == 0 else gains[:, k]
        g = [float(x) for x in line if x is not None and math.isfinite(float(x))]
        out.append(f"{g[0]:.3g}\n(x{f:g})" if g else f"x{f:g}")
    return out


def fig_gains(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """Stage-1 x stage-2 gain heatmaps of the WFE per magnitude, one figure per r0 and beam
    splitting; individual optimum in red, joint optimum in green (Fig. "OptiGainCheck")."""
    g1ax, g2ax = gain_axes(data)
    views = stage_views(data, "wfe_nm")
    view = views.get("cao") or views.get("stage1")
    wfe = data.metric("wfe_nm")
    if wfe is None or not np.isfinite(wfe).any():
        notes.append("OptiGainCheck: no finished grid job yet.")
        return []
    if data.has_axis("beam"):
        variants = [(beam_label(b), {"beam": i}, f"beam-{str(b).replace(':', '')}")
                    for i, b in enumerate(data.values("beam"))]
    elif data.has_axis("split"):
        variants = [(f"grey {split_label(s)}", {"split": i}, f"split-{s:g}")
                    for i, s in enumerate(data.values("split"))]
    else:
        variants = [(beam_variants(data)[0][0], {}, "")]
    mags = list(enumerate(data.values("mag"))) if data.has_axis("mag") else [(None, None)]
    outs = []
    for r0_label, r0_fixed in r0_panels(data):
        for var_label, var_fixed, var_tag in variants:
            ncol = min(3, len(mags))
            nrow = math.ceil(len(mags) / ncol)
            n1, n2 = len(data.values(g1ax)), len(data.values(g2ax))
            fig = new_figure(0.6 + ncol * (1.6 + 0.75 * n2), 1.3 + nrow * (0.9 + 0.5 * n1))
            axs = fig.subplots(nrow, ncol, squeeze=False).ravel()
            rows = []
            drawn = 0
            have_markers: set = set()
            for ax, (mi, mag) in zip(axs, mags):
                fixed = {**r0_fixed, **var_fixed, **view.fixed}
                if mi is not None:
                    fixed["mag"] = mi
                idx = best_index(wfe, data.axes, [g1ax, g2ax], fixed)
                vals = gather(wfe, idx)
                full = best_index(np.zeros(data.hm.shape), data.axes, [g1ax, g2ax], fixed)
                labels = reduced_status(data.hm.status, data.axes, [g1ax, g2ax], fixed)
                im = draw_cells(ax, vals, labels, color_norm(vals), "magma_r", cell_fmt(vals))
                if np.isfinite(vals).any():
                    fig.colorbar(im, ax=ax, label="WFE [nm RMS]", shrink=0.9)
                ind = _individual_cell(data, g1ax, g2ax, fixed, vals)
                joint = None
                if np.isfinite(vals).any():
                    joint = np.unravel_index(int(np.nanargmin(np.where(np.isfinite(vals), vals,
                                                                       np.inf))), vals.shape)
                    drawn += 1
                if ind is not None:
                    outline_cell(ax, ind[0], ind[1], "red", 3.0)
                if joint is not None:
                    outline_cell(ax, joint[0], joint[1], "limegreen", 2.2, inset=0.1)
                markers = optimum_markers(data, g1ax, g2ax, full)
                draw_optimum_markers(ax, markers)
                have_markers |= set(markers)
                ax.set_yticks(range(n1), _gain_ticks(data, g1ax, "gain1", full, 0), fontsize=7)
                ax.set_xticks(range(n2), _gain_ticks(data, g2ax, "gain2", full, 1), fontsize=7)
                ax.set_ylabel("stage-1 gain")
                ax.set_xlabel("stage-2 gain")
                iv = vals[ind] if ind is not None else math.nan
                jv = vals[joint] if joint is not None else math.nan
                head = f"I = {mag:g}" if mag is not None else "all jobs"
                title = f"{head}: indiv. {fmt_value(iv, ' nm')}, joint {fmt_value(jv, ' nm')}"
                if "joint" in markers:
                    title = (f"{head}: indiv. {fmt_value(iv, ' nm')}, grid min "
                             f"{fmt_value(jv, ' nm')},\njoint search "
                             f"{fmt_value(markers['joint']['wfe_nm'], ' nm')}")
                ax.set_title(title, fontsize=9)
                g1 = gather_objects(data.job_values("gain1"), full)
                g2 = gather_objects(data.job_values("gain2"), full)
                for (i, j), v in np.ndenumerate(vals):
                    rows.append({"r0": r0_label, "beam": var_label, "mag": mag,
                                 g1ax: data.values(g1ax)[i], g2ax: data.values(g2ax)[j],
                                 "gain1": g1[i, j], "gain2": g2[i, j], "wfe_nm": v,
                                 "individual_optimum": ind == (i, j),
                                 "joint_optimum": joint is not None and tuple(joint) == (i, j)})
                for name, m in markers.items():
                    rows.append({"r0": r0_label, "beam": var_label, "mag": mag,
                                 "gain1": m["gain1"], "gain2": m["gain2"], "wfe_nm": m["wfe_nm"],
                                 "individual_optimum": False, "joint_optimum": False,
                                 "marker": f"{name} (/optima)", "marker_y": m["y"],
                                 "marker_x": m["x"], "marker_inside": m["inside"]})
            for ax in axs[len(mags):]:
                ax.set_visible(False)
            if not drawn:
                notes.append(f"OptiGainCheck ({r0_label}, {var_label}): no finished job yet.")
                continue
            fig.legend(handles=[
                Line2D([], [], marker="s", ls="", mfc="none", mec="red", mew=3, ms=11,
                       label="individual optimum (each stage on its own)"),
                Line2D([], [], marker="s", ls="", mfc="none", mec="limegreen", mew=2.2, ms=9,
                       label="joint optimum (lowest WFE)" if "joint" not in have_markers
                       else "lowest WFE on the grid")]
                + [Line2D([], [], ls="", marker=MARKERS[n][0], ms=MARKERS[n][2] * 0.8,
                          mfc=MARKERS[n][1], mec="black", mew=0.8, label=MARKERS[n][3])
                   for n in ("individual", "joint") if n in have_markers],
                loc="outside lower center", ncols=2, fontsize=8, frameon=False)
            suptitle(fig, data, f"{view.label}: WFE vs gains, {r0_label}, {var_label}")
            name = "gains" + "".join(f"_{t}" for t in (
                f"r0-{data.values('r0')[r0_fixed['r0']]:g}" if r0_fixed else "", var_tag) if t)
            png, csv = save_figure(fig, out_dir, name, pd.DataFrame(rows))
            cap = (f"Residual WFE [nm RMS] of the {view.label} against the stage-1 gain (y) "
                   f"and the stage-2 gain (x), one panel per magnitude; {r0_label}, "
                   f"{var_label}. Red: individual optimum"
                   + (" (gain factors 1 x the searched optima)" if g1ax.endswith("_factor")
                      else " (stage-1 gain of lowest stage-1 WFE, then the best stage-2 gain)")
                   + ("; green: joint optimum (lowest WFE)" if "joint" not in have_markers
                      else "; green outline: lowest WFE on the grid; green star: the joint "
                      "optimum of the coordinate descent (joint_gains, /optima)")
                   + ("; red cross: the individual optimum of the searches (/optima)"
                      if "individual" in have_markers else "")
                   + ("; hollow marker: outside the grid, drawn at its edge" if have_markers
                      else "") + ".")
            outs.append(FigureOut(name, f"WFE vs gains ({r0_label}, {var_label})", cap,
                                  "OptiGainCheck", png, csv))
    return outs
