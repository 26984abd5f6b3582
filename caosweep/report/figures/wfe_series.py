"""The WFE against time of the showcase configurations."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from caosweep.report.data import SweepData
from caosweep.report.figures.common import (
    FigureOut,
    new_figure,
    save_figure,
    split_label,
    suptitle,
)
from caosweep.report.figures.contrast_psf import showcase_cells
from caosweep.store.heatmaps import read_rows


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
    fig = new_figure(8.5, 4.2)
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
    suptitle(fig, data, "Residual WFE against time")
    png, csv = save_figure(fig, out_dir, "wfe_vs_time", pd.DataFrame(rows))
    cap = ("Instantaneous residual WFE (after the last active stage) per stage-1 frame, for "
           "the jobs of the contrast figures; the shaded start is the burn-in, excluded from "
           "the averages.")
    return [FigureOut("wfe_vs_time", "WFE against time", cap, "", png, csv)]
