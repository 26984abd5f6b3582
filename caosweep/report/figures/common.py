"""What the report's figures share: :class:`FigureOut`, the labels, the views (which jobs
make a curve or a panel) and the drawing helpers (matplotlib, Agg; conventions in
:mod:`caosweep.report.figures`)."""

from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from caosweep.report.data import SweepData
from caosweep.report.select import best_index, gather

STAGE1_COLOR, CAO_COLOR = "tab:blue", "tab:orange"
DPI = 110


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


def fmt_value(v, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.3g}{unit}"


def r0_text(r0) -> str:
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
        return [(r0_text(v), {"r0": i}) for i, v in enumerate(data.values("r0"))]
    r0 = data.constant("r0")
    return [(r0_text(r0) if r0 is not None else "", {})]


def best_split_index(data: SweepData) -> int:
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
        s = best_split_index(data)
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
def new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, out_dir: Path, name: str, df: pd.DataFrame | None) -> tuple[str, str]:
    png = f"{name}.png"
    fig.savefig(out_dir / png, dpi=DPI)
    csv = ""
    if df is not None:
        csv = f"{name}.csv"
        df.to_csv(out_dir / csv, index=False, float_format="%.6g")
    return png, csv


def draw_cells(ax, values: np.ndarray, labels: np.ndarray, norm, cmap: str, fmt: str):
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


def cell_fmt(values: np.ndarray) -> str:
    """Cell text format: one decimal when the values span less than 10 nm."""
    fin = values[np.isfinite(values)]
    return ".1f" if fin.size and float(np.ptp(fin)) < 10 else ".0f"


def outline_cell(ax, i: int, j: int, color: str, lw: float, inset: float = 0.0):
    ax.add_patch(Rectangle((j - 0.5 + inset, i - 0.5 + inset), 1 - 2 * inset, 1 - 2 * inset,
                           fill=False, edgecolor=color, linewidth=lw, zorder=3))


def color_norm(values: np.ndarray, log: bool = False):
    fin = values[np.isfinite(values)]
    if log:
        fin = fin[fin > 0]
    if not fin.size:
        return Normalize(0, 1)
    lo, hi = float(fin.min()), float(fin.max())
    if lo == hi:
        lo, hi = (lo / 1.1, hi * 1.1) if log else (lo - 1, hi + 1)
    return LogNorm(lo, hi) if log else Normalize(lo, hi)


def sweep_title(data: SweepData, what: str) -> str:
    dur = data.duration_s
    run = f"{dur:g} s per job" if math.isfinite(dur) else ""
    return f"{what}  [sweep {data.name}" + (f", {run}]" if run else "]")


def suptitle(fig: Figure, data: SweepData, what: str) -> None:
    """Figure title naming the configuration, wrapped to the figure's width."""
    width = max(40, int(fig.get_figwidth() * 13))
    fig.suptitle(textwrap.fill(sweep_title(data, what), width), fontsize=10)
