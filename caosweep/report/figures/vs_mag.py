"""Figs. "RMS_STG1_STG2" and "contrast_mag": a metric (WFE, contrast at 40 mas) against
the guide-star magnitude, stage 1 alone and CAO."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from caosweep.report.data import SweepData
from caosweep.report.errorbars import draw_errorbars, stderr_map
from caosweep.report.figures.common import (
    FigureOut,
    beam_variants,
    free_axes_note,
    new_figure,
    r0_panels,
    save_figure,
    stage_views,
    suptitle,
)
from caosweep.report.select import best_index, gather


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
    fig = new_figure(max(7.0, 0.8 + 4.4 * len(panels)), 4.2 + 0.22 * len(variants))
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
    suptitle(fig, data, f"{what} vs magnitude" + (f"; {note}" if note else ""))
    png, csv = save_figure(fig, out_dir, name, pd.DataFrame(rows))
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
