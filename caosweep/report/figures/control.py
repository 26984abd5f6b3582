"""The paper's Sec. 2 figures of ``cao-sweep analyze --plot DIR`` (matplotlib, Agg): "sinus",
"RTFs", "PSDs", "NRTFs" and "PSDsNoise" as PNG files (theory: ``docs/CONTROL.md``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from caosweep.control import loops, multirate, spectra, transfer
from caosweep.control import timedomain as td

#: Figure names written by :func:`write_figures` (the paper's figure labels).
FIGURES = ("sinus", "RTFs", "PSDs", "NRTFs", "PSDsNoise")


def _positive(c, *arrays):
    keep = c > 0
    return (c[keep],) + tuple(a[keep] for a in arrays)


def _frequency_axes(axes, ylabel: str, ylim: tuple, legend_fontsize=None) -> None:
    """The common look of the log-frequency panels: labels, range, legend, grid."""
    for ax in axes:
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel(ylabel)
        ax.set_ylim(*ylim)
        ax.legend(fontsize=legend_fontsize)
        ax.grid(True, which="both", alpha=0.3)


def _save(plt, fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig_sinus(plt, cascade: loops.CascadeParams, path: Path) -> None:
    samples = 8
    dt = cascade.t2_s / samples
    per_second = round(cascade.f2_hz) * samples
    burn = per_second // 4
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, f0 in zip(axes, (40.0, 0.94 * cascade.f1_hz)):
        phi = td.sine_cell_averages(burn + per_second, dt, f0)
        ts = td.simulate_cascade(phi, samples, cascade)
        e = ts.residual2_t2[burn // samples:]
        f, p = td.periodogram(e, cascade.t2_s)
        power = p / (e.size * cascade.t2_s)          # line power |c|^2 per bin
        lf, lc = multirate.sine_response_lines(f0, cascade)
        ax.vlines(lf, 1e-12, np.abs(lc) ** 2, colors="r", label="theory")
        big = power > 1e-12 * power.max()
        ax.plot(f[big], power[big], "o", mfc="none", color="b", label="simulation")
        ax.set_yscale("log")
        ax.set_xlim(-cascade.f2_hz / 2, cascade.f2_hz / 2)
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel("line power [arb.]")
        ax.set_title(f"stage-2 residual, input sine f0 = {f0:g} Hz")
        ax.legend()
    _save(plt, fig, path)


def _fig_rtfs(plt, cascade: loops.CascadeParams, di: loops.DoubleIntegratorParams,
              path: Path) -> None:
    f = np.geomspace(0.1, cascade.f2_hz / 2, 4000)
    r1 = transfer.integrator_rtf(f, cascade.f1_hz, cascade.gain1, cascade.delay_frames)
    r2 = transfer.integrator_rtf(f, cascade.f2_hz, cascade.gain2, cascade.delay_frames)
    rd = transfer.double_integrator_rtf(f, di.rate_hz, di.gain, di.alpha, di.delay_frames)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.loglog(f, np.abs(r1 * r2) ** 2, "b", label=r"$|R_1 R_2|^2$ ($\bar\phi^{tur}$)")
    ax.loglog(f, np.abs(r2) ** 2, "r:", label=r"$|R_2|^2$ (inter-sampling)")
    ax.loglog(f, np.abs(rd) ** 2, "k", label=f"double integrator g={di.gain:.4g}, "
              f"alpha={di.alpha:.3g}")
    ax.set_title(f"RTFs: g1={cascade.gain1:.3g} at {cascade.f1_hz:g} Hz, "
                 f"g2={cascade.gain2:.3g} at {cascade.f2_hz:g} Hz")
    _frequency_axes([ax], "|RTF|^2", (1e-14, 1e2))
    _save(plt, fig, path)


def _fig_psds(plt, cascade, di, psd, path: Path) -> None:
    f_all = spectra.default_grid(cascade.f1_hz, cascade.f2_hz, psd)
    c = multirate.cascade_psds(f_all, cascade, psd)
    d = multirate.double_integrator_psds(f_all, di, psd)
    f, s_in, s_res, s_di, s_res1, s_is, s_is2 = _positive(
        f_all, c.input, c.residual_noise_free, d.residual_noise_free, c.stage1_residual,
        c.intersampling, c.intersampling_after_stage2)
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    a.loglog(f, s_in, "b", label="input (schematic)")
    a.loglog(f, s_res, "r:", label="CAO residual")
    a.loglog(f, s_di, "k", label="double integrator residual")
    b.loglog(f, s_in, color="lightblue", label="input")
    b.loglog(f, s_res1, "m--", label=r"$\bar\phi^{res,1}$ (periodised, held)")
    b.loglog(f, s_is, "g", lw=2, label=r"inter-sampling $\phi^{is}$")
    b.loglog(f, s_is2, ":", color="darkblue", label=r"$|R_2|^2 S_{is}$")
    _frequency_axes((a, b), "PSD [arb.^2/Hz]", (1e-16, 10), legend_fontsize=8)
    a.set_title(f"residual PSDs, fc = {psd.cutoff_hz:.3g} Hz, no noise")
    b.set_title("decomposition")
    _save(plt, fig, path)


def _fig_nrtfs(plt, cascade, di, path: Path) -> None:
    f = np.geomspace(0.1, cascade.f2_hz / 2, 4000)
    r1 = transfer.integrator_rtf(f, cascade.f1_hz, cascade.gain1, cascade.delay_frames)
    r2 = transfer.integrator_rtf(f, cascade.f2_hz, cascade.gain2, cascade.delay_frames)
    n1 = transfer.integrator_ntf(f, cascade.f1_hz, cascade.gain1, cascade.delay_frames)
    n2 = transfer.integrator_ntf(f, cascade.f2_hz, cascade.gain2, cascade.delay_frames)
    rd = transfer.double_integrator_rtf(f, di.rate_hz, di.gain, di.alpha, di.delay_frames)
    nd = transfer.double_integrator_ntf(f, di.rate_hz, di.gain, di.alpha, di.delay_frames)
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    a.loglog(f, np.abs(rd) ** 2, "k--", label="double integrator")
    a.loglog(f, np.abs(r1) ** 2, "b", label="stage 1")
    a.loglog(f, np.abs(r2) ** 2, "r:", label="stage 2")
    b.loglog(f, np.abs(nd) ** 2, "k--", label="double integrator")
    b.loglog(f, np.abs(n1) ** 2, "b", label="stage 1")
    b.loglog(f, np.abs(n2) ** 2, "r:", label="stage 2")
    b.loglog(f, np.abs(n1 * r2) ** 2, "--", color="gold", label="stage-1 noise x R2")
    a.set_title(f"RTFs: g1={cascade.gain1:.3g}, g2={cascade.gain2:.3g}, "
                f"DI g={di.gain:.3g} alpha={di.alpha:.3g}")
    b.set_title("noise transfer functions")
    _frequency_axes((a, b), "|TF|^2", (1e-12, 1e2), legend_fontsize=8)
    _save(plt, fig, path)


def _fig_psds_noise(plt, cascade, di, psd, path: Path) -> None:
    f_all = spectra.default_grid(cascade.f1_hz, cascade.f2_hz, psd)
    c = multirate.cascade_psds(f_all, cascade, psd)
    d = multirate.double_integrator_psds(f_all, di, psd)
    f, s_in, s_psi, s_res, s_res0, s_di, s_di0 = _positive(
        f_all, c.input, c.stage2_input, c.residual, c.residual_noise_free, d.residual,
        d.residual_noise_free)
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.loglog(f, s_in, color="grey", label="input (schematic)")
    ax.loglog(f, s_psi, "b:", label="stage-2 input (incl. inter-sampling, stage-1 noise)")
    ax.loglog(f, s_res, "r", label="CAO residual")
    ax.loglog(f, s_res0, "r-.", label="CAO residual, no noise")
    ax.loglog(f, s_di, "k-.", label="double integrator residual")
    ax.loglog(f, s_di0, ":", color="gold", label="double integrator, no noise")
    ax.set_title(f"noise variance {cascade.noise_var1:g} / {cascade.noise_var2:g} per frame")
    _frequency_axes([ax], "PSD [arb.^2/Hz]", (1e-16, 10), legend_fontsize=8)
    _save(plt, fig, path)


def write_figures(directory: Path, given: tuple, final: tuple, psd) -> list[Path]:
    """Write the five figures; ``given`` (cascade, di) are the command-line loops (used,
    noise free, for "sinus", "RTFs", "PSDs"), ``final`` the tuned or given loops with
    noise (used for "NRTFs" and "PSDsNoise")."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    paths = {name: directory / f"{name}.png" for name in FIGURES}
    c0 = replace(given[0], noise_var1=0.0, noise_var2=0.0)
    d0 = replace(given[1], noise_var=0.0)
    _fig_sinus(plt, c0, paths["sinus"])
    _fig_rtfs(plt, c0, d0, paths["RTFs"])
    _fig_psds(plt, c0, d0, psd, paths["PSDs"])
    _fig_nrtfs(plt, final[0], final[1], paths["NRTFs"])
    _fig_psds_noise(plt, final[0], final[1], psd, paths["PSDsNoise"])
    return list(paths.values())
