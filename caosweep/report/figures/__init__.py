"""The report's figures (matplotlib, Agg), one module per figure family of the paper's Sec. 3.

Every figure function takes the :class:`~caosweep.report.data.SweepData` and the output
directory, writes ``<name>.png`` and the plotted data as ``<name>.csv`` next to it, and
returns a list of :class:`FigureOut` (empty when the sweep holds nothing to draw, with the
reason added to ``notes``).  :data:`FIGURES`, the one list of the report's figures, gives
them in report order; :func:`plan` says which ones the sweep's axes and contents allow.

Modules: :mod:`~.common` (FigureOut, labels, views, drawing helpers), :mod:`~.split`
("SplitVSMag"), :mod:`~.gains` ("OptiGainCheck"), :mod:`~.vs_mag` ("RMS_STG1_STG2",
"contrast_mag"), :mod:`~.contrast_psf` ("contrast_and_psf"), :mod:`~.wfe_series` (WFE
against time), :mod:`~.optical_gains` ("OpticalGain"), :mod:`~.speckle` ("CORRCOEFF"),
:mod:`~.budget` (error budget), :mod:`~.searches` (the evaluated points of the gain
searches), :mod:`~.controllers` (WFE and A1 contrast per stage-2
controller), :mod:`~.analytic_overlay` (two fidelities of a sweep overlaid, ``report
--compare``).  The single-configuration commands draw theirs with the
same modules (``optical-gains --plot``, ``speckle --plot``, ``budget --plot``) and
:mod:`~.control` (``analyze --plot``: the Sec. 2 figures).

Conventions shared by the figures (see docs/REPORT.md):

- "CAO" = jobs with ``stages`` = 2, "stage 1 alone" = ``stages`` = 1.  Without a stages
  axis of both values, the stage-1 curve of a WFE figure is the stage-1 residual inside the
  CAO runs (the same loop: stage 1 does not see stage 2).
- Axes a figure does not show are either fixed (one panel or curve per value) or reduced:
  each plotted value is the best (lowest WFE) over them, and every other quantity comes
  from that same job.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from caosweep.report.data import SweepData
from caosweep.report.errorbars import degenerate_gain_grid
from caosweep.report.figures.analytic_overlay import fig_fidelity_overlay, overlay_need
from caosweep.report.figures.budget import fig_budget
from caosweep.report.figures.common import FigureOut, beam_label, split_label, stage_views
from caosweep.report.figures.contrast_psf import fig_contrast_psf
from caosweep.report.figures.controllers import controllers_need, fig_controllers
from caosweep.report.figures.gains import fig_gains, gain_axes
from caosweep.report.figures.optical_gains import fig_optical_gains
from caosweep.report.figures.searches import fig_gain_searches, has_evaluations
from caosweep.report.figures.speckle import fig_speckle
from caosweep.report.figures.split import fig_split_vs_mag
from caosweep.report.figures.vs_mag import fig_contrast_mag, fig_wfe_vs_mag
from caosweep.report.figures.wfe_series import fig_wfe_series

__all__ = ["FIGURES", "FigureFunc", "FigureOut", "beam_label", "plan", "split_label",
           "stage_views"]


FigureFunc = Callable[[SweepData, Path, list], list]

#: (paper label, figure function, requirement test returning "" or the reason it is absent)
FIGURES: tuple[tuple[str, FigureFunc, Callable[[SweepData], str]], ...] = (
    ("SplitVSMag", fig_split_vs_mag,
     lambda d: "" if d.has_axis("split") and d.has_axis("mag")
     else "needs the axes split and mag"),
    ("OptiGainCheck", fig_gains,
     lambda d: degenerate_gain_grid(d) if gain_axes(d)
     else "needs the axes gain1 and gain2 (or gain1_factor and gain2_factor)"),
    ("gain searches", fig_gain_searches, has_evaluations),
    ("RMS_STG1_STG2", fig_wfe_vs_mag,
     lambda d: "" if d.has_axis("mag") else "needs the axis mag"),
    ("contrast_and_psf", fig_contrast_psf,
     lambda d: "" if "contrast" in d.inventory["results_arrays"]
     else "needs contrast curves in /results (no finished job has one)"),
    ("contrast_mag", fig_contrast_mag,
     lambda d: "" if d.has_axis("mag") else "needs the axis mag"),
    ("WFE vs time", fig_wfe_series,
     lambda d: "" if "wfe_series_nm" in d.inventory["results_arrays"]
     else "needs /results/wfe_series_nm"),
    ("OpticalGain", fig_optical_gains,
     lambda d: "" if "optical_gains" in d.inventory["results_arrays"]
     else "the sweep holds no /results/optical_gains"),
    ("CORRCOEFF", fig_speckle,
     lambda d: "" if (d.inventory["speckle"] or "speckle_corr" in d.inventory["results_arrays"])
     else "the sweep holds no speckle outputs (sweep.outputs = [\"speckle\"])"),
    ("budget", fig_budget,
     lambda d: "" if "budget_wfe_nm" in d.inventory["results_arrays"]
     else "the sweep holds no error budget (sweep.outputs = [\"budget\"])"),
    ("controllers", fig_controllers, controllers_need),
    ("fidelity overlay", fig_fidelity_overlay, overlay_need),
)


def plan(data: SweepData) -> list[tuple[str, FigureFunc | None, str]]:
    """(label, function or None, reason absent) for every figure of :data:`FIGURES`."""
    out = []
    for label, func, need in FIGURES:
        why = need(data)
        out.append((label, None if why else func, why))
    return out
