"""Report figure "controllers" (issue 22): residual WFE and raw contrast in A1 (2-5
lambda/D) of the CAO for each stage-2 controller of the sweep axis ``controller2``.

Against the magnitude when the sweep has a ``mag`` axis of two or more values, else one
point per controller.  Only CAO jobs (``stages`` = 2) are shown; every other free axis is
reduced to its lowest-WFE cell (the report's convention, :mod:`caosweep.report.figures`),
and the contrast comes from that same job.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from caosweep.report.data import SweepData
from caosweep.report.figures.common import FigureOut, new_figure, save_figure, suptitle
from caosweep.report.select import best_index, gather


def controllers_need(data: SweepData) -> str:
    """"" if the figure can be drawn, else why not."""
    return "" if data.has_axis("controller2") else "needs the axis controller2"


def fig_controllers(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """WFE and A1 raw contrast per stage-2 controller (module docstring)."""
    wfe, c_a1 = data.metric("wfe_nm"), data.metric("contrast_A1")
    if wfe is None or c_a1 is None or not np.isfinite(wfe).any():
        notes.append("controllers: no finished job with a WFE yet.")
        return []
    fixed = {}
    if data.has_axis("stages"):
        st = [int(s) for s in data.values("stages")]
        if 2 not in st:
            notes.append("controllers: the sweep has no CAO (stages = 2) jobs.")
            return []
        fixed["stages"] = st.index(2)
    names = [str(v) for v in data.values("controller2")]
    use_mag = data.has_axis("mag", 2)
    keep = ["controller2", "mag"] if use_mag else ["controller2"]
    idx = best_index(wfe, data.axes, keep, fixed)
    y_wfe, y_c = gather(wfe, idx), gather(c_a1, idx)
    x = np.asarray(data.values("mag"), float) if use_mag else np.arange(len(names))
    fig = new_figure(10.0, 4.2)
    ax_w, ax_c = fig.subplots(1, 2)
    rows = []
    for i, name in enumerate(names):
        yw = np.atleast_1d(y_wfe[i])
        yc = np.atleast_1d(y_c[i])
        xs = x if use_mag else x[i:i + 1]
        ax_w.plot(xs, yw, marker="o", label=name)
        ax_c.plot(xs, yc, marker="o", label=name)
        for xv, wv, cv in zip(xs, yw, yc):
            rows.append({"controller2": name, "mag" if use_mag else "index": xv,
                         "wfe_nm": wv, "contrast_A1": cv})
    for ax, label in ((ax_w, "residual WFE [nm RMS]"), (ax_c, "raw contrast, A1 (2-5 l/D)")):
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3, which="both")
        if use_mag:
            ax.set_xlabel("guide star magnitude I")
        else:
            ax.set_xticks(x, names)
    ax_c.set_yscale("log")
    ax_c.legend(fontsize=8)
    suptitle(fig, data, "CAO per stage-2 controller")
    png, csv = save_figure(fig, out_dir, "controllers", pd.DataFrame(rows))
    cap = ("Residual WFE (left) and mean raw contrast in A1 (right) of the CAO for each "
           "stage-2 controller (axis controller2; docs/CONTROLLERS.md); other free axes at "
           "their lowest-WFE cell.")
    return [FigureOut("controllers", "CAO per stage-2 controller", cap, "", png, csv)]
