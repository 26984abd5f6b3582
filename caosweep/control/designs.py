"""The stage-2 controllers of ``stage2.controller`` as transfer functions, and their
Sec. 2 analysis in the cascade (``cao-sweep analyze --controller NAME``).

:func:`design` turns a name into one :class:`~caosweep.control.transfer.DiscreteController`
``C = B / A`` at F2: "integrator" (``B = g``, ``A = 1 - z^-1``), "integrator_notch"
(:func:`~caosweep.control.notch.notch_integrator`) and "predictive", the Wiener predictor
H of the model stage-2 POL spectrum (:func:`~caosweep.control.predictive.model_predictor`),
``C = H / (1 - z^-d H)``, and "lqg", the steady-state Kalman predictor H_K of an AR model of
the model stage-2 input (:func:`~caosweep.control.lqg.model_lqg`), ``C = H_K / (1 - z^-d
H_K)``.  The analysis is the one multi-rate code path: the design goes
into :class:`~caosweep.control.loops.CascadeParams` as ``controller2`` and
:func:`~caosweep.control.multirate.cascade_psds` gives the exact LPTV residual with the new
``R2 = A / (A + z^-d B)`` and ``N2 = z^-d B / (A + z^-d B)`` (the stage-2 input does not
depend on the stage-2 controller, docs/CONTROL.md Sec. 4); the margins are
:func:`~caosweep.control.margins.loop_margins`.  Theory: docs/CONTROLLERS.md.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from caosweep.config import STAGE2_CONTROLLERS, ConfigError
from caosweep.control.loops import CascadeParams
from caosweep.control.lqg import model_lqg
from caosweep.control.margins import Margins, loop_margins
from caosweep.control.multirate import cascade_psds
from caosweep.control.notch import notch_integrator
from caosweep.control.predictive import model_predictor
from caosweep.control.spectra import default_grid
from caosweep.control.transfer import DiscreteController

#: The stage-2 controllers (config ``stage2.controller``, ``cao-sweep analyze --controller``).
CONTROLLERS = STAGE2_CONTROLLERS


def design(name: str, params: CascadeParams, psd=None, notch_gain: float = 0.05,
           notch_radius: float = 0.99, order: int = 6, f_hz=None,
           ar_order: int = 2) -> DiscreteController:
    """The stage-2 controller ``name`` (one of :data:`CONTROLLERS`) for the loops ``params``
    (g2 = ``params.gain2``); "predictive" and "lqg" need the input ``psd`` (the Wiener
    predictor of the model POL spectrum, on ``f_hz`` if given; the Kalman predictor of its
    AR(``ar_order``) model)."""
    p = params
    if name == "integrator":
        return DiscreteController.integrator(p.gain2)
    if name == "integrator_notch":
        return notch_integrator(p.gain2, notch_gain, notch_radius, p.f1_hz, p.f2_hz,
                                p.delay_frames)
    if name == "predictive":
        if psd is None:
            raise ValueError("predictive: the design needs the input PSD")
        return model_predictor(p, psd, order, f_hz)
    if name == "lqg":
        if psd is None:
            raise ValueError("lqg: the design needs the input PSD")
        return model_lqg(p, psd, ar_order, f_hz)
    raise ConfigError(f"--controller: must be one of {', '.join(CONTROLLERS)}, got {name!r}")


def stage2_controller(params: CascadeParams) -> DiscreteController:
    """``params.controller2``, or the integrator of gain ``params.gain2`` if it is None."""
    if params.controller2 is None:
        return DiscreteController.integrator(params.gain2)
    return params.controller2


def require_stable(params: CascadeParams) -> Margins:
    """The margins of the stage-2 loop of ``params`` (:func:`stage2_controller`);
    ConfigError (one line) if that loop is unstable."""
    c = stage2_controller(params)
    m = loop_margins(c, params.delay_frames, params.f2_hz)
    if not m.stable:
        raise ConfigError(f"--controller {c.name}: the stage-2 loop is unstable "
                          f"(largest closed-loop pole modulus {m.spectral_radius:.4g} >= 1; "
                          f"parameters {c.parameters})")
    return m


def analyze_controller(params: CascadeParams, psd, f_hz=None) -> dict:
    """Residual variances [arb^2] and margins of the cascade ``params`` with its stage-2
    controller ``params.controller2`` (refused if unstable), beside the integrator of gain
    ``params.gain2`` (``var_integrator_*``), as a plain dict."""
    if params.controller2 is None:
        raise ValueError("params: controller2 must be a DiscreteController")
    c = params.controller2
    m = require_stable(params)
    f = default_grid(params.f1_hz, params.f2_hz, psd) if f_hz is None else f_hz
    out = {"controller": c.name, "parameters": dict(c.parameters),
           "b": list(c.numerator), "a": list(c.denominator),
           "spectral_radius": m.spectral_radius, "gain_margin_db": m.gain_margin_db,
           "kappa_low": m.kappa_low, "kappa_high": m.kappa_high,
           "phase_margin_deg": m.phase_margin_deg,
           "phase_crossover_hz": m.phase_crossover_hz, "modulus_margin": m.modulus_margin}
    for label, p in (("", params), ("integrator_", replace(params, controller2=None))):
        s = cascade_psds(f, p, psd)
        for k in ("residual", "residual_noise_free", "stage2_noise"):
            out[f"var_{label}{k}"] = s.variance(k)
    out["var_stage2_input"] = s.variance("stage2_input")
    lines = np.array([0.0, *np.arange(1, params.ratio // 2 + 1) * params.f1_hz])
    out["line_frequencies_hz"] = lines.tolist()
    out["abs_rtf_at_lines"] = np.abs(params.rejection(2, lines + 1e-9)).tolist()
    return out
