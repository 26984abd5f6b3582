"""The report's figures (matplotlib, Agg): one function per figure of the paper's Sec. 3.

Every figure function takes the :class:`~caosweep.report.data.SweepData` and the output
directory, writes ``<name>.png`` and the plotted data as ``<name>.csv`` next to it, and
returns a list of :class:`FigureOut` (empty when the sweep holds nothing to draw, with the
reason added to ``notes``).  :data:`FIGURES` lists them in report order; :func:`plan` says
which ones the sweep's axes and contents allow.

Conventions shared by the figures (see docs/REPORT.md):

- "CAO" = jobs with ``stages`` = 2, "stage 1 alone" = ``stages`` = 1.  Without a stages
  axis of both values, the stage-1 curve of a WFE figure is the stage-1 residual inside the
  CAO runs (the same loop: stage 1 does not see stage 2).
- Axes a figure does not show are either fixed (one panel or curve per value) or reduced:
  each plotted value is the best (lowest WFE) over them, and every other quantity comes
  from that same job.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle

from caosweep.report.data import PROXIMA_MAG_I, SweepData
from caosweep.report.errorbars import (
    degenerate_gain_grid,
    draw_band,
    draw_errorbars,
    stderr_map,
)
from caosweep.report.searches import fig_gain_searches, has_evaluations
from caosweep.report.select import best_index, gather, gather_objects, nearest_index, reduced_status
from caosweep.store.hdf5 import read_vector
from caosweep.store.heatmaps import read_group, read_rows

STAGE1_COLOR, CAO_COLOR = "tab:blue", "tab:orange"
_DPI = 110


@dataclass(frozen=True)
class FigureOut:
    """One written figure.

    Attributes
    ----------
    name : str
        File stem (``<name>.png``, ``<name>.csv``).
    title : str
        Heading in the report.
    caption : str
        What the figure shows, in which configuration.
    paper : str
        The paper's figure label it follows ("" if none).
    png, csv : str
        File names inside the report directory (``csv`` "" if no data file).
    """

    name: str
    title: str
    caption: str
    paper: str
    png: str
    csv: str = ""


@dataclass(frozen=True)
class View:
    """One system to plot: label, fixed axis indices and the metric / selection criterion."""

    label: str
    fixed: dict
    metric: str
    criterion: str
    color: str
    linestyle: str


# ---------------------------------------------------------------------------------------
# labels
# ---------------------------------------------------------------------------------------
def split_label(split: float) -> str:
    """Grey split as "stage 1 / stage 2" percentages, e.g. 0.8 -> "80/20"."""
    p = int(round(100 * float(split)))
    return f"{p}/{100 - p}"


def beam_label(value) -> str:
    """Label of a beam axis value ("dichroic", "grey:0.8") or a job's beam mode."""
    v = str(value)
    if v == "dichroic":
        return "dichroic (J to stage 1, I to stage 2)"
    if v.startswith("grey:"):
        return f"grey {split_label(float(v.split(':')[1]))}"
    return v


def _fmt(v, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.3g}{unit}"


def _r0_text(r0) -> str:
    return f"r0 = {float(r0):.3g} m"


# ---------------------------------------------------------------------------------------
# views: which jobs make a curve or a panel
# ---------------------------------------------------------------------------------------
def stage_views(data: SweepData, metric: str) -> dict[str, View]:
    """The "stage1" and "cao" views of ``metric`` the sweep can provide (either may be
    absent).  ``metric`` is "wfe_nm", "contrast_40mas" or "contrast" (the curves)."""
    out: dict[str, View] = {}
    stage1_label = "stage 1 alone"
    if data.has_axis("stages"):
        st = [int(s) for s in data.values("stages")]
        if 2 in st:
            out["cao"] = View("CAO (stage 1 + stage 2)", {"stages": st.index(2)}, metric,
                              "wfe_nm", CAO_COLOR, "--")
        if 1 in st:
            out["stage1"] = View(stage1_label, {"stages": st.index(1)}, metric, "wfe_nm",
                                 STAGE1_COLOR, "-")
    else:
        st = data.constant("stages")
        if st is not None and int(st) == 1:
            out["stage1"] = View(stage1_label, {}, metric, "wfe_nm", STAGE1_COLOR, "-")
        else:
            out["cao"] = View("CAO (stage 1 + stage 2)", {}, metric, "wfe_nm", CAO_COLOR,
                              "--")
    if "stage1" not in out and "cao" in out and metric == "wfe_nm" \
            and data.metric("wfe_stage1_nm") is not None:
        out["stage1"] = View("stage 1 (residual inside the CAO runs)", out["cao"].fixed,
                             "wfe_stage1_nm", "wfe_stage1_nm", STAGE1_COLOR, "-")
    return out


def r0_panels(data: SweepData) -> list[tuple[str, dict]]:
    """(label, fixed) per r0 value: one panel each."""
    if data.has_axis("r0"):
        return [(_r0_text(v), {"r0": i}) for i, v in enumerate(data.values("r0"))]
    r0 = data.constant("r0")
    return [(_r0_text(r0) if r0 is not None else "", {})]


def _best_split_index(data: SweepData) -> int:
    """The split of lowest mean WFE over the magnitudes (CAO, else stage 1 alone)."""
    views = stage_views(data, "wfe_nm")
    v = views.get("cao") or views["stage1"]
    keep = ["split"] + [a for a in ("mag", "r0") if data.has_axis(a)]
    idx = best_index(data.metric(v.criterion), data.axes, keep, v.fixed)
    wfe = gather(data.metric(v.criterion), idx).reshape(len(data.values("split")), -1)
    with np.errstate(all="ignore"):
        score = np.array([np.nanmean(r) if np.isfinite(r).any() else np.inf for r in wfe])
    return int(np.argmin(score))


