"""The stacked error-budget figure (``cao-sweep budget --plot DIR``; docs/physics/budget.md).

Input: the JSON-ready dict of :meth:`caosweep.engine.budget.Budget.summary`.  One row per
section (stage 1 alone, CAO): left, the WFE^2 of each term stacked in one bar, with the
total beside it; right, the term contrast curves (annular mean raw contrast) stacked
against separation, with the total's curve.  The plotted numbers are written to a CSV next
to the PNG.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from caosweep.engine.budget import TERMS

#: Colours of the terms (stacking order of engine.budget.TERMS).
TERM_COLORS = {"fitting": "tab:grey", "servo_lag": "tab:blue", "aliasing": "tab:green",
               "noise": "tab:red"}
SECTION_TITLES = {"stage1": "stage 1 alone", "cao": "CAO"}
FIGURE = "budget.png"


def plot_budget(budget: dict, out_dir: Path, name: str = "budget", title: str = "") -> Path:
    """Write ``<name>.png`` and ``<name>.csv`` into ``out_dir``; return the PNG path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sections = [s for s in SECTION_TITLES if s in budget]
    sep = np.asarray(budget["separation_lambda_d"], dtype=float)
    fig = Figure(figsize=(11, 3.6 * len(sections)))
    FigureCanvasAgg(fig)
    rows = []
    for i, sec in enumerate(sections):
        terms = budget[sec]
        ax_w = fig.add_subplot(len(sections), 2, 2 * i + 1)
        ax_c = fig.add_subplot(len(sections), 2, 2 * i + 2)
        bottom = 0.0
        for t in TERMS:
            w2 = (terms[t]["wfe_nm"] or 0.0) ** 2
            ax_w.bar(0, w2, bottom=bottom, color=TERM_COLORS[t],
                     label=f"{t} {terms[t]['wfe_nm']:.0f} nm")
            bottom += w2
            rows.append({"section": sec, "term": t, "wfe_nm": terms[t]["wfe_nm"]})
        tot = terms["total"]["wfe_nm"]
        ax_w.bar(1, tot ** 2, color="black", label=f"total {tot:.0f} nm")
        rows.append({"section": sec, "term": "total", "wfe_nm": tot})
        ax_w.set_xticks([0, 1], ["terms (stacked)", "total"])
        ax_w.set_ylabel("WFE^2 [nm^2]")
        ax_w.set_title(f"{SECTION_TITLES[sec]}: WFE^2 by term")
        ax_w.legend(fontsize=8)
        stack = np.zeros_like(sep)
        for t in TERMS:
            c = np.nan_to_num(np.asarray(terms[t]["contrast"], dtype=float), nan=0.0)
            c = np.clip(c, 0.0, None)
            ax_c.fill_between(sep, stack, stack + c, color=TERM_COLORS[t], alpha=0.8,
                              label=t, step="mid")
            stack = stack + c
            for s_, v in zip(sep, c):
                rows.append({"section": sec, "term": t, "separation_lambda_d": s_,
                             "contrast": v})
        ax_c.plot(sep, terms["total"]["contrast"], "k", lw=1.5, label="total",
                  drawstyle="steps-mid")
        ax_c.set_yscale("log")
        pos = stack[stack > 0]
        if pos.size:
            ax_c.set_ylim(pos.min() * 0.5, stack.max() * 2)
        ax_c.set_xlabel("separation [lambda/D]")
        ax_c.set_ylabel("annular mean raw contrast")
        ax_c.set_title(f"{SECTION_TITLES[sec]}: contrast by term (stacked)")
        ax_c.grid(True, alpha=0.3)
        ax_c.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    png = out_dir / f"{name}.png"
    fig.savefig(png, dpi=110)
    pd.DataFrame(rows).to_csv(out_dir / f"{name}.csv", index=False)
    return png
