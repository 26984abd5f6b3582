"""``cao-sweep analyze``: the paper's Sec. 2 modal control analysis of the CAO loops.

Prints the inter-sampling and residual variances of the two-stage cascade and of the
double integrator at F2 for the schematic Zernike spectrum (optionally after tuning the
gains), and with ``--plot DIR`` writes the paper's figures "sinus", "RTFs", "PSDs",
"NRTFs" and "PSDsNoise" as PNG files.  Theory: ``docs/CONTROL.md``.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from caosweep.config import ConfigError
from caosweep.control import analysis as an
from caosweep.control import timedomain as td

#: Figure names written by ``--plot`` (the paper's figure labels).
FIGURES = ("sinus", "RTFs", "PSDs", "NRTFs", "PSDsNoise")


def _summary_dict(s: an.AnalysisSummary) -> dict:
    d = s.to_dict()
    d.update(gain1=s.cascade.gain1, gain2=s.cascade.gain2,
             di_gain=s.double_integrator.gain, di_alpha=s.double_integrator.alpha)
    return d


def run_analysis(cascade: an.CascadeParams, di: an.DoubleIntegratorParams, psd,
                 tune: bool) -> dict:
    """The document printed by the command: variances, gains and, with ``tune``, the
    tuned variances at top level and the untuned ones under ``"untuned"``."""
    given = an.analyze(cascade, di, psd)
    if not tune:
        doc = _summary_dict(given)
        doc["tuned"] = False
        return doc
    tc = an.tune_cascade_gains(cascade, psd)
    tdi = an.tune_double_integrator(di, psd)
    doc = _summary_dict(an.analyze(tc.params, tdi.params, psd))
    doc["tuned"] = True
    doc["untuned"] = _summary_dict(given)
    return doc


# ---------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------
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


def _fig_sinus(plt, cascade: an.CascadeParams, path: Path) -> None:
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
        lf, lc = an.sine_response_lines(f0, cascade)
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


def _fig_rtfs(plt, cascade: an.CascadeParams, di: an.DoubleIntegratorParams,
              path: Path) -> None:
    f = np.geomspace(0.1, cascade.f2_hz / 2, 4000)
    r1 = an.integrator_rtf(f, cascade.f1_hz, cascade.gain1, cascade.delay_frames)
    r2 = an.integrator_rtf(f, cascade.f2_hz, cascade.gain2, cascade.delay_frames)
    rd = an.double_integrator_rtf(f, di.rate_hz, di.gain, di.alpha, di.delay_frames)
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
    f_all = an.default_grid(cascade.f1_hz, cascade.f2_hz, psd)
    c = an.cascade_psds(f_all, cascade, psd)
    d = an.double_integrator_psds(f_all, di, psd)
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
    r1 = an.integrator_rtf(f, cascade.f1_hz, cascade.gain1, cascade.delay_frames)
    r2 = an.integrator_rtf(f, cascade.f2_hz, cascade.gain2, cascade.delay_frames)
    n1 = an.integrator_ntf(f, cascade.f1_hz, cascade.gain1, cascade.delay_frames)
    n2 = an.integrator_ntf(f, cascade.f2_hz, cascade.gain2, cascade.delay_frames)
    rd = an.double_integrator_rtf(f, di.rate_hz, di.gain, di.alpha, di.delay_frames)
    nd = an.double_integrator_ntf(f, di.rate_hz, di.gain, di.alpha, di.delay_frames)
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
    f_all = an.default_grid(cascade.f1_hz, cascade.f2_hz, psd)
    c = an.cascade_psds(f_all, cascade, psd)
    d = an.double_integrator_psds(f_all, di, psd)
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


# ---------------------------------------------------------------------------------------
# command
# ---------------------------------------------------------------------------------------
_TEXT_KEYS = (
    ("cutoff_hz", "cut-off frequency fc [Hz]"),
    ("var_input", "Var(phi) over [-F2/2, F2/2]"),
    ("var_intersampling", "Var(inter-sampling), Eq. 4 (T1)"),
    ("var_intersampling_decomposition", "Var(inter-sampling), T2 frames (decomposition)"),
    ("var_residual_stage1", "Var(stage-1 residual, T1 frames)"),
    ("var_stage2_input", "Var(stage-2 input, T2 frames)"),
    ("var_residual_cao", "Var(CAO residual), exact"),
    ("var_residual_cao_decomposition", "Var(CAO residual), paper's Eq. 3"),
    ("var_residual_cao_noise_free", "Var(CAO residual), turbulence part only"),
    ("var_residual_double_integrator", "Var(double-integrator residual)"),
)


def _require_stable(cascade: an.CascadeParams, di: an.DoubleIntegratorParams) -> None:
    """Reject unstable loops: their residual variance is infinite."""
    gmax = an.integrator_max_stable_gain(cascade.delay_frames)
    for name, g in (("gain1", cascade.gain1), ("gain2", cascade.gain2)):
        if not 0 <= g < gmax:
            raise ConfigError(f"{name}: the integrator loop with a {cascade.delay_frames}-frame "
                              f"delay is stable for 0 <= g < {gmax:.4g}, got {g:g}")
    if not an.double_integrator_is_stable(di):
        rho = an.spectral_radius(an.double_integrator_characteristic_polynomial(
            di.gain, di.alpha, di.delay_frames))
        raise ConfigError(f"di-gain: the double integrator with g = {di.gain:g}, alpha = "
                          f"{di.alpha:g} is unstable (largest pole modulus {rho:.4g})")


def register(app: typer.Typer) -> None:
    @app.command("analyze")
    def analyze(
        f1: Annotated[float, typer.Option("--f1", help="Stage-1 frame rate F1 (Hz).")] = 1000.0,
        f2: Annotated[float, typer.Option("--f2", help="Stage-2 frame rate F2 (Hz) "
                                          "(integer multiple of F1).")] = 4000.0,
        gain1: Annotated[float, typer.Option("--gain1",
                                             help="Stage-1 integrator gain.")] = 0.5,
        gain2: Annotated[float, typer.Option("--gain2",
                                             help="Stage-2 integrator gain.")] = 0.5,
        order: Annotated[int, typer.Option("--order", help="Zernike radial order n of "
                                           "the mode.")] = 3,
        variance: Annotated[float, typer.Option("--variance", help="Mode variance over "
                                                "[-F2/2, F2/2] (arb.^2).")] = 3.4,
        noise_var: Annotated[float, typer.Option("--noise-var", help="Measurement-noise "
                                                 "variance per frame, each stage "
                                                 "(arb.^2).")] = 0.0,
        delay: Annotated[int, typer.Option("--delay", help="Frames from the end of a WFS "
                                           "frame to the frame its command is applied "
                                           "from.")] = 2,
        wind_speed: Annotated[float, typer.Option("--wind-speed", help="V (m/s) in "
                                                  "fc = 0.3 (n+1) V / D.")] = 10.0,
        diameter: Annotated[float, typer.Option("--diameter", help="D (m) in fc.")] = 8.0,
        di_gain: Annotated[float | None, typer.Option(
            "--di-gain", help="Double-integrator gain (default: g1 g2 F1/F2, the matched "
            "low-frequency rejection).")] = None,
        di_alpha: Annotated[float, typer.Option("--di-alpha", help="Lead-lag alpha of the "
                                                "double integrator.")] = 4.0,
        tune: Annotated[bool, typer.Option("--tune", help="Tune g1, g2 and the double "
                                           "integrator's g, alpha for minimum residual "
                                           "variance.")] = False,
        plot: Annotated[Path | None, typer.Option(
            "--plot", help="Write the paper's Sec. 2 figures as PNGs into this "
            "directory.")] = None,
        json_out: Annotated[bool, typer.Option("--json", help="Print one JSON "
                                               "object.")] = False,
        controller: Annotated[str | None, typer.Option(
            "--controller", help="Analyse this stage-2 controller instead (integrator, "
            "integrator_notch, predictive): margins, RTF/NTF, variances.")] = None,
        notch_gain: Annotated[float, typer.Option("--notch-gain")] = 0.01,
        notch_radius: Annotated[float, typer.Option("--notch-radius")] = 0.995,
        predictor_order: Annotated[int, typer.Option("--predictor-order")] = 16,
    ):
        """Modal control analysis of the paper's Section 2: CAO (integrators at F1
        and F2) vs double integrator at F2 on a schematic Zernike temporal spectrum.

        Example: cao-sweep analyze --tune --noise-var 4e-4 --json
        """
        if plot is not None and plot.exists() and not plot.is_dir():
            raise typer.BadParameter(f"{plot} exists and is not a directory", param_hint="--plot")
        if plot is not None:
            from caosweep.cli.run import check_writable_dir
            check_writable_dir(plot, "--plot")                # before any work
        cascade = an.CascadeParams(f1_hz=f1, f2_hz=f2, gain1=gain1, gain2=gain2,
                                   delay_frames=delay, noise_var1=noise_var,
                                   noise_var2=noise_var)
        g_di = an.matched_double_integrator_gain(cascade) if di_gain is None else di_gain
        di = an.DoubleIntegratorParams(rate_hz=f2, gain=g_di, alpha=di_alpha,
                                       delay_frames=delay, noise_var=noise_var)
        psd = an.SchematicZernikePSD(radial_order=order, variance=variance, band_hz=f2 / 2,
                                     wind_speed_mps=wind_speed, diameter_m=diameter)
        _require_stable(cascade, di)
        if controller is not None:                   # issue 22: cli/analyze_controller.py
            from caosweep.cli import analyze_controller
            return analyze_controller.run(cascade, psd, controller, notch_gain, notch_radius,
                                          predictor_order, tune, json_out)
        doc = run_analysis(cascade, di, psd, tune)
        if plot is not None:
            final = (replace(cascade, gain1=doc["gain1"], gain2=doc["gain2"]),
                     replace(di, gain=doc["di_gain"], alpha=doc["di_alpha"]))
            doc["figures"] = [str(p) for p in write_figures(plot, (cascade, di), final, psd)]
        if json_out:
            typer.echo(json.dumps(doc, indent=2, sort_keys=True))
            return
        typer.echo(f"CAO: F1 = {f1:g} Hz, F2 = {f2:g} Hz, delay {delay} frames, "
                   f"noise variance {noise_var:g} per frame"
                   + (" (gains tuned)" if tune else ""))
        typer.echo(f"  gains g1 = {doc['gain1']:.4g}, g2 = {doc['gain2']:.4g}; double "
                   f"integrator g = {doc['di_gain']:.4g}, alpha = {doc['di_alpha']:.4g}")
        for key, label in _TEXT_KEYS:
            typer.echo(f"  {label:50s} {doc[key]:.4g}")
        if tune:
            typer.echo("  untuned: CAO {:.4g}, double integrator {:.4g}".format(
                doc["untuned"]["var_residual_cao"],
                doc["untuned"]["var_residual_double_integrator"]))
        for p in doc.get("figures", []):
            typer.echo(f"  wrote {p}")
