"""``cao-sweep analyze``: the paper's Sec. 2 modal control analysis of the CAO loops.

Prints the inter-sampling and residual variances of the two-stage cascade and of the
double integrator at F2 for the schematic Zernike spectrum (optionally after tuning the
gains), and with ``--plot DIR`` writes the paper's figures "sinus", "RTFs", "PSDs",
"NRTFs" and "PSDsNoise" as PNG files (drawn by
:mod:`caosweep.report.figures.control`).  Theory: ``docs/CONTROL.md``.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from caosweep.config import ConfigError
from caosweep.control import loops, multirate, spectra, transfer, tuning


def _summary_dict(s: multirate.AnalysisSummary) -> dict:
    d = s.to_dict()
    d.update(gain1=s.cascade.gain1, gain2=s.cascade.gain2,
             di_gain=s.double_integrator.gain, di_alpha=s.double_integrator.alpha)
    return d


def run_analysis(cascade: loops.CascadeParams, di: loops.DoubleIntegratorParams, psd,
                 tune: bool) -> dict:
    """The document printed by the command: variances, gains and, with ``tune``, the
    tuned variances at top level and the untuned ones under ``"untuned"``."""
    given = multirate.analyze(cascade, di, psd)
    if not tune:
        doc = _summary_dict(given)
        doc["tuned"] = False
        return doc
    tc = tuning.tune_cascade_gains(cascade, psd)
    tdi = tuning.tune_double_integrator(di, psd)
    doc = _summary_dict(multirate.analyze(tc.params, tdi.params, psd))
    doc["tuned"] = True
    doc["untuned"] = _summary_dict(given)
    return doc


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


def _require_stable(cascade: loops.CascadeParams, di: loops.DoubleIntegratorParams) -> None:
    """Reject unstable loops: their residual variance is infinite."""
    gmax = transfer.integrator_max_stable_gain(cascade.delay_frames)
    for name, g in (("gain1", cascade.gain1), ("gain2", cascade.gain2)):
        if not 0 <= g < gmax:
            raise ConfigError(f"{name}: the integrator loop with a {cascade.delay_frames}-frame "
                              f"delay is stable for 0 <= g < {gmax:.4g}, got {g:g}")
    if not loops.double_integrator_is_stable(di):
        rho = transfer.spectral_radius(transfer.double_integrator_characteristic_polynomial(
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
            "integrator_notch, predictive, lqg): margins, RTF/NTF, variances.")] = None,
        notch_gain: Annotated[float, typer.Option("--notch-gain")] = 0.01,
        notch_radius: Annotated[float, typer.Option("--notch-radius")] = 0.995,
        predictor_order: Annotated[int, typer.Option("--predictor-order")] = 16,
        lqg_ar_order: Annotated[int, typer.Option(
            "--lqg-ar-order", help="AR order (1 or 2) of the lqg design.")] = 2,
    ):
        """Modal control analysis of the paper's Section 2: CAO (integrators at F1
        and F2) vs double integrator at F2 on a schematic Zernike temporal spectrum.

        Example: cao-sweep analyze --tune --noise-var 4e-4 --json
        """
        if plot is not None and plot.exists() and not plot.is_dir():
            raise typer.BadParameter(f"{plot} exists and is not a directory", param_hint="--plot")
        if plot is not None:
            from caosweep.cli.files import check_writable_dir
            check_writable_dir(plot, "--plot")                # before any work
        cascade = loops.CascadeParams(f1_hz=f1, f2_hz=f2, gain1=gain1, gain2=gain2,
                                   delay_frames=delay, noise_var1=noise_var,
                                   noise_var2=noise_var)
        g_di = loops.matched_double_integrator_gain(cascade) if di_gain is None else di_gain
        di = loops.DoubleIntegratorParams(rate_hz=f2, gain=g_di, alpha=di_alpha,
                                       delay_frames=delay, noise_var=noise_var)
        psd = spectra.SchematicZernikePSD(radial_order=order, variance=variance, band_hz=f2 / 2,
                                     wind_speed_mps=wind_speed, diameter_m=diameter)
        _require_stable(cascade, di)
        if controller is not None:                   # issue 22: cli/analyze_controller.py
            from caosweep.cli import analyze_controller
            return analyze_controller.run(cascade, psd, controller, notch_gain, notch_radius,
                                          predictor_order, tune, json_out, lqg_ar_order)
        doc = run_analysis(cascade, di, psd, tune)
        if plot is not None:
            final = (replace(cascade, gain1=doc["gain1"], gain2=doc["gain2"]),
                     replace(di, gain=doc["di_gain"], alpha=doc["di_alpha"]))
            from caosweep.report.figures.control import write_figures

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
