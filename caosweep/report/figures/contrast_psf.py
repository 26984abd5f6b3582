"""Fig. "contrast_and_psf": contrast curves and coronagraphic PSFs of the showcase
configurations."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.colors import LogNorm
from matplotlib.patches import Circle

from caosweep.report.data import PROXIMA_MAG_I, SweepData
from caosweep.report.errorbars import draw_band, stderr_map
from caosweep.report.figures.common import (
    FigureOut,
    beam_variants,
    new_figure,
    r0_panels,
    save_figure,
    stage_views,
    suptitle,
)
from caosweep.report.select import best_index, gather, gather_objects
from caosweep.store.heatmaps import read_rows


def showcase_cells(data: SweepData) -> list[dict]:
    """The jobs shown in the contrast/PSF and WFE-vs-time figures: per r0 and beam
    splitting, the best (lowest WFE) stage-1-alone and CAO jobs at the magnitude nearest the
    paper's Proxima Cen (I = 7.41) among those with results (with both systems if possible).
    Each entry: r0/beam labels, mag, and per system (``stage1``/``cao``) the view, the grid
    index and the job key; panels without any finished job are left out."""
    views = stage_views(data, "contrast")
    views = {k: v for k, v in views.items() if v.metric == "contrast"}
    wfe = data.metric("wfe_nm")
    if wfe is None:
        return []
    if data.has_axis("mag"):
        mags = data.values("mag")
        order = sorted(range(len(mags)), key=lambda i: abs(mags[i] - PROXIMA_MAG_I))
        candidates = [({"mag": i}, mags[i]) for i in order]
    else:
        candidates = [({}, data.constant("mag"))]
    keys = data.job_values("key")
    out = []
    for plabel, pfixed in r0_panels(data):
        for vlabel, vfixed, _ in beam_variants(data):
            found = []
            for mag_fixed, mag in candidates:
                systems = {}
                for k, v in views.items():
                    idx = best_index(wfe, data.axes, [], {**pfixed, **vfixed, **mag_fixed,
                                                          **v.fixed})
                    if np.isfinite(gather(wfe, idx)):
                        systems[k] = {"view": v, "index": idx,
                                      "key": gather_objects(keys, idx)[()]}
                if systems:
                    found.append((len(systems), mag, systems))
                if len(systems) == len(views):
                    break
            if found:
                _, mag, systems = max(found, key=lambda f: f[0])    # first of the most
                out.append({"r0": plabel, "beam": vlabel, "mag": mag, "systems": systems})
    return out


def fig_contrast_psf(data: SweepData, out_dir: Path, notes: list[str]) -> list[FigureOut]:
    """Raw contrast curves and long-exposure coronagraphic PSFs, stage 1 alone and CAO
    (Figs. "contrast_and_psf")."""
    curves = data.metric("contrast")
    sep_l, sep_m = data.hm.separation_lambda_d, data.hm.separation_mas
    if curves is None or sep_l is None or not np.isfinite(curves).any():
        notes.append("contrast_and_psf: no finished job with a contrast curve yet.")
        return []
    cells = showcase_cells(data)
    has_stage1 = "stage1" in stage_views(data, "contrast")
    if not has_stage1:
        notes.append("contrast_and_psf: the sweep has no stage-1-alone (stages = 1) jobs: "
                     "CAO curves only.")
    if not cells:
        notes.append("contrast_and_psf: no finished job with a contrast curve yet.")
    keys = [s["key"] for c in cells for s in c["systems"].values()]
    psfs = read_rows(data.path, "coronagraphic_psf", keys)
    scale = float(np.nanmedian(sep_m / sep_l)) if sep_m is not None else math.nan
    sep_c = data.contrast_sep_mas
    outs = []
    for n, c in enumerate(cells):
        systems = [c["systems"][k] for k in ("stage1", "cao") if k in c["systems"]]
        fig = new_figure(4.6 + 3.2 * len(systems), 3.9)
        gs = fig.add_gridspec(1, 1 + len(systems), width_ratios=[1.5] + [1] * len(systems))
        ax = fig.add_subplot(gs[0, 0])
        rows = []
        for s in systems:
            v = s["view"]
            y = gather(curves, s["index"])
            ax.semilogy(sep_l, y, color=v.color, ls=v.linestyle, lw=1.8, label=v.label)
            se = stderr_map(data, "contrast")              # report.errorbars
            e = gather(se, s["index"]) if se is not None else np.full(len(sep_l), np.nan)
            draw_band(ax, sep_l, y, e, v.color)
            for a, b, cval, err in zip(sep_l, sep_m if sep_m is not None else sep_l * np.nan,
                                       y, e):
                rows.append({"system": v.label, "separation_lambda_d": a,
                             "separation_mas": b, "contrast": cval, "contrast_stderr": err})
        if math.isfinite(scale):
            ax.axvline(sep_c / scale, color="0.4", ls=":", lw=1)
            ax.text(sep_c / scale, 0.02, f" {sep_c:g} mas", transform=ax.get_xaxis_transform(),
                    fontsize=7, color="0.3")
            top = ax.secondary_xaxis("top", functions=(lambda x: x * scale,
                                                       lambda x: x / scale))
            top.set_xlabel("separation [mas]")
        ax.set_xlabel("separation [lambda/D]")
        ax.set_ylabel("raw contrast (annulus std / PSF peak)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        imgs = [psfs.get(s["key"]) for s in systems]
        fin = np.concatenate([i[np.isfinite(i) & (i > 0)].ravel() for i in imgs
                              if i is not None] or [np.zeros(0)])
        norm = LogNorm(max(float(fin.max()) * 1e-4, float(np.percentile(fin, 1))),
                       float(fin.max())) if fin.size else None
        im, psf_axes = None, []
        for col, (s, img) in enumerate(zip(systems, imgs), start=1):
            a = fig.add_subplot(gs[0, col])
            psf_axes.append(a)
            if img is None or norm is None:
                a.text(0.5, 0.5, "no PSF stored", ha="center", va="center",
                       transform=a.transAxes)
                a.set_axis_off()
                continue
            half = img.shape[0] / 2 / data.psf_sampling
            im = a.imshow(np.where(img > 0, img, np.nan), origin="lower", norm=norm,
                          cmap="inferno", extent=(-half, half, -half, half))
            if math.isfinite(scale):
                a.add_patch(Circle((0, 0), sep_c / scale, fill=False, ec="cyan", ls=":",
                                   lw=1))
            a.set_title(s["view"].label, fontsize=9)
            a.set_xlabel("x [lambda/D]")
            a.set_ylabel("y [lambda/D]")
        if im is not None:
            fig.colorbar(im, ax=psf_axes, label="intensity / PSF peak", shrink=0.85)
        cfg = _showcase_config(data, c)
        suptitle(fig, data, f"Contrast and coronagraphic PSF, {cfg}")
        name = f"contrast_psf_{n + 1}"
        png, csv = save_figure(fig, out_dir, name, pd.DataFrame(rows))
        cap = (f"Left: raw contrast against separation (lambda/D below, mas above; dotted "
               f"line at {sep_c:g} mas; bands: one standard error) for "
               f"{', '.join(s['view'].label for s in systems)}. "
               f"Right: long-exposure perfect-coronagraph PSFs, log scale, in units of the "
               f"non-coronagraphic PSF peak (dotted circle: {sep_c:g} mas). {cfg}.")
        if "stage1" not in c["systems"] and has_stage1:
            notes.append(f"contrast_and_psf ({c['r0']}, {c['beam']}): no finished "
                         f"stage-1-alone job at the magnitude shown.")
        outs.append(FigureOut(name, f"Contrast and PSF ({c['r0']}, {c['beam']})", cap,
                              "contrast_and_psf", png, csv))
    return outs


def _showcase_config(data: SweepData, c: dict) -> str:
    parts = [p for p in (c["r0"], c["beam"]) if p]
    if c["mag"] is not None:
        parts.append(f"I = {float(c['mag']):g}")
    g = []
    for k, s in c["systems"].items():
        row = data.table.iloc[int(data.cell_row[tuple(s["index"])])]
        gains = f"g1 {row['gain1']:.3g}" + (f", g2 {row['gain2']:.3g}" if k == "cao" else "")
        g.append(f"{'CAO' if k == 'cao' else 'stage 1'}: {gains}")
    return ", ".join(parts) + (f" ({'; '.join(g)})" if g else "")
