"""Fig. "OptiGainCheck": WFE over the two stages' gains, with the individual and the joint
optimum."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.lines import Line2D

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
                ax.set_yticks(range(n1), _gain_ticks(data, g1ax, "gain1", full, 0), fontsize=7)
                ax.set_xticks(range(n2), _gain_ticks(data, g2ax, "gain2", full, 1), fontsize=7)
                ax.set_ylabel("stage-1 gain")
                ax.set_xlabel("stage-2 gain")
                iv = vals[ind] if ind is not None else math.nan
                jv = vals[joint] if joint is not None else math.nan
                head = f"I = {mag:g}" if mag is not None else "all jobs"
                ax.set_title(f"{head}: indiv. {fmt_value(iv, ' nm')}, joint {fmt_value(jv, ' nm')}",
                             fontsize=9)
                g1 = gather_objects(data.job_values("gain1"), full)
                g2 = gather_objects(data.job_values("gain2"), full)
                for (i, j), v in np.ndenumerate(vals):
                    rows.append({"r0": r0_label, "beam": var_label, "mag": mag,
                                 g1ax: data.values(g1ax)[i], g2ax: data.values(g2ax)[j],
                                 "gain1": g1[i, j], "gain2": g2[i, j], "wfe_nm": v,
                                 "individual_optimum": ind == (i, j),
                                 "joint_optimum": joint is not None and tuple(joint) == (i, j)})
            for ax in axs[len(mags):]:
                ax.set_visible(False)
            if not drawn:
                notes.append(f"OptiGainCheck ({r0_label}, {var_label}): no finished job yet.")
                continue
            fig.legend(handles=[
                Line2D([], [], marker="s", ls="", mfc="none", mec="red", mew=3, ms=11,
                       label="individual optimum (each stage on its own)"),
                Line2D([], [], marker="s", ls="", mfc="none", mec="limegreen", mew=2.2, ms=9,
                       label="joint optimum (lowest WFE)")],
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
                   + "; green: joint optimum.")
            outs.append(FigureOut(name, f"WFE vs gains ({r0_label}, {var_label})", cap,
                                  "OptiGainCheck", png, csv))
    return outs
