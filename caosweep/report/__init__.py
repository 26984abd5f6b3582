"""Reports of a results file: figures (PNG + CSV), summary tables and one ``index.html``.

``build_report(path, out_dir)`` reads the file through ``caosweep.store`` (read-only: a
sweep still running may be reported), draws every figure the sweep's axes allow
(:data:`caosweep.report.figures.FIGURES`), writes ``summary.csv`` / ``summary.md``
(:mod:`caosweep.report.tables`), ``heatmaps.csv`` (every scalar heatmap, one row per grid
cell) and ``index.html`` (:mod:`caosweep.report.html`).  What cannot be drawn is listed as a
note.  Layout and figure rules: docs/REPORT.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from caosweep.params import CONFIG_PARAMETERS
from caosweep.report.data import SweepData, load_sweep
from caosweep.report.figures import FigureOut, plan
from caosweep.report.html import render_index
from caosweep.report.tables import best_table, status_counts, to_markdown
from caosweep.store.hdf5 import read_consistent
from caosweep.store.heatmaps import CURVES, STATUS_CODES

__all__ = ["Report", "build_report", "default_out_dir", "heatmap_frame", "load_sweep"]


@dataclass
class Report:
    """What :func:`build_report` wrote.

    Attributes
    ----------
    out_dir : Path
        The report directory.
    index : Path
        ``index.html``.
    figures : list of FigureOut
        The figures, in report order.
    notes : list of str
        What is missing or could not be drawn.
    summary : pandas.DataFrame
        The best-configuration table (also in summary.csv / summary.md).
    """

    out_dir: Path
    index: Path
    figures: list[FigureOut] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    summary: pd.DataFrame | None = None


def default_out_dir(path: str | Path) -> Path:
    """``results/<file stem>-report`` (relative to the working directory)."""
    return Path("results") / f"{Path(path).stem}-report"


def heatmap_frame(data: SweepData) -> pd.DataFrame:
    """Every scalar heatmap as one long table: one row per grid cell, the axis values, the
    status name and each metric (curves are left out: they are in the figures' CSV)."""
    axes = data.hm.axes
    shape = data.hm.shape
    grids = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij") if shape else []
    cols = {a: np.asarray(v, dtype=object)[g.ravel()] for (a, v), g in zip(axes.items(),
                                                                            grids)}
    names = {code: name for name, code in STATUS_CODES.items()}
    cols["status"] = [names.get(int(s), str(s)) for s in np.ravel(data.hm.status)]
    for m, arr in data.hm.maps.items():
        if m not in CURVES:
            cols[m] = np.ravel(arr)
    return pd.DataFrame(cols)


def _failures(data: SweepData) -> pd.DataFrame:
    t = data.table
    bad = t[t["status"].isin(["failed", "diverged"])]
    cols = [c for c in ("key", "kind", "status", *CONFIG_PARAMETERS, "diverged_at_s",
                        "message") if c in bad]
    return bad[cols].reset_index(drop=True)


def build_report(path: str | Path, out_dir: str | Path | None = None,
                 compare: str | Path | None = None) -> Report:
    """Write the report of the results file ``path`` into ``out_dir``.

    Parameters
    ----------
    path : path-like
        A cao-sweep results file (complete or partial).
    out_dir : path-like, optional
        Report directory (created); default :func:`default_out_dir`.
    compare : path-like, optional
        A second results file, the same sweep at another fidelity (a results file holds
        one): the figure "fidelity overlay" draws both (docs/REPORT.md).

    Returns
    -------
    Report

    Raises
    ------
    caosweep.sweep.spec.SpecError
        If ``path`` is missing or not a results file (one-line message).
    """
    data = read_consistent(Path(path), load_sweep)       # a running sweep: between writes
    if compare is not None:
        data.compare = read_consistent(Path(compare), load_sweep)
    out = Path(out_dir) if out_dir is not None else default_out_dir(path)
    out.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    counts = data.hm.counts()
    if counts["missing"]:
        notes.append(f"Partial sweep: {counts['missing']} of {data.hm.status.size} grid "
                     f"cells have no finished job yet; figures show what is there (grey "
                     f"cells, gaps in curves).")
    if counts["failed"] or counts["diverged"]:
        notes.append(f"{counts['failed']} grid jobs failed and {counts['diverged']} diverged "
                     f"(listed below); their cells are empty.")
    figures: list[FigureOut] = []
    for label, func, why in plan(data):
        if func is None:
            notes.append(f"{label}: not drawn, {why}.")
            continue
        try:
            figures += func(data, out, notes)
        except Exception as exc:                   # one bad figure must not lose the rest
            notes.append(f"{label}: could not be drawn ({type(exc).__name__}: {exc}).")
    summary = best_table(data)
    summary.to_csv(out / "summary.csv", index=False, float_format="%.6g")
    md = [f"# Sweep {data.name}: best configuration per (r0, magnitude)\n",
          f"Source: `{data.path}`\n", to_markdown(summary)]
    (out / "summary.md").write_text("\n".join(md), encoding="utf-8")
    heatmap_frame(data).to_csv(out / "heatmaps.csv", index=False, float_format="%.6g")
    index = out / "index.html"
    index.write_text(render_index(data.name, str(data.path), status_counts(data), figures,
                                  notes, summary, _failures(data), data.attrs),
                     encoding="utf-8")
    return Report(out_dir=out, index=index, figures=figures, notes=notes, summary=summary)
