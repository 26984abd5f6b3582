"""The stacked error-budget figures (``docs/physics/budget.md``): per flux point of a sweep
(``sweep.outputs = ["budget"]``, :func:`fig_budget`) and of one configuration
(``cao-sweep budget --plot DIR``, :func:`plot_budget`).

:func:`plot_budget` takes the JSON-ready dict of
:meth:`caosweep.engine.budget.Budget.summary`.  One row per section (stage 1 alone, CAO):
left, the WFE^2 of each term stacked in one bar, with the total beside it; right, the term
contrast curves (annular mean raw contrast) stacked against separation, with the total's
curve.  The plotted numbers are written to a CSV next to the PNG.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from caosweep.report.data import SweepData
from caosweep.report.figures.common import (
    FigureOut,
    new_figure,
    save_figure,
    suptitle,
)
from caosweep.store.heatmaps import read_rows

#: Colours of the terms (stacking order of engine.budget.TERMS).
TERM_COLORS = {"fitting": "tab:grey", "servo_lag": "tab:blue", "aliasing": "tab:green",
               "noise": "tab:red"}
SECTION_TITLES = {"stage1": "stage 1 alone", "cao": "CAO"}
FIGURE = "budget.png"


def fig_budget(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """Stacked error budget per (r0, magnitude), from the budget jobs of
    ``sweep.outputs = ["budget"]`` (/results/budget_*): one panel per r0, per magnitude
    (and beam/split) two bars side by side, stage 1 alone and CAO, each the WFE^2 of the
    four terms stacked, with the measured total's WFE^2 marked (the gap is the terms'
    cross-correlation, engine.budget)."""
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
    fig = new_figure(min(18.0, max(6.0, 2.5 + 1.3 * n_points)), 4.6)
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
    suptitle(fig, data, "Error budget per (r0, magnitude): stage 1 alone and CAO")
    png, csv = save_figure(fig, out_dir, "budget", pd.DataFrame(rows))
    return [FigureOut("budget", "Error budget", "WFE^2 of the residual's terms (fitting, "
                      "servo-lag, aliasing, noise; docs/physics/budget.md) stacked, for "
                      "stage 1 alone and the CAO at each flux point, with the gains of the "
                      "best grid job there; the black line is the measured total (above or "
                      "below the stack by the terms' cross-correlation).  The CSV also "
                      "holds each term's A1-A3 contrast and decorrelation times.", "",
                      png, csv)]


def plot_budget(budget: dict, out_dir: Path, name: str = "budget", title: str = "") -> Path:
    """Write ``<name>.png`` and ``<name>.csv`` into ``out_dir``; return the PNG path."""
    from caosweep.engine.budget import TERMS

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
