"""Fig. "fidelity overlay": the same sweep at two fidelities on one figure (issue 18: the
analytic tier against the physical path).

``cao-sweep report A.h5 --compare B.h5`` reads B as :attr:`SweepData.compare`; each file
holds one fidelity (its ``fidelity`` attribute).  Per r0 panel row: WFE against the
magnitude (stage 1 alone and the CAO) and the ``contrast_mean`` curves (annular mean /
PSF peak) at the magnitude nearest the paper's Proxima case, for both files; the analytic
file's curves are dashed, the other's solid.  Each point is the best job over the axes the
figure does not show, chosen in each file by its own WFE (the convention of every figure,
docs/REPORT.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from caosweep.report.data import PROXIMA_MAG_I, SweepData
from caosweep.report.figures.common import (
    FigureOut,
    new_figure,
    r0_panels,
    save_figure,
    stage_views,
    suptitle,
)
from caosweep.report.select import best_index, gather

NAME = "fidelity_overlay"
PAPER = "fidelity overlay"


def fidelity(data: SweepData) -> str:
    """The fidelity a results file holds (attribute ``fidelity``; "physical" if absent)."""
    return str(data.attrs.get("fidelity") or "physical")


def overlay_need(data: SweepData) -> str:
    """"" if the figure can be drawn, else why not."""
    other = data.compare
    if other is None:
        return "needs a second results file (cao-sweep report A.h5 --compare B.h5)"
    if not (data.has_axis("mag") and other.has_axis("mag")):
        return "needs the axis mag in both files"
    if fidelity(data) == fidelity(other):
        return f"both files hold the fidelity {fidelity(data)!r}"
    return ""


def _style(data: SweepData) -> str:
    return "--" if fidelity(data) == "analytic" else "-"


def _panel_fixed(data: SweepData, r0) -> dict | None:
    """The r0 index of ``data`` for the value ``r0`` (None: not in this file)."""
    if r0 is None or not data.has_axis("r0"):
        return {}
    vals = [float(v) for v in data.values("r0")]
    hits = [i for i, v in enumerate(vals) if np.isclose(v, float(r0))]
    return {"r0": hits[0]} if hits else None


def _r0_of(data: SweepData, pfixed: dict):
    if "r0" in pfixed:
        return data.values("r0")[pfixed["r0"]]
    return data.constant("r0")


def _draw_file(ax_w, ax_c, d: SweepData, fixed_r0: dict, mag_c: float, rows: list,
               plabel: str) -> None:
    fid, ls = fidelity(d), _style(d)
    mags = np.asarray(d.values("mag"), float)
    wfe_views = stage_views(d, "wfe_nm")
    con_views = stage_views(d, "contrast_mean")
    sep = d.hm.separation_lambda_d
    im = int(np.argmin(np.abs(mags - mag_c)))
    for key in ("stage1", "cao"):
        v = wfe_views.get(key)
        if v is not None and d.metric(v.metric) is not None:
            idx = best_index(d.metric(v.criterion), d.axes, ["mag"], {**fixed_r0, **v.fixed})
            y = gather(d.metric(v.metric), idx)
            ax_w.plot(mags, y, ls=ls, color=v.color, marker="o", ms=5, mfc="none",
                      label=f"{v.label}, {fid}")
            rows += [{"panel": plabel, "fidelity": fid, "system": v.label, "mag": m,
                      "wfe_nm": val} for m, val in zip(mags, y)]
        c = con_views.get(key)
        if c is None or d.metric("contrast_mean") is None or sep is None:
            continue
        idx = best_index(d.metric(c.criterion), d.axes, ["mag"], {**fixed_r0, **c.fixed})
        curve = gather(d.metric("contrast_mean"), idx[im:im + 1])[0]
        ok = np.isfinite(curve) & (curve > 0)
        if ok.any():
            ax_c.plot(sep[ok], curve[ok], ls=ls, color=c.color,
                      label=f"{c.label}, {fid}, I = {mags[im]:g}")
        rows += [{"panel": plabel, "fidelity": fid, "system": c.label, "mag": mags[im],
                  "separation_lambda_d": s, "contrast_mean": val}
                 for s, val in zip(sep, curve)]


def fig_fidelity_overlay(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """WFE vs magnitude and contrast_mean curves of two fidelities (module docstring)."""
    files = [data, data.compare]
    mags = np.asarray(data.values("mag"), float)
    mag_c = float(mags[np.argmin(np.abs(mags - PROXIMA_MAG_I))])
    panels = r0_panels(data)
    fig = new_figure(11.0, 0.9 + 3.8 * len(panels))
    axs = fig.subplots(len(panels), 2, squeeze=False)
    rows: list[dict] = []
    for (ax_w, ax_c), (plabel, pfixed) in zip(axs, panels):
        r0 = _r0_of(data, pfixed)
        for d in files:
            fixed = _panel_fixed(d, r0)
            if fixed is None:
                notes.append(f"{PAPER}: {d.path} has no jobs at r0 = {r0}.")
                continue
            _draw_file(ax_w, ax_c, d, fixed, mag_c, rows, plabel)
        ax_w.set_xlabel("guide star magnitude I")
        ax_w.set_ylabel("residual WFE [nm RMS]")
        ax_w.set_title(plabel)
        ax_c.set_xlabel("separation [lambda/D]")
        ax_c.set_ylabel("contrast_mean (annular mean / PSF peak)")
        ax_c.set_yscale("log")
        for ax in (ax_w, ax_c):
            ax.grid(True, alpha=0.3, which="both")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, frameon=False)
    a, b = fidelity(data), fidelity(data.compare)
    suptitle(fig, data, f"{a} (this file) and {b} ({data.compare.path.name})")
    png, csv = save_figure(fig, out_dir, NAME, pd.DataFrame(rows))
    cap = (f"The sweep at two fidelities: {a} ({data.path.name}) and {b} "
           f"({data.compare.path.name}); analytic dashed, the other solid; stage 1 alone "
           f"blue, CAO orange. Left: WFE against the I magnitude; right: contrast_mean "
           f"against separation at I = {mag_c:g}. Each point is the best job of its file "
           f"over the axes not shown.")
    return [FigureOut(NAME, "Two fidelities overlaid", cap, PAPER, png, csv)]
