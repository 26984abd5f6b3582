"""Fig. "CORRCOEFF": speckle temporal autocorrelation, of a sweep's speckle outputs
(:func:`fig_speckle`) and of one configuration's two runs (``cao-sweep speckle --plot DIR``,
:func:`plot_speckle`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from caosweep.report.data import SweepData
from caosweep.report.figures.common import (
    CAO_COLOR,
    STAGE1_COLOR,
    FigureOut,
    new_figure,
    save_figure,
    suptitle,
)
from caosweep.store.hdf5 import read_vector
from caosweep.store.heatmaps import read_group, read_rows

#: Figure written by :func:`plot_speckle` (the paper's figure label).
FIGURE = "CORRCOEFF.png"


def _speckle_curves(group: dict) -> tuple[str, np.ndarray, dict] | None:
    """(name, abscissa, {curve name: 2-D rows}) of a /speckle group of unknown layout: the
    1-D dataset named like a lag or time is the abscissa; curves are datasets whose last
    dimension has its length."""
    absc = [(n, a) for n, (a, _) in group.items() if np.ndim(a) == 1
            and any(w in n.lower().rsplit("/", 1)[-1] for w in ("lag", "tau", "time", "_s"))
            and np.asarray(a).dtype.kind in "fiu"]
    if not absc:
        return None
    name, x = absc[0]
    curves = {n: np.asarray(a, float).reshape(-1, len(x)) for n, (a, _) in group.items()
              if n != name and np.asarray(a).dtype.kind in "fiu" and np.ndim(a) >= 1
              and np.shape(a)[-1] == len(x)}
    return (name, np.asarray(x, float), curves) if curves else None


def _speckle_group_from_results(data: SweepData) -> dict:
    """The per-job speckle outputs of a sweep (/results/speckle_corr rows, (3, n_lags) each,
    annuli A1-A3, and /results/speckle_lag_s) as curves "<stage1|cao>/<annulus>"."""
    lag = read_vector(data.path, "speckle_lag_s")
    ok = data.table[data.table["status"] == "ok"]
    rows = read_rows(data.path, "speckle_corr", ok["key"])
    group: dict = {}
    if lag is None or not rows:
        return group
    group["lag_s"] = (np.asarray(lag, float), {"units": "s"})
    for _, row in ok.iterrows():
        arr = rows.get(row["key"])
        if arr is None or not np.isfinite(arr).any():
            continue
        run = "stage1" if int(row["stages"]) == 1 else "cao"
        for i, ann in enumerate(("A1", "A2", "A3")):
            name = f"{run}/{ann}"
            prev = group.get(name, (np.zeros((0, lag.size)), {}))[0]
            group[name] = (np.vstack([prev, arr[i][None, :]]), {})
    return group


def fig_speckle(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """Speckle temporal decorrelation curves (Fig. "CORRCOEFF"), from the sweep's per-job
    speckle outputs (/results/speckle_corr) or a /speckle group."""
    group = _speckle_group_from_results(data)
    if not group:
        group = read_group(data.path, "speckle")
    found = _speckle_curves(group)
    if found is None:
        notes.append(f"CORRCOEFF: /speckle is present but its layout is not recognised "
                     f"(datasets: {', '.join(sorted(group)) or 'none'}).")
        return []
    xname, x, curves = found
    units = group[xname][1].get("units", "s")
    fig = new_figure(8.0, 4.2)
    ax = fig.add_subplot()
    rows = []
    n = 0
    run_colors = {"stage1": STAGE1_COLOR, "cao": CAO_COLOR}
    styles = iter(["-", "--", ":", "-."] * 8)
    region_style: dict[str, str] = {}
    for cname, arr in curves.items():
        run, _, region = cname.partition("/")       # "<run>/<annulus>": colour by run,
        if region and region not in region_style:    # line style by annulus
            region_style[region] = next(styles)
        for i, y in enumerate(arr[:12]):
            label = cname if arr.shape[0] == 1 else f"{cname} [{i}]"
            ax.plot(x, y, lw=1.4, label=label, color=run_colors.get(run),
                    ls=region_style.get(region, "-"))
            rows += [{"curve": label, xname: a, "value": b} for a, b in zip(x, y)]
            n += 1
    ax.axhline(1 / math.e, color="0.5", lw=0.8, ls=":")
    ax.text(x[0], 1 / math.e, " 1/e", va="bottom", fontsize=7, color="0.4")
    # log lag axis (the CAO decorrelates in ms, stage 1 may take 0.1 s): zero lag is off-axis
    ax.set_xscale("log" if (x > 0).any() else "linear")
    if (x > 0).any():
        ax.set_xlim(x[x > 0].min(), x.max())
    ax.set_xlabel(f"{xname} [{units}]")
    ax.set_ylabel("temporal autocorrelation (pixel mean removed)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncols=2 if n > 6 else 1)
    suptitle(fig, data, "Speckle decorrelation")
    png, csv = save_figure(fig, out_dir, "speckle", pd.DataFrame(rows))
    return [FigureOut("speckle", "Speckle decorrelation", "Temporal autocorrelation of the "
                      "coronagraphic-image pixels in the annuli (as stored under /speckle).",
                      "CORRCOEFF", png, csv)]


def plot_speckle(directory: Path, curves: dict, zoom_s: float) -> Path:
    """The paper's Fig. "CORRCOEFF": per annulus (columns), the pixel-averaged temporal
    autocorrelation of each run over the full lag range (top) and zoomed on the first
    ``zoom_s`` seconds (bottom), with the 1/e level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from caosweep.engine.speckle import DECORRELATION_LEVEL

    names = list(next(iter(curves.values())).correlation)
    fig, axes = plt.subplots(2, len(names), figsize=(4.2 * len(names), 7), squeeze=False)
    styles = {"stage1": ("b", "stage 1 alone"), "cao": ("r", "CAO")}
    for j, name in enumerate(names):
        for row, lim in enumerate((None, zoom_s)):
            ax = axes[row, j]
            for label, c in curves.items():
                col, text = styles.get(label, ("k", label))
                tdc = c.decorrelation_time_s[name]
                tdc_txt = f"{tdc * 1e3:.1f} ms" if math.isfinite(tdc) else "n/a"
                ax.plot(c.lag_s, c.correlation[name], col, label=f"{text} (1/e: {tdc_txt})")
            ax.axhline(DECORRELATION_LEVEL, color="grey", ls=":", lw=1)
            if lim is not None:
                ax.set_xlim(0, lim)
            ax.set_ylim(min(-0.1, float(np.nanmin([np.nanmin(c.correlation[name])
                                                   for c in curves.values()]))), 1.02)
            a, b = next(iter(curves.values())).annuli_lambda_d[name]
            ax.set_title(f"{name} = {a:g}-{b:g} lambda/D" + (" (zoom)" if lim else ""))
            ax.set_xlabel("lag [s]")
            ax.set_ylabel("temporal autocorrelation")
            ax.grid(True, alpha=0.3)
            if row == 0:
                ax.legend(fontsize=8)
    fig.tight_layout()
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / FIGURE
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
