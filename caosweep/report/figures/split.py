"""Fig. "SplitVSMag": WFE against the grey split ratio and the guide-star magnitude."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.lines import Line2D

from caosweep.report.data import SweepData
from caosweep.report.figures.common import (
    FigureOut,
    cell_fmt,
    color_norm,
    draw_cells,
    free_axes_note,
    new_figure,
    outline_cell,
    r0_panels,
    save_figure,
    split_label,
    stage_views,
    suptitle,
)
from caosweep.report.select import best_index, gather, reduced_status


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
    norm = color_norm(np.concatenate([g[1].ravel() for g in grids]))
    fig = new_figure(1.8 + (1.4 + 0.85 * len(splits)) * len(panels),
                      max(3.4, 1.9 + 0.45 * len(mags)))
    axs = fig.subplots(1, len(panels), squeeze=False)[0]
    im = None
    for ax, (label, vals, labels) in zip(axs, grids):
        im = draw_cells(ax, vals, labels, norm, "magma_r", cell_fmt(vals))
        for i in range(vals.shape[0]):
            if np.isfinite(vals[i]).any():
                outline_cell(ax, i, int(np.nanargmin(np.where(np.isfinite(vals[i]), vals[i],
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
    suptitle(fig, data, f"WFE vs grey split and magnitude, {view.label}"
                 + (f"; {note}" if note else ""))
    png, csv = save_figure(fig, out_dir, "split_vs_mag", pd.DataFrame(rows))
    missing = sum(int((~np.isfinite(g[1])).sum()) for g in grids)
    if missing:
        notes.append(f"SplitVSMag: {missing} of {sum(g[1].size for g in grids)} cells have "
                     f"no result yet (grey cells).")
    cap = (f"Residual WFE [nm RMS] of the {view.label} for each grey split ratio (x) and "
           f"I magnitude (y), one panel per r0; the cyan box marks the best split of each "
           f"magnitude. Darker = larger WFE." + (f" Each cell is the {note}." if note else ""))
    return [FigureOut("split_vs_mag", "WFE vs split ratio and magnitude", cap,
                      "SplitVSMag", png, csv)]
