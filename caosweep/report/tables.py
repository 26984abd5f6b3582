"""The report's tables: best configuration per (r0, magnitude), status counts, Markdown.

Pure functions of :class:`~caosweep.report.data.SweepData` returning pandas DataFrames
(and text); the report writes them as ``summary.csv`` and ``summary.md``.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd

from caosweep.engine.stats import paired_wfe_difference_stderr_nm
from caosweep.report.data import SweepData
from caosweep.report.errorbars import Z_SIGNIFICANT, significant
from caosweep.report.figures.common import split_label, stage_views
from caosweep.report.select import best_index, gather
from caosweep.store.heatmaps import read_rows

#: Columns of the summary table, with their meaning (docs/REPORT.md lists them too).
SUMMARY_COLUMNS = {
    "r0_m": "Fried parameter at 550 nm [m]",
    "mag_I": "guide star I magnitude",
    "beam": "beam splitting of the best CAO job (grey split = stage 1 / stage 2 light)",
    "gain1": "stage-1 integrator gain of the best CAO job",
    "gain2": "stage-2 integrator gain of the best CAO job (0: stage 2 off, the CAO is then "
             "stage 1 with the CAO's light split)",
    "rate2_hz": "stage-2 frame rate of the best CAO job [Hz]",
    "wfe_cao_nm": "residual WFE of the best CAO job [nm RMS]",
    "wfe_cao_stderr_nm": "standard error of wfe_cao_nm [nm] (docs/STATISTICS.md)",
    "contrast_40mas_cao": "raw contrast at 40 mas of that job",
    "wfe_stage1_nm": "best residual WFE of stage 1 alone [nm RMS]",
    "wfe_stage1_stderr_nm": "standard error of wfe_stage1_nm [nm] (NaN: the stage-1 residual "
                            "inside the CAO runs, or an older file)",
    "contrast_40mas_stage1": "raw contrast at 40 mas of that stage-1-alone job",
    "wfe_improvement": "stage-1-alone WFE / CAO WFE",
    "contrast_improvement": "stage-1-alone contrast / CAO contrast at 40 mas",
    "wfe_difference_stderr_nm": "standard error of wfe_cao_nm - wfe_stage1_nm [nm]: paired "
                                "over the two jobs' common segments (same turbulence) when "
                                "their WFE series are stored, else sqrt(se_cao^2 + se_1^2)",
    "wfe_difference": f"CAO vs stage 1 alone: better / worse if the WFE difference exceeds "
                      f"{Z_SIGNIFICANT:g} x wfe_difference_stderr_nm, else not significant "
                      f"(greyed in the report); n/a without errors",
    "jobs_ok": "finished ok / grid jobs at this (r0, magnitude)",
}


def _beam_text(row) -> str:
    if row is None:
        return ""
    if str(row["beam"]) == "dichroic":
        return "dichroic"
    return f"grey {split_label(row['split'])}"


def best_table(data: SweepData) -> pd.DataFrame:
    """Best configuration per (r0, magnitude): the CAO job of lowest WFE over every other
    axis (split or beam, gains), its contrast at 40 mas, and the improvement over the best
    stage-1-alone job (or, without such jobs, the stage-1 residual inside the CAO runs).

    Returns
    -------
    pandas.DataFrame
        One row per (r0, magnitude) with the columns of :data:`SUMMARY_COLUMNS`.
    """
    keep = [a for a in ("r0", "mag") if data.has_axis(a)]
    wfe_views = stage_views(data, "wfe_nm")
    cao, st1 = wfe_views.get("cao"), wfe_views.get("stage1")
    shape = tuple(len(data.values(a)) for a in keep)

    def pick(view):
        if view is None or data.metric(view.criterion) is None:
            return None
        return best_index(data.metric(view.criterion), data.axes, keep, view.fixed)

    i_cao, i_st1 = pick(cao), pick(st1)
    c40 = data.metric("contrast_40mas")
    total = (data.hm.status > -2).astype(float)
    ok = (data.hm.status == 0).astype(float)
    rows = []
    for cell in np.ndindex(*shape):
        fixed = dict(zip(keep, cell))
        r = {"r0_m": data.values("r0")[fixed["r0"]] if "r0" in fixed else data.constant("r0"),
             "mag_I": data.values("mag")[fixed["mag"]] if "mag" in fixed
             else data.constant("mag")}
        job = None
        if i_cao is not None and (i_cao[cell] >= 0).all():
            row_i = int(data.cell_row[tuple(i_cao[cell])])
            job = data.table.iloc[row_i] if row_i >= 0 else None
        r["beam"] = _beam_text(job)
        r["gain1"] = float(job["gain1"]) if job is not None else math.nan
        r["gain2"] = float(job["gain2"]) if job is not None else math.nan
        r["rate2_hz"] = _rate2(data, job)
        r["wfe_cao_nm"] = float(gather(data.metric("wfe_nm"), i_cao[cell])) \
            if i_cao is not None else math.nan
        r["contrast_40mas_cao"] = float(gather(c40, i_cao[cell])) \
            if i_cao is not None and c40 is not None else math.nan
        r["wfe_stage1_nm"] = float(gather(data.metric(st1.metric), i_st1[cell])) \
            if i_st1 is not None else math.nan
        own_stage1 = st1 is not None and st1.metric == "wfe_nm"
        se = data.metric("wfe_nm_stderr")
        r["wfe_cao_stderr_nm"] = float(gather(se, i_cao[cell])) \
            if i_cao is not None and se is not None else math.nan
        r["wfe_stage1_stderr_nm"] = float(gather(se, i_st1[cell])) \
            if own_stage1 and se is not None else math.nan
        job1 = None
        if own_stage1 and i_st1 is not None and (i_st1[cell] >= 0).all():
            row_1 = int(data.cell_row[tuple(i_st1[cell])])
            job1 = data.table.iloc[row_1] if row_1 >= 0 else None
        paired = _paired_stderr(data, job, job1)
        se_d = paired if math.isfinite(paired) else math.hypot(r["wfe_cao_stderr_nm"],
                                                               r["wfe_stage1_stderr_nm"])
        r["wfe_difference_stderr_nm"] = se_d
        sig = significant(r["wfe_cao_nm"], se_d / math.sqrt(2), r["wfe_stage1_nm"],
                          se_d / math.sqrt(2))
        r["wfe_difference"] = "n/a" if sig is None else "not significant" if not sig \
            else "better" if r["wfe_cao_nm"] < r["wfe_stage1_nm"] else "worse"
        r["contrast_40mas_stage1"] = float(gather(c40, i_st1[cell])) \
            if own_stage1 and c40 is not None else math.nan
        with np.errstate(all="ignore"):
            r["wfe_improvement"] = r["wfe_stage1_nm"] / r["wfe_cao_nm"]
            r["contrast_improvement"] = r["contrast_40mas_stage1"] / r["contrast_40mas_cao"]
        sel = tuple(fixed.get(a, slice(None)) for a in data.axes)
        r["jobs_ok"] = f"{int(ok[sel].sum())}/{int(total[sel].sum())}"
        rows.append(r)
    return pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))


def _paired_stderr(data: SweepData, cao, st1) -> float:
    """Paired error of WFE(cao) - WFE(stage 1 alone) from the two jobs' stored per-frame
    series (engine.stats.paired_wfe_difference_stderr_nm), segments of the CAO job's
    ``segment_s``; NaN when a job, its series or its segment length is missing."""
    if cao is None or st1 is None or "segment_s" not in cao:
        return math.nan
    seg_s = float(cao["segment_s"])
    rate1 = data.stage1_rate_hz
    burn = int(round(data.burn_in_s * rate1)) if math.isfinite(data.burn_in_s) else -1
    if not math.isfinite(seg_s) or burn < 0:
        return math.nan
    rows = read_rows(data.path, "wfe_series_nm", [cao["key"], st1["key"]])
    if len(rows) < 2:
        return math.nan
    a, b = rows[cao["key"]][burn:, 2], rows[st1["key"]][burn:, 1]
    return paired_wfe_difference_stderr_nm(a, b, int(round(seg_s * rate1)))


def _rate2(data: SweepData, job) -> float:
    """The stage-2 rate of a job: its /jobs column ``rate2`` (rate_search2), else the
    sweep's configured rate."""
    if job is None:
        return math.nan
    if "rate2" in job and math.isfinite(float(job["rate2"])):
        return float(job["rate2"])
    try:
        return float(json.loads(data.attrs.get("base_config_json", "{}"))["stage2"]["rate_hz"])
    except (KeyError, TypeError, ValueError):
        return math.nan


def status_counts(data: SweepData) -> pd.DataFrame:
    """Jobs per kind (grid / search1 / search2) and status (ok, diverged, failed,
    missing)."""
    t = data.table
    kind = t["kind"] if "kind" in t else pd.Series("grid", index=t.index)
    df = pd.crosstab(kind.rename("kind"), t["status"].rename("status"))
    for c in ("ok", "diverged", "failed", "missing"):
        if c not in df:
            df[c] = 0
    df = df[["ok", "diverged", "failed", "missing"]
            + [c for c in df.columns if c not in ("ok", "diverged", "failed", "missing")]]
    df["total"] = df.sum(axis=1)
    return df.reset_index()


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            return "n/a"
        return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.3e}"
    return str(v)


def to_markdown(df: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table of ``df`` (3 significant digits, NaN = n/a)."""
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(_cell(v).replace("|", "/") for v in row) + " |")
    return "\n".join(lines) + "\n"


def format_cell(v) -> str:
    """The text of one table cell as the report shows it."""
    return _cell(v)
