"""Fig. "OpticalGain": the pyramid's optical gain per mode, of a sweep's jobs
(/results/optical_gains, :func:`fig_optical_gains`) and of one configuration
(``cao-sweep optical-gains --plot FILE``, :func:`plot_optical_gains`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from caosweep.report.data import SweepData
from caosweep.report.figures.common import (
    FigureOut,
    new_figure,
    save_figure,
    suptitle,
)
from caosweep.store.heatmaps import read_rows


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
    fig = new_figure(7.5, 4.0)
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
    suptitle(fig, data, "Stage-2 pyramid optical gains per mode")
    png, csv = save_figure(fig, out_dir, "optical_gains", pd.DataFrame(rows))
    return [FigureOut("optical_gains", "Pyramid optical gains", "Optical gain of the "
                      "unmodulated pyramid per controlled KL mode (1 = linear regime).",
                      "OpticalGain", png, csv)]


def plot_optical_gains(path: Path, og, title: str) -> None:
    """Optical gain against the KL mode number (with the standard error over screens)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = np.arange(1, og.n_modes + 1)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(modes, og.gains, "b.-", label=f"mean over modes {og.mean:.3f}")
    se = og.standard_error
    if np.all(np.isfinite(se)):
        ax.fill_between(modes, og.gains - se, og.gains + se, color="b", alpha=0.2,
                        label=f"standard error ({og.n_screens} screens)")
    ax.set_xlabel("stage-2 KL mode")
    ax.set_ylabel("optical gain")
    ax.set_ylim(0, 1.05)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
