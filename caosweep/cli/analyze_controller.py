"""``cao-sweep analyze --controller NAME``: the Sec. 2 analysis of the cascade with a general
stage-2 controller (rejection, noise transfer, residual variances, stability margins);
an unstable design is refused with one line.  Theory: docs/CONTROLLERS.md."""

from __future__ import annotations

import json
from dataclasses import replace

import typer

from caosweep.control import designs
from caosweep.control.loops import CascadeParams
from caosweep.control.tuning import tune_cascade_gains


def controller_report(cascade: CascadeParams, psd, name: str, notch_gain: float,
                      notch_radius: float, predictor_order: int, tune: bool,
                      ar_order: int = 2) -> dict:
    """The document of the command (``designs.analyze_controller`` of the cascade with the
    design ``name`` as its ``controller2``), after tuning g1, g2 for the integrator
    cascade when ``tune``."""
    if tune:
        cascade = tune_cascade_gains(cascade, psd).params
    c2 = designs.design(name, cascade, psd, notch_gain=notch_gain,
                        notch_radius=notch_radius, order=predictor_order,
                        ar_order=ar_order)
    doc = designs.analyze_controller(replace(cascade, controller2=c2), psd)
    doc.update(gain1=cascade.gain1, gain2=cascade.gain2, tuned=tune,
               noise_var=cascade.noise_var2)
    return doc


def echo_controller_report(doc: dict, json_out: bool) -> None:
    """Print ``doc`` as JSON or as the text summary."""
    if json_out:
        typer.echo(json.dumps(doc, indent=2, sort_keys=True))
        return
    typer.echo(f"stage-2 controller {doc['controller']} {doc['parameters']}; g1 = "
               f"{doc['gain1']:.4g}, g2 = {doc['gain2']:.4g}"
               + (" (tuned for the integrator)" if doc["tuned"] else "")
               + f", noise variance {doc['noise_var']:g} per frame")
    kh, kl = doc["kappa_high"], doc["kappa_low"]
    typer.echo(f"  gain margin {doc['gain_margin_db']:.2f} dB (stable for loop-gain "
               f"factors {kl:.3g} < kappa < {kh:.3g}); phase margin "
               f"{doc['phase_margin_deg']:.1f} deg at {doc['phase_crossover_hz']:.1f} Hz; "
               f"modulus margin {doc['modulus_margin']:.3f}")
    lines = ", ".join(f"{f:g} Hz: {r:.3g}" for f, r in
                      zip(doc["line_frequencies_hz"], doc["abs_rtf_at_lines"]))
    typer.echo(f"  |R2| at the lines m F1: {lines}")
    for key, label in (("var_stage2_input", "Var(stage-2 input)"),
                       ("var_residual", "Var(residual), this controller"),
                       ("var_residual_noise_free", "  turbulence part"),
                       ("var_stage2_noise", "  stage-2 noise part"),
                       ("var_integrator_residual", "Var(residual), integrator same g2")):
        typer.echo(f"  {label:50s} {doc[key]:.4g}")


def run(cascade: CascadeParams, psd, name: str, notch_gain: float, notch_radius: float,
        predictor_order: int, tune: bool, json_out: bool, ar_order: int = 2) -> None:
    """The command body (errors are ConfigError, printed in one line by the CLI)."""
    doc = controller_report(cascade, psd, name, notch_gain, notch_radius,
                            predictor_order, tune, ar_order)
    echo_controller_report(doc, json_out)