def beam_variants(data: SweepData) -> list[tuple[str, dict, str]]:
    """(label, fixed, marker) per beam splitting to compare: every value of a beam axis
    (crosses for dichroic, circles/squares/triangles for grey); with a split axis, the
    split of lowest mean WFE; otherwise the sweep's one beam splitting."""
    grey_markers = iter("os^vD<>")
    if data.has_axis("beam"):
        out = []
        for i, b in enumerate(data.values("beam")):
            marker = "x" if str(b) == "dichroic" else next(grey_markers, "o")
            out.append((beam_label(b), {"beam": i}, marker))
        return out
    if data.has_axis("split"):
        s = _best_split_index(data)
        label = f"grey {split_label(data.values('split')[s])}"
        if len(data.values("split")) > 1:
            label += " (best mean split)"
        return [(label, {"split": s}, "o")]
    mode, split = data.constant("beam"), data.constant("split")
    if mode == "dichroic":
        return [(beam_label("dichroic"), {}, "x")]
    label = f"grey {split_label(split)}" if split is not None else str(mode or "")
    return [(label, {}, "o")]


def free_axes_note(data: SweepData, shown: list[str], fixed: dict) -> str:
    """Sentence naming the axes a figure reduces by "best WFE" (empty if none)."""
    free = [a for a in data.axes if a not in shown and a not in fixed
            and len(data.values(a)) > 1]
    return f"best over {', '.join(free)} (lowest WFE)" if free else ""


# ---------------------------------------------------------------------------------------
# drawing helpers
# ---------------------------------------------------------------------------------------
def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, out_dir: Path, name: str, df: pd.DataFrame | None) -> tuple[str, str]:
    png = f"{name}.png"
    fig.savefig(out_dir / png, dpi=_DPI)
    csv = ""
    if df is not None:
        csv = f"{name}.csv"
        df.to_csv(out_dir / csv, index=False, float_format="%.6g")
    return png, csv


def _draw_cells(ax, values: np.ndarray, labels: np.ndarray, norm, cmap: str, fmt: str):
    """imshow of ``values`` (rows = y) with each cell's value written in it; NaN cells in
    light grey with their status label ("missing", "failed", ...)."""
    masked = np.ma.masked_invalid(values)
    im = ax.imshow(masked, origin="lower", aspect="auto", norm=norm, interpolation="nearest",
                   cmap=matplotlib.colormaps[cmap].with_extremes(bad="0.88"))
    for (i, j), v in np.ndenumerate(values):
        if np.isfinite(v):
            r, g, b, _ = im.cmap(im.norm(v))
            color = "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"
            ax.text(j, i, format(v, fmt), ha="center", va="center", fontsize=8, color=color)
        else:
            ax.text(j, i, str(labels[i, j]), ha="center", va="center", fontsize=7,
                    color="0.35", style="italic")
    return im


def _cell_fmt(values: np.ndarray) -> str:
    """Cell text format: one decimal when the values span less than 10 nm."""
    fin = values[np.isfinite(values)]
    return ".1f" if fin.size and float(np.ptp(fin)) < 10 else ".0f"


def _outline(ax, i: int, j: int, color: str, lw: float, inset: float = 0.0):
    ax.add_patch(Rectangle((j - 0.5 + inset, i - 0.5 + inset), 1 - 2 * inset, 1 - 2 * inset,
                           fill=False, edgecolor=color, linewidth=lw, zorder=3))


def _norm(values: np.ndarray, log: bool = False):
    fin = values[np.isfinite(values)]
    if log:
        fin = fin[fin > 0]
    if not fin.size:
        return Normalize(0, 1)
    lo, hi = float(fin.min()), float(fin.max())
    if lo == hi:
        lo, hi = (lo / 1.1, hi * 1.1) if log else (lo - 1, hi + 1)
    return LogNorm(lo, hi) if log else Normalize(lo, hi)


def _title(data: SweepData, what: str) -> str:
    dur = data.duration_s
    run = f"{dur:g} s per job" if math.isfinite(dur) else ""
    return f"{what}  [sweep {data.name}" + (f", {run}]" if run else "]")


def _suptitle(fig: Figure, data: SweepData, what: str) -> None:
    """Figure title naming the configuration, wrapped to the figure's width."""
    width = max(40, int(fig.get_figwidth() * 13))
    fig.suptitle(textwrap.fill(_title(data, what), width), fontsize=10)


