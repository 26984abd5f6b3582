"""The report's figure of the gain searches: the WFE of every evaluated gain, per flux point
(``/optima/evaluations``, sweep.gainsearch), with the optimum marked.

One column per r0, two rows: the stage-1 search (stage 1 alone, its WFE against the stage-1
gain) and the stage-2 search (the CAO's WFE against the stage-2 gain at the stage-1
optimum; gain 0 = stage 2 off; one marker per stage-2 rate), one colour per magnitude and
beam splitting; bars: one standard error (docs/STATISTICS.md).  The joint search (kind
"joint") is not drawn; its optimum is in /optima.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from caosweep.report.errorbars import draw_errorbars
from caosweep.report.figures.common import FigureOut, new_figure, save_figure, suptitle
from caosweep.store.heatmaps import read_optima_evaluations

RATE_MARKERS = {4000.0: "o", 2000.0: "s", 1000.0: "^"}


def has_evaluations(data) -> str:
    """"" if the file holds gain-search evaluations, else why the figure is absent."""
    ev = read_optima_evaluations(data.path)
    return "" if ev is not None and len(ev) else "the sweep holds no gain search " \
        "(/optima/evaluations: gain factor axes)"


def fig_gain_searches(data, out_dir: Path, notes: list[str]) -> list:
    """The figure of the module docstring (a list of one FigureOut, or empty)."""
    ev = read_optima_evaluations(data.path)
    if ev is None or not len(ev):
        notes.append("gain searches: no evaluated point yet.")
        return []
    ev = ev[ev["search"].isin(["search1", "search2"])] if "search" in ev else ev
    r0s = sorted(set(ev["r0"]))
    fig = new_figure(0.8 + 4.4 * len(r0s), 7.0)
    axs = fig.subplots(2, len(r0s), squeeze=False)
    cmap = matplotlib_colors(sorted(set(zip(ev["mag"], ev["beam"], ev["split"]))))
    for col, r0 in enumerate(r0s):
        for row, stage in enumerate((1, 2)):
            ax = axs[row, col]
            sub = ev[(ev["r0"] == r0) & (ev["stage"] == stage)]
            for (mag, beam, split), grp in sub.groupby(["mag", "beam", "split"]):
                color = cmap[(mag, beam, split)]
                for rate, g in grp.groupby(grp["rate2_hz"].fillna(-1.0)):
                    g = g.sort_values("gain")
                    y = g["wfe_nm"].to_numpy(float)
                    ax.plot(g["gain"], y, color=color, ls="-" if rate in (-1.0, 4000.0)
                            else ":", marker=RATE_MARKERS.get(rate, "o"), ms=5, mfc="none",
                            label=f"I = {mag:g}" + (f", {beam} {split:g}" if beam != "grey"
                                                    or len(set(ev["split"])) > 1 else "")
                            + (f", {rate:g} Hz" if rate > 0 and stage == 2 else ""))
                    draw_errorbars(ax, g["gain"], y, g["wfe_nm_stderr"], color)
                    if np.isfinite(y).any():
                        i = int(np.nanargmin(y))
                        ax.plot(g["gain"].iloc[i], y[i], "*", color=color, ms=11)
            ax.set_xlabel("stage-1 gain" if stage == 1 else "stage-2 gain (0 = stage 2 off)")
            ax.set_ylabel("stage-1-alone WFE [nm RMS]" if stage == 1 else "CAO WFE [nm RMS]")
            ax.set_title(f"r0 = {r0:g} m: {'stage-1' if stage == 1 else 'stage-2'} search",
                         fontsize=9)
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            if len(sub):
                ax.legend(fontsize=6)
    suptitle(fig, data, "Gain searches: WFE of every evaluated gain (star: best)")
    png, csv = save_figure(fig, out_dir, "gain_searches", pd.DataFrame(ev))
    cap = ("The WFE of every gain the searches evaluated (sweep.gainsearch; "
           "/optima/evaluations), one colour per magnitude, the best of each search starred; "
           "top: stage 1 alone against the stage-1 gain, bottom: the CAO against the stage-2 "
           "gain at the stage-1 optimum (gain 0 = stage 2 off, i.e. the stage-1 WFE of the "
           "same CAO loop; markers / dotted lines: other stage-2 rates); bars: one standard "
           "error.")
    return [FigureOut("gain_searches", "Gain searches", cap, "", png, csv)]


def matplotlib_colors(keys: list) -> dict:
    """A distinct colour per key (tab10, cycled)."""
    import matplotlib

    cyc = matplotlib.colormaps["tab10"].colors
    return {k: cyc[i % len(cyc)] for i, k in enumerate(keys)}
