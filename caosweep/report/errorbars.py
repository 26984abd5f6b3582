"""Statistical errors in the report: error bars and bands on curves, significance of a
difference, and which gain grids are too small to draw.

The errors are the jobs' own (``wfe_nm_stderr``, ``contrast_40mas_stderr``,
``contrast_stderr``: engine.stats, docs/STATISTICS.md), one standard error.  A difference
between two jobs is called significant when it exceeds :data:`Z_SIGNIFICANT` times
``sqrt(se_a^2 + se_b^2)``: conservative for jobs of one sweep, which share their turbulence
(common random numbers) so that their difference is better determined than either value.
"""

from __future__ import annotations

import math

import numpy as np

#: Standard errors a difference must exceed to count as significant.
Z_SIGNIFICANT = 2.0

#: Metric -> the heatmap of its standard error.
STDERR_OF = {"wfe_nm": "wfe_nm_stderr", "contrast_40mas": "contrast_40mas_stderr",
             "contrast": "contrast_stderr"}


def stderr_map(data, metric: str) -> np.ndarray | None:
    """The standard-error heatmap of ``metric`` (None if the file has none: older files,
    or a metric without one, e.g. the stage-1 residual inside the CAO runs)."""
    name = STDERR_OF.get(metric)
    return None if name is None else data.metric(name)


def draw_errorbars(ax, x, y, err, color: str) -> None:
    """One-standard-error bars on the points (x, y); nothing where ``err`` is NaN or
    absent."""
    if err is None:
        return
    x, y, err = (np.asarray(a, float) for a in (x, y, err))
    ok = np.isfinite(y) & np.isfinite(err)
    if ok.any():
        ax.errorbar(x[ok], y[ok], yerr=err[ok], fmt="none", ecolor=color, elinewidth=1.2,
                    capsize=3, alpha=0.9)


def draw_band(ax, x, y, err, color: str) -> None:
    """A shaded one-standard-error band around the curve (x, y) (log axes: clipped above
    0)."""
    if err is None:
        return
    x, y, err = (np.asarray(a, float) for a in (x, y, err))
    ok = np.isfinite(y) & np.isfinite(err)
    if ok.any():
        lo = np.where(ok, np.maximum(y - err, y * 1e-3), np.nan)
        ax.fill_between(x, lo, np.where(ok, y + err, np.nan), color=color, alpha=0.2, lw=0)


def significant(a: float, se_a: float, b: float, se_b: float,
                z: float = Z_SIGNIFICANT) -> bool | None:
    """True if ``|a - b| > z sqrt(se_a^2 + se_b^2)``, False if not, None if an error is
    unknown."""
    vals = (a, se_a, b, se_b)
    if not all(v is not None and math.isfinite(float(v)) for v in vals):
        return None
    return abs(a - b) > z * math.hypot(se_a, se_b)


def degenerate_gain_grid(data) -> str:
    """Why the gain heatmaps are not drawn ("" if they are): a grid of one stage-1 or one
    stage-2 gain (1 x 1 or 1 x N) is a table row, not a heatmap."""
    for g1, g2 in (("gain1", "gain2"), ("gain1_factor", "gain2_factor")):
        if data.has_axis(g1) and data.has_axis(g2):
            n1, n2 = len(data.values(g1)), len(data.values(g2))
            if min(n1, n2) < 2:
                return (f"the gain grid is {n1} x {n2} ({g1} x {g2}): a degenerate heatmap; "
                        f"the gains of each flux point are in the summary table")
            return ""
    return ""