# ---------------------------------------------------------------------------------------
# SplitVSMag
# ---------------------------------------------------------------------------------------
def fig_split_vs_mag(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """WFE over split ratio x magnitude, one panel per r0, best split per magnitude marked
    (paper, Fig. "SplitVSMag")."""
    views = stage_views(data, "wfe_nm")
    view = views.get("cao") or views.get("stage1")
    wfe = data.metric(view.criterion) if view else None
    if wfe is None or not np.isfinite(wfe).any():
        notes.append("SplitVSMag: no finished job yet.")
        return []
    panels = r0_panels(data)
    splits, mags = data.values("split"), data.values("mag")
    grids, rows = [], []
    for label, fixed in panels:
        f = {**fixed, **view.fixed}
        idx = best_index(wfe, data.axes, ["mag", "split"], f)
        vals = gather(wfe, idx)
        grids.append((label, vals, reduced_status(data.hm.status, data.axes, ["mag", "split"],
                                                  f)))
        for (i, j), v in np.ndenumerate(vals):
            row_best = np.isfinite(vals[i]).any() and j == int(np.nanargmin(
                np.where(np.isfinite(vals[i]), vals[i], np.inf)))
            rows.append({"panel": label, "mag": mags[i], "split": splits[j],
                         "wfe_nm": v, "best_split_for_mag": bool(row_best and np.isfinite(v))})
    norm = _norm(np.concatenate([g[1].ravel() for g in grids]))
    fig = _new_figure(1.8 + (1.4 + 0.85 * len(splits)) * len(panels),
                      max(3.4, 1.9 + 0.45 * len(mags)))
    axs = fig.subplots(1, len(panels), squeeze=False)[0]
    im = None
    for ax, (label, vals, labels) in zip(axs, grids):
        im = _draw_cells(ax, vals, labels, norm, "magma_r", _cell_fmt(vals))
        for i in range(vals.shape[0]):
            if np.isfinite(vals[i]).any():
                _outline(ax, i, int(np.nanargmin(np.where(np.isfinite(vals[i]), vals[i],
                                                          np.inf))), "cyan", 2.5, inset=0.07)
        ax.set_xticks(range(len(splits)), [split_label(s) for s in splits])
        ax.set_yticks(range(len(mags)), [f"{m:g}" for m in mags])
        ax.set_xlabel("grey split, stage 1 / stage 2 [% of I-band light]")
        ax.set_ylabel("guide star magnitude I")
        ax.set_title(label)
    fig.colorbar(im, ax=list(axs), label="WFE [nm RMS]", shrink=0.9)
    fig.legend(handles=[Line2D([], [], marker="s", ls="", mfc="none", mec="cyan", mew=2.5,
                               ms=11, label="best split for the magnitude")],
               loc="outside lower center", fontsize=8, frameon=False)
    note = free_axes_note(data, ["mag", "split", "r0"], view.fixed)
    _suptitle(fig, data, f"WFE vs grey split and magnitude, {view.label}"
                 + (f"; {note}" if note else ""))
    png, csv = _save(fig, out_dir, "split_vs_mag", pd.DataFrame(rows))
    missing = sum(int((~np.isfinite(g[1])).sum()) for g in grids)
    if missing:
        notes.append(f"SplitVSMag: {missing} of {sum(g[1].size for g in grids)} cells have "
                     f"no result yet (grey cells).")
    cap = (f"Residual WFE [nm RMS] of the {view.label} for each grey split ratio (x) and "
           f"I magnitude (y), one panel per r0; the cyan box marks the best split of each "
           f"magnitude. Darker = larger WFE." + (f" Each cell is the {note}." if note else ""))
    return [FigureOut("split_vs_mag", "WFE vs split ratio and magnitude", cap,
                      "SplitVSMag", png, csv)]


# ---------------------------------------------------------------------------------------
# OptiGainCheck
# ---------------------------------------------------------------------------------------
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
            fig = _new_figure(0.6 + ncol * (1.6 + 0.75 * n2), 1.3 + nrow * (0.9 + 0.5 * n1))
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
                im = _draw_cells(ax, vals, labels, _norm(vals), "magma_r", _cell_fmt(vals))
                if np.isfinite(vals).any():
                    fig.colorbar(im, ax=ax, label="WFE [nm RMS]", shrink=0.9)
                ind = _individual_cell(data, g1ax, g2ax, fixed, vals)
                joint = None
                if np.isfinite(vals).any():
                    joint = np.unravel_index(int(np.nanargmin(np.where(np.isfinite(vals), vals,
                                                                       np.inf))), vals.shape)
                    drawn += 1
                if ind is not None:
                    _outline(ax, ind[0], ind[1], "red", 3.0)
                if joint is not None:
                    _outline(ax, joint[0], joint[1], "limegreen", 2.2, inset=0.1)
                ax.set_yticks(range(n1), _gain_ticks(data, g1ax, "gain1", full, 0), fontsize=7)
                ax.set_xticks(range(n2), _gain_ticks(data, g2ax, "gain2", full, 1), fontsize=7)
                ax.set_ylabel("stage-1 gain")
                ax.set_xlabel("stage-2 gain")
                iv = vals[ind] if ind is not None else math.nan
                jv = vals[joint] if joint is not None else math.nan
                head = f"I = {mag:g}" if mag is not None else "all jobs"
                ax.set_title(f"{head}: indiv. {_fmt(iv, ' nm')}, joint {_fmt(jv, ' nm')}",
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
            _suptitle(fig, data, f"{view.label}: WFE vs gains, {r0_label}, {var_label}")
            name = "gains" + "".join(f"_{t}" for t in (
                f"r0-{data.values('r0')[r0_fixed['r0']]:g}" if r0_fixed else "", var_tag) if t)
            png, csv = _save(fig, out_dir, name, pd.DataFrame(rows))
            cap = (f"Residual WFE [nm RMS] of the {view.label} against the stage-1 gain (y) "
                   f"and the stage-2 gain (x), one panel per magnitude; {r0_label}, "
                   f"{var_label}. Red: individual optimum"
                   + (" (gain factors 1 x the searched optima)" if g1ax.endswith("_factor")
                      else " (stage-1 gain of lowest stage-1 WFE, then the best stage-2 gain)")
                   + "; green: joint optimum.")
            outs.append(FigureOut(name, f"WFE vs gains ({r0_label}, {var_label})", cap,
                                  "OptiGainCheck", png, csv))
    return outs


# ---------------------------------------------------------------------------------------
# RMS_STG1_STG2 and contrast_mag: a metric against magnitude
# ---------------------------------------------------------------------------------------
def _vs_mag(data: SweepData, out_dir: Path, notes: list[str], metric: str, name: str,
            paper: str, ylabel: str, log: bool, what: str) -> list[FigureOut]:
    views = stage_views(data, metric)
    views = {k: v for k, v in views.items() if data.metric(v.metric) is not None}
    if not views or not any(np.isfinite(data.metric(v.metric)).any() for v in views.values()):
        notes.append(f"{paper}: no finished job with {what} yet.")
        return []
    mags = data.values("mag")
    panels = r0_panels(data)
    variants = beam_variants(data)
    fig = _new_figure(max(7.0, 0.8 + 4.4 * len(panels)), 4.2 + 0.22 * len(variants))
    axs = fig.subplots(1, len(panels), squeeze=False, sharey=True)[0]
    rows = []
    for ax, (plabel, pfixed) in zip(axs, panels):
        for vlabel, vfixed, marker in variants:
            for key in ("stage1", "cao"):
                v = views.get(key)
                if v is None:
                    continue
                fixed = {**pfixed, **vfixed, **v.fixed}
                idx = best_index(data.metric(v.criterion), data.axes, ["mag"], fixed)
                y = gather(data.metric(v.metric), idx)
                ax.plot(mags, y, ls=v.linestyle, color=v.color, marker=marker, ms=7,
                        mfc="none" if marker != "x" else v.color, mew=1.6,
                        label=f"{v.label}, {vlabel}")
                se = stderr_map(data, v.metric)            # report.errorbars
                e = gather(se, idx) if se is not None else np.full(len(mags), np.nan)
                draw_errorbars(ax, mags, y, e, v.color)
                for m, val, err in zip(mags, y, e):
                    rows.append({"panel": plabel, "beam": vlabel, "system": v.label,
                                 "mag": m, metric: val, f"{metric}_stderr": err})
        if not any(np.isfinite(r[metric]) for r in rows if r["panel"] == plabel):
            ax.text(0.5, 0.5, "no finished job yet", transform=ax.transAxes, ha="center",
                    va="center", color="0.4", style="italic")
        ax.set_xlim(float(np.min(mags)) - 0.5, float(np.max(mags)) + 0.5)
        ax.set_xlabel("guide star magnitude I")
        ax.set_title(plabel)
        ax.grid(True, alpha=0.3, which="both")
        if log:
            ax.set_yscale("log")
    axs[0].set_ylabel(ylabel)
    handles, labels = axs[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=2, fontsize=8,
               frameon=False)
    note = free_axes_note(data, ["mag", "r0", "beam", "split", "stages"], {})
    _suptitle(fig, data, f"{what} vs magnitude" + (f"; {note}" if note else ""))
    png, csv = _save(fig, out_dir, name, pd.DataFrame(rows))
    if "cao" not in views:
        notes.append(f"{paper}: the sweep has no CAO (stages = 2) jobs: stage 1 only.")
    if "stage1" not in views:
        notes.append(f"{paper}: the sweep has no stage-1-alone (stages = 1) jobs: CAO only.")
    cap = (f"{what} against the I magnitude for stage 1 alone (solid blue) and the CAO "
           f"(dashed orange); circles = grey beam splitting, crosses = dichroic; one panel "
           f"per r0; bars: one standard error (docs/STATISTICS.md)."
           + (f" Each point is the {note}." if note else ""))
    return [FigureOut(name, f"{what} vs magnitude", cap, paper, png, csv)]


def fig_wfe_vs_mag(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """WFE against magnitude, stage 1 alone and CAO (Fig. "RMS_STG1_STG2")."""
    return _vs_mag(data, out_dir, notes, "wfe_nm", "wfe_vs_mag", "RMS_STG1_STG2",
                   "residual WFE [nm RMS]", False, "Residual WFE")


def fig_contrast_mag(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """Raw contrast at 40 mas against magnitude (Fig. "contrast_mag")."""
    sep = data.contrast_sep_mas
    return _vs_mag(data, out_dir, notes, "contrast_40mas", "contrast_vs_mag", "contrast_mag",
                   f"raw contrast at {sep:g} mas", True, f"Raw contrast at {sep:g} mas")


# ---------------------------------------------------------------------------------------
# contrast_and_psf
# ---------------------------------------------------------------------------------------
def showcase_cells(data: SweepData) -> list[dict]:
    """The jobs shown in the contrast/PSF and WFE-vs-time figures: per r0 and beam
    splitting, the best (lowest WFE) stage-1-alone and CAO jobs at the magnitude nearest the
    paper's Proxima Cen (I = 7.41) among those with results (with both systems if possible).
    Each entry: r0/beam labels, mag, and per system (``stage1``/``cao``) the view, the grid
    index and the job key; panels without any finished job are left out."""
    views = stage_views(data, "contrast")
    views = {k: v for k, v in views.items() if v.metric == "contrast"}
    wfe = data.metric("wfe_nm")
    if wfe is None:
        return []
    if data.has_axis("mag"):
        mags = data.values("mag")
        order = sorted(range(len(mags)), key=lambda i: abs(mags[i] - PROXIMA_MAG_I))
        candidates = [({"mag": i}, mags[i]) for i in order]
    else:
        candidates = [({}, data.constant("mag"))]
    keys = data.job_values("key")
    out = []
    for plabel, pfixed in r0_panels(data):
        for vlabel, vfixed, _ in beam_variants(data):
            found = []
            for mag_fixed, mag in candidates:
                systems = {}
                for k, v in views.items():
                    idx = best_index(wfe, data.axes, [], {**pfixed, **vfixed, **mag_fixed,
                                                          **v.fixed})
                    if np.isfinite(gather(wfe, idx)):
                        systems[k] = {"view": v, "index": idx,
                                      "key": gather_objects(keys, idx)[()]}
                if systems:
                    found.append((len(systems), mag, systems))
                if len(systems) == len(views):
                    break
            if found:
                _, mag, systems = max(found, key=lambda f: f[0])    # first of the most
                out.append({"r0": plabel, "beam": vlabel, "mag": mag, "systems": systems})
    return out


def fig_contrast_psf(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """Raw contrast curves and long-exposure coronagraphic PSFs, stage 1 alone and CAO
    (Figs. "contrast_and_psf")."""
    curves = data.metric("contrast")
    sep_l, sep_m = data.hm.separation_lambda_d, data.hm.separation_mas
    if curves is None or sep_l is None or not np.isfinite(curves).any():
        notes.append("contrast_and_psf: no finished job with a contrast curve yet.")
        return []
    cells = showcase_cells(data)
    has_stage1 = "stage1" in stage_views(data, "contrast")
    if not has_stage1:
        notes.append("contrast_and_psf: the sweep has no stage-1-alone (stages = 1) jobs: "
                     "CAO curves only.")
    if not cells:
        notes.append("contrast_and_psf: no finished job with a contrast curve yet.")
    keys = [s["key"] for c in cells for s in c["systems"].values()]
    psfs = read_rows(data.path, "coronagraphic_psf", keys)
    scale = float(np.nanmedian(sep_m / sep_l)) if sep_m is not None else math.nan
    sep_c = data.contrast_sep_mas
    outs = []
    for n, c in enumerate(cells):
        systems = [c["systems"][k] for k in ("stage1", "cao") if k in c["systems"]]
        fig = _new_figure(4.6 + 3.2 * len(systems), 3.9)
        gs = fig.add_gridspec(1, 1 + len(systems), width_ratios=[1.5] + [1] * len(systems))
        ax = fig.add_subplot(gs[0, 0])
        rows = []
        for s in systems:
            v = s["view"]
            y = gather(curves, s["index"])
            ax.semilogy(sep_l, y, color=v.color, ls=v.linestyle, lw=1.8, label=v.label)
            se = stderr_map(data, "contrast")              # report.errorbars
            e = gather(se, s["index"]) if se is not None else np.full(len(sep_l), np.nan)
            draw_band(ax, sep_l, y, e, v.color)
            for a, b, cval, err in zip(sep_l, sep_m if sep_m is not None else sep_l * np.nan,
                                       y, e):
                rows.append({"system": v.label, "separation_lambda_d": a,
                             "separation_mas": b, "contrast": cval, "contrast_stderr": err})
        if math.isfinite(scale):
            ax.axvline(sep_c / scale, color="0.4", ls=":", lw=1)
            ax.text(sep_c / scale, 0.02, f" {sep_c:g} mas", transform=ax.get_xaxis_transform(),
                    fontsize=7, color="0.3")
            top = ax.secondary_xaxis("top", functions=(lambda x: x * scale,
                                                       lambda x: x / scale))
            top.set_xlabel("separation [mas]")
        ax.set_xlabel("separation [lambda/D]")
        ax.set_ylabel("raw contrast (annulus std / PSF peak)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        imgs = [psfs.get(s["key"]) for s in systems]
        fin = np.concatenate([i[np.isfinite(i) & (i > 0)].ravel() for i in imgs
                              if i is not None] or [np.zeros(0)])
        norm = LogNorm(max(float(fin.max()) * 1e-4, float(np.percentile(fin, 1))),
                       float(fin.max())) if fin.size else None
        im, psf_axes = None, []
        for col, (s, img) in enumerate(zip(systems, imgs), start=1):
            a = fig.add_subplot(gs[0, col])
            psf_axes.append(a)
            if img is None or norm is None:
                a.text(0.5, 0.5, "no PSF stored", ha="center", va="center",
                       transform=a.transAxes)
                a.set_axis_off()
                continue
            half = img.shape[0] / 2 / data.psf_sampling
            im = a.imshow(np.where(img > 0, img, np.nan), origin="lower", norm=norm,
                          cmap="inferno", extent=(-half, half, -half, half))
            if math.isfinite(scale):
                a.add_patch(Circle((0, 0), sep_c / scale, fill=False, ec="cyan", ls=":",
                                   lw=1))
            a.set_title(s["view"].label, fontsize=9)
            a.set_xlabel("x [lambda/D]")
            a.set_ylabel("y [lambda/D]")
        if im is not None:
            fig.colorbar(im, ax=psf_axes, label="intensity / PSF peak", shrink=0.85)
        cfg = _showcase_config(data, c)
        _suptitle(fig, data, f"Contrast and coronagraphic PSF, {cfg}")
        name = f"contrast_psf_{n + 1}"
        png, csv = _save(fig, out_dir, name, pd.DataFrame(rows))
        cap = (f"Left: raw contrast against separation (lambda/D below, mas above; dotted "
               f"line at {sep_c:g} mas; bands: one standard error) for "
               f"{', '.join(s['view'].label for s in systems)}. "
               f"Right: long-exposure perfect-coronagraph PSFs, log scale, in units of the "
               f"non-coronagraphic PSF peak (dotted circle: {sep_c:g} mas). {cfg}.")
        if "stage1" not in c["systems"] and has_stage1:
            notes.append(f"contrast_and_psf ({c['r0']}, {c['beam']}): no finished "
                         f"stage-1-alone job at the magnitude shown.")
        outs.append(FigureOut(name, f"Contrast and PSF ({c['r0']}, {c['beam']})", cap,
                              "contrast_and_psf", png, csv))
    return outs


def _showcase_config(data: SweepData, c: dict) -> str:
    parts = [p for p in (c["r0"], c["beam"]) if p]
    if c["mag"] is not None:
        parts.append(f"I = {float(c['mag']):g}")
    g = []
    for k, s in c["systems"].items():
        row = data.table.iloc[int(data.cell_row[tuple(s["index"])])]
        gains = f"g1 {row['gain1']:.3g}" + (f", g2 {row['gain2']:.3g}" if k == "cao" else "")
        g.append(f"{'CAO' if k == 'cao' else 'stage 1'}: {gains}")
    return ", ".join(parts) + (f" ({'; '.join(g)})" if g else "")


# ---------------------------------------------------------------------------------------
# WFE against time
# ---------------------------------------------------------------------------------------
def fig_wfe_series(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """Residual WFE per stage-1 frame against time, one line per job for the jobs of the
    contrast figures (at most 8)."""
    picks = []
    for c in showcase_cells(data):
        for k in ("stage1", "cao"):
            if k in c["systems"]:
                picks.append(c["systems"][k])
    if not picks:                                  # no contrast views: any finished jobs
        ok = data.table[(data.table["status"] == "ok")]
        picks = [{"key": key} for key in ok["key"].head(6)]
    picks = picks[:8]
    series = read_rows(data.path, "wfe_series_nm", [p["key"] for p in picks])
    if not series:
        notes.append("WFE vs time: no stored WFE time series (/results/wfe_series_nm).")
        return []
    fig = _new_figure(8.5, 4.2)
    ax = fig.add_subplot()
    rows = []
    dt = 1.0 / data.stage1_rate_hz
    colors = iter([f"C{i}" for i in range(10)])
    for s in picks:
        arr = series.get(s["key"])
        if arr is None or arr.ndim != 2:
            continue
        row = data.table[data.table["key"] == s["key"]].iloc[0]
        stages = int(row["stages"]) if "stages" in row and pd.notna(row["stages"]) else 2
        col = 2 if stages == 2 and arr.shape[1] > 2 else 1
        t = np.arange(arr.shape[0]) * dt
        label = (f"{'CAO' if col == 2 else 'stage 1 alone'}, I = {row['mag']:g}, "
                 f"r0 = {row['r0']:.3g} m, {row['beam']}"
                 + (f" {split_label(row['split'])}" if row['beam'] == 'grey' else "")
                 + f", g1 {row['gain1']:.3g}" + (f", g2 {row['gain2']:.3g}" if col == 2 else ""))
        ax.semilogy(t, arr[:, col], color=next(colors, "k"), ls="--" if col == 2 else "-",
                    lw=1.2, label=label)
        for ti, v in zip(t, arr[:, col]):
            rows.append({"job": label, "key": s["key"], "time_s": ti, "wfe_nm": v})
    if not rows:
        notes.append("WFE vs time: the selected jobs have no time series.")
        return []
    first = next(iter(series.values()))
    ax.semilogy(np.arange(first.shape[0]) * dt, first[:, 0], color="0.6", lw=1, ls=":",
                label="uncorrected turbulence (first job)")
    t_end = max(r["time_s"] for r in rows)
    if math.isfinite(data.burn_in_s) and data.burn_in_s > 0:
        burn = min(data.burn_in_s, t_end)
        ax.axvspan(0, burn, color="0.9", zorder=0)
        ax.text(burn / 2, 0.97, "burn-in", transform=ax.get_xaxis_transform(),
                ha="center", va="top", fontsize=8, color="0.4")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("residual WFE per stage-1 frame [nm RMS]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    _suptitle(fig, data, "Residual WFE against time")
    png, csv = _save(fig, out_dir, "wfe_vs_time", pd.DataFrame(rows))
    cap = ("Instantaneous residual WFE (after the last active stage) per stage-1 frame, for "
           "the jobs of the contrast figures; the shaded start is the burn-in, excluded from "
           "the averages.")
    return [FigureOut("wfe_vs_time", "WFE against time", cap, "", png, csv)]


# ---------------------------------------------------------------------------------------
# optional outputs: pyramid optical gains, speckle decorrelation
# ---------------------------------------------------------------------------------------
def _job_label(row) -> str:
    return (f"I = {row['mag']:g}, r0 = {row['r0']:.3g} m, {row['beam']}, "
            f"stages {int(row['stages'])}")


def fig_optical_gains(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """Pyramid optical gains per mode (Fig. "OpticalGain"), from /results/optical_gains."""
    ok = data.table[data.table["status"] == "ok"]
    rows_by_key = read_rows(data.path, "optical_gains", ok["key"])
    good = {k: np.asarray(v, float) for k, v in rows_by_key.items()
            if np.asarray(v).ndim == 1 and np.isfinite(v).any()}
    if not good:
        notes.append("OpticalGain: /results/optical_gains holds no finished values.")
        return []
    fig = _new_figure(7.5, 4.0)
    ax = fig.add_subplot()
    rows = []
    sub = ok[ok["key"].isin(list(good))]
    if len(sub) <= 8:
        for _, row in sub.iterrows():
            g = good[row["key"]]
            ax.plot(np.arange(1, g.size + 1), g, lw=1.2, label=_job_label(row))
            rows += [{"job": _job_label(row), "mode": m + 1, "optical_gain": v}
                     for m, v in enumerate(g)]
    else:
        for r0, grp in sub.groupby("r0"):
            stack = np.vstack([good[k] for k in grp["key"]])
            med = np.nanmedian(stack, axis=0)
            lo, hi = np.nanpercentile(stack, [16, 84], axis=0)
            m = np.arange(1, med.size + 1)
            ax.plot(m, med, lw=1.5, label=f"r0 = {r0:.3g} m (median of {len(grp)} jobs)")
            ax.fill_between(m, lo, hi, alpha=0.25)
            rows += [{"r0": r0, "mode": i + 1, "median": a, "p16": b, "p84": c}
                     for i, (a, b, c) in enumerate(zip(med, lo, hi))]
    ax.set_xlabel("stage-2 KL mode index")
    ax.set_ylabel("pyramid optical gain")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    _suptitle(fig, data, "Stage-2 pyramid optical gains per mode")
    png, csv = _save(fig, out_dir, "optical_gains", pd.DataFrame(rows))
    return [FigureOut("optical_gains", "Pyramid optical gains", "Optical gain of the "
                      "unmodulated pyramid per controlled KL mode (1 = linear regime).",
                      "OpticalGain", png, csv)]


def _speckle_curves(group: dict) -> tuple[str, np.ndarray, dict] | None:
    """(name, abscissa, {curve name: 2-D rows}) of a /speckle group of unknown layout: the
    1-D dataset named like a lag or time is the abscissa; curves are datasets whose last
    dimension has its length."""
    absc = [(n, a) for n, (a, _) in group.items() if np.ndim(a) == 1
            and any(w in n.lower().rsplit("/", 1)[-1] for w in ("lag", "tau", "time", "_s"))
            and np.asarray(a).dtype.kind in "fiu"]
    if not absc:
        return None
    name, x = absc[0]
    curves = {n: np.asarray(a, float).reshape(-1, len(x)) for n, (a, _) in group.items()
              if n != name and np.asarray(a).dtype.kind in "fiu" and np.ndim(a) >= 1
              and np.shape(a)[-1] == len(x)}
    return (name, np.asarray(x, float), curves) if curves else None


def _speckle_group_from_results(data: SweepData) -> dict:
    """The per-job speckle outputs of a sweep (/results/speckle_corr rows, (3, n_lags) each,
    annuli A1-A3, and /results/speckle_lag_s) as curves "<stage1|cao>/<annulus>"."""
    lag = read_vector(data.path, "speckle_lag_s")
    ok = data.table[data.table["status"] == "ok"]
    rows = read_rows(data.path, "speckle_corr", ok["key"])
    group: dict = {}
    if lag is None or not rows:
        return group
    group["lag_s"] = (np.asarray(lag, float), {"units": "s"})
    for _, row in ok.iterrows():
        arr = rows.get(row["key"])
        if arr is None or not np.isfinite(arr).any():
            continue
        run = "stage1" if int(row["stages"]) == 1 else "cao"
        for i, ann in enumerate(("A1", "A2", "A3")):
            name = f"{run}/{ann}"
            prev = group.get(name, (np.zeros((0, lag.size)), {}))[0]
            group[name] = (np.vstack([prev, arr[i][None, :]]), {})
    return group


def fig_speckle(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """Speckle temporal decorrelation curves (Fig. "CORRCOEFF"), from the sweep's per-job
    speckle outputs (/results/speckle_corr) or a /speckle group."""
    group = _speckle_group_from_results(data)
    if not group:
        group = read_group(data.path, "speckle")
    found = _speckle_curves(group)
    if found is None:
        notes.append(f"CORRCOEFF: /speckle is present but its layout is not recognised "
                     f"(datasets: {', '.join(sorted(group)) or 'none'}).")
        return []
    xname, x, curves = found
    units = group[xname][1].get("units", "s")
    fig = _new_figure(8.0, 4.2)
    ax = fig.add_subplot()
    rows = []
    n = 0
    run_colors = {"stage1": STAGE1_COLOR, "cao": CAO_COLOR}
    styles = iter(["-", "--", ":", "-."] * 8)
    region_style: dict[str, str] = {}
    for cname, arr in curves.items():
        run, _, region = cname.partition("/")       # "<run>/<annulus>": colour by run,
        if region and region not in region_style:    # line style by annulus
            region_style[region] = next(styles)
        for i, y in enumerate(arr[:12]):
            label = cname if arr.shape[0] == 1 else f"{cname} [{i}]"
            ax.plot(x, y, lw=1.4, label=label, color=run_colors.get(run),
                    ls=region_style.get(region, "-"))
            rows += [{"curve": label, xname: a, "value": b} for a, b in zip(x, y)]
            n += 1
    ax.axhline(1 / math.e, color="0.5", lw=0.8, ls=":")
    ax.text(x[0], 1 / math.e, " 1/e", va="bottom", fontsize=7, color="0.4")
    # log lag axis (the CAO decorrelates in ms, stage 1 may take 0.1 s): zero lag is off-axis
    ax.set_xscale("log" if (x > 0).any() else "linear")
    if (x > 0).any():
        ax.set_xlim(x[x > 0].min(), x.max())
    ax.set_xlabel(f"{xname} [{units}]")
    ax.set_ylabel("temporal autocorrelation (pixel mean removed)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncols=2 if n > 6 else 1)
    _suptitle(fig, data, "Speckle decorrelation")
    png, csv = _save(fig, out_dir, "speckle", pd.DataFrame(rows))
    return [FigureOut("speckle", "Speckle decorrelation", "Temporal autocorrelation of the "
                      "coronagraphic-image pixels in the annuli (as stored under /speckle).",
                      "CORRCOEFF", png, csv)]


# ---------------------------------------------------------------------------------------
# optional output: the error budget per flux point
# ---------------------------------------------------------------------------------------
def fig_budget(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """Stacked error budget per (r0, magnitude), from the budget jobs of
    ``sweep.outputs = ["budget"]`` (/results/budget_*): one panel per r0, per magnitude
    (and beam/split) two bars side by side, stage 1 alone and CAO, each the WFE^2 of the
    four terms stacked, with the measured total's WFE^2 marked (the gap is the terms'
    cross-correlation, engine.budget)."""
    from caosweep.report.budget import TERM_COLORS
    from caosweep.store.hdf5 import ANNULI, BUDGET_TERMS

    t = data.table
    b = t[(t["kind"] == "budget") & (t["status"] == "ok")] if "kind" in t else t.iloc[:0]
    arrays = {n: read_rows(data.path, f"budget_{n}", b["key"])
              for n in ("wfe_nm", "wfe_difference_nm", "annulus_contrast",
                        "decorrelation_time_s")}
    b = b[b["key"].isin([k for k, v in arrays["wfe_nm"].items() if np.isfinite(v).any()])]
    if not len(b):
        notes.append("budget: /results/budget_wfe_nm holds no finished budget.")
        return []
    terms = BUDGET_TERMS[1:5]                       # the four stacked terms
    r0s = sorted(b["r0"].unique())
    n_points = len(b.drop_duplicates(["r0", "mag", "beam", "split"]))
    fig = _new_figure(min(18.0, max(6.0, 2.5 + 1.3 * n_points)), 4.6)
    axes = fig.subplots(1, len(r0s), squeeze=False, sharey=True)[0]
    rows = []
    vary = [c for c in ("beam", "split") if b[c].nunique() > 1]
    for ax, r0 in zip(axes, r0s):
        sub = b[b["r0"] == r0].sort_values(["mag", "beam", "split", "stages"])
        points = list(dict.fromkeys(zip(sub["mag"], sub["beam"], sub["split"])))
        for x, (mag, beam, split) in enumerate(points):
            at = sub[(sub["mag"] == mag) & (sub["beam"] == beam) & (sub["split"] == split)]
            for _, row in at.iterrows():
                cao = int(row["stages"]) == 2
                xb = x + (0.21 if cao else -0.21)
                w = arrays["wfe_nm"][row["key"]]
                bottom = 0.0
                for i, term in enumerate(BUDGET_TERMS):
                    v = float(w[i]) if np.isfinite(w[i]) else 0.0
                    if term in terms:
                        ax.bar(xb, v ** 2, 0.4, bottom=bottom, color=TERM_COLORS[term],
                               hatch="//" if cao else None, edgecolor="white", lw=0.5)
                        bottom += v ** 2
                    rows.append({"r0": r0, "mag": mag, "beam": beam, "split": split,
                                 "section": "cao" if cao else "stage1",
                                 "gain1": row["gain1"], "gain2": row["gain2"] if cao
                                 else math.nan, "term": term, "wfe_nm": w[i],
                                 "wfe2_nm2": w[i] ** 2,
                                 "wfe_difference_nm": arrays["wfe_difference_nm"][
                                     row["key"]][i],
                                 **{f"contrast_{a}": arrays["annulus_contrast"][
                                     row["key"]][i, j] for j, a in enumerate(ANNULI)},
                                 **{f"decorrelation_time_{a}_s": arrays[
                                     "decorrelation_time_s"][row["key"]][i, j]
                                    for j, a in enumerate(ANNULI)}})
                tot = float(w[0])
                ax.plot([xb - 0.2, xb + 0.2], [tot ** 2] * 2, color="black", lw=2)
                ax.text(xb, max(bottom, tot ** 2), "CAO" if cao else "1", ha="center",
                        va="bottom", fontsize=7)
        labels = [f"I = {m:g}" + "".join(f"\n{c} {v:g}" if c == "split" else f"\n{v}"
                                         for c, v in zip(("beam", "split"), (bm, sp))
                                         if c in vary) for m, bm, sp in points]
        ax.set_xticks(range(len(points)), labels, fontsize=8)
        ax.set_title(f"r0 = {r0:.3g} m", fontsize=9)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].set_ylabel("WFE$^2$ [nm$^2$]")
    handles = [Rectangle((0, 0), 1, 1, color=TERM_COLORS[term], label=term) for term in terms]
    handles += [Rectangle((0, 0), 1, 1, facecolor="0.8", hatch="//", edgecolor="white",
                          label="CAO (hatched); 1 = stage 1 alone"),
                Line2D([], [], color="black", lw=2, label="total (measured)")]
    axes[-1].legend(handles=handles, fontsize=7)
    _suptitle(fig, data, "Error budget per (r0, magnitude): stage 1 alone and CAO")
    png, csv = _save(fig, out_dir, "budget", pd.DataFrame(rows))
    return [FigureOut("budget", "Error budget", "WFE^2 of the residual's terms (fitting, "
                      "servo-lag, aliasing, noise; docs/physics/budget.md) stacked, for "
                      "stage 1 alone and the CAO at each flux point, with the gains of the "
                      "best grid job there; the black line is the measured total (above or "
                      "below the stack by the terms' cross-correlation).  The CSV also "
                      "holds each term's A1-A3 contrast and decorrelation times.", "",
                      png, csv)]


# ---------------------------------------------------------------------------------------
# which figures a sweep allows
# ---------------------------------------------------------------------------------------
FigureFunc = Callable[[SweepData, Path, list], list]

#: (paper label, figure function, requirement test returning "" or the reason it is absent)
FIGURES: tuple[tuple[str, FigureFunc, Callable[[SweepData], str]], ...] = (
    ("SplitVSMag", fig_split_vs_mag,
     lambda d: "" if d.has_axis("split") and d.has_axis("mag")
     else "needs the axes split and mag"),
    ("OptiGainCheck", fig_gains,
     lambda d: degenerate_gain_grid(d) if gain_axes(d)
     else "needs the axes gain1 and gain2 (or gain1_factor and gain2_factor)"),
    ("gain searches", fig_gain_searches, has_evaluations),      # report.searches
    ("RMS_STG1_STG2", fig_wfe_vs_mag,
     lambda d: "" if d.has_axis("mag") else "needs the axis mag"),
    ("contrast_and_psf", fig_contrast_psf,
     lambda d: "" if "contrast" in d.inventory["results_arrays"]
     else "needs contrast curves in /results (no finished job has one)"),
    ("contrast_mag", fig_contrast_mag,
     lambda d: "" if d.has_axis("mag") else "needs the axis mag"),
    ("WFE vs time", fig_wfe_series,
     lambda d: "" if "wfe_series_nm" in d.inventory["results_arrays"]
     else "needs /results/wfe_series_nm"),
    ("OpticalGain", fig_optical_gains,
     lambda d: "" if "optical_gains" in d.inventory["results_arrays"]
     else "the sweep holds no /results/optical_gains"),
    ("CORRCOEFF", fig_speckle,
     lambda d: "" if (d.inventory["speckle"] or "speckle_corr" in d.inventory["results_arrays"])
     else "the sweep holds no speckle outputs (sweep.outputs = [\"speckle\"])"),
    ("budget", fig_budget,
     lambda d: "" if "budget_wfe_nm" in d.inventory["results_arrays"]
     else "the sweep holds no error budget (sweep.outputs = [\"budget\"])"),
)


def plan(data: SweepData) -> list[tuple[str, FigureFunc | None, str]]:
    """(label, function or None, reason absent) for every figure of :data:`FIGURES`."""
    out = []
    for label, func, need in FIGURES:
        why = need(data)
        out.append((label, None if why else func, why))
    return out
