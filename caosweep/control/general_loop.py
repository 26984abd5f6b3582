"""The paper's Sec. 2 analysis of the cascade with a general linear stage-2 controller.

Stage 1 is the integrator at F1 (:mod:`caosweep.control.multirate`); stage 2 runs any
``C(z) = B(z) / A(z)`` at F2 with the pure delay d (:mod:`caosweep.control.linear`):

    L2 = z^-d B / A,   R2 = A / (A + z^-d B),   N2 = z^-d B / (A + z^-d B).

The stage-2 input (held stage-1 residual + inter-sampling signal + stage-1 noise) does not
depend on the stage-2 controller, so the exact time-averaged residual PSD of the LPTV
cascade (docs/CONTROL.md, Sec. 4) keeps its form with the new R2 and N2:

    S_res2 = |R2|^2 [ sum_m |G_m|^2 S_a(f + m F1) + perio(|N1|^2 s1 T1) ] + |N2|^2 s2 T2.

Designs (:func:`design`): "integrator" (B = g, A = 1 - z^-1), "integrator_notch"
(:mod:`caosweep.control.notch`) and "predictive", whose predictor H is the Wiener
predictor (:mod:`caosweep.control.predictive`) of the stage-2 POL sequence computed from
the autocovariance of the model spectrum ``S_psi + s2`` (the same normal equations the loop
solves on its measured POL data), giving ``C = H / (1 - z^-d H)``, ``R2 = 1 - z^-d H``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.polynomial import polynomial as P

from caosweep.config import STAGE2_CONTROLLERS, ConfigError
from caosweep.control.loops import CascadeParams
from caosweep.control.margins import Margins, loop_margins
from caosweep.control.multirate import multirate_alias_responses, zoh_upsampling_envelope
from caosweep.control.notch import notch_integrator_coefficients
from caosweep.control.predictive import wiener_predictor
from caosweep.control.spectra import default_grid, frame_averaged_psd, integrate_psd
from caosweep.control.transfer import integrator_ntf, z_inverse

#: The stage-2 controllers (config ``stage2.controller``, ``cao-sweep analyze --controller``).
CONTROLLERS = STAGE2_CONTROLLERS


@dataclass(frozen=True)
class LinearDesign:
    """One stage-2 controller as a transfer function: ``C = b / a`` in powers of z^-1
    (``a[0] = 1``) at ``rate_hz`` with ``delay_frames``; ``name`` and its parameters."""

    name: str
    b: np.ndarray
    a: np.ndarray
    delay_frames: int
    rate_hz: float
    params: dict = field(default_factory=dict)

    def responses(self, f_hz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(L, R, N) at the frequencies ``f_hz`` [Hz]."""
        zi = z_inverse(f_hz, self.rate_hz)
        num = zi ** self.delay_frames * P.polyval(zi, self.b)
        den = P.polyval(zi, self.a)
        with np.errstate(divide="ignore", invalid="ignore"):
            return num / den, den / (den + num), num / (den + num)

    def margins(self) -> Margins:
        return loop_margins(self.b, self.a, self.delay_frames, self.rate_hz)


def stage2_input_psd(f_hz, params: CascadeParams, psd) -> tuple[np.ndarray, np.ndarray]:
    """(turbulence part, stage-1 noise part) of the exact time-averaged PSD of the stage-2
    input [arb^2/Hz] on ``f_hz`` (docs/CONTROL.md, Sec. 4)."""
    f = np.asarray(f_hz, dtype=float)
    p = params
    s_a = np.stack([frame_averaged_psd(f + m * p.f1_hz, psd, p.t2_s)
                    for m in range(p.ratio)])
    g_m = multirate_alias_responses(f, p)
    s_psi = np.sum(np.abs(g_m) ** 2 * s_a, axis=0)
    n1 = integrator_ntf(f, p.f1_hz, p.gain1, p.delay_frames)
    s_n1 = np.abs(n1) ** 2 * p.noise_var1 * p.t1_s \
        * zoh_upsampling_envelope(f, p.f1_hz, p.f2_hz)
    return s_psi, s_n1


def psd_autocovariance(f_hz, psd_values, rate_hz: float, max_lag: int) -> np.ndarray:
    """``r_j = int S(f) cos(2 pi f j / F) df`` over the grid (trapezoid), j = 0..max_lag:
    the autocovariance of the F-sampled sequence with two-sided PSD S [arb^2]."""
    f = np.asarray(f_hz, dtype=float)
    return np.array([integrate_psd(f, psd_values * np.cos(2 * np.pi * f * j / rate_hz))
                     for j in range(max_lag + 1)])


def predictor_design(h: np.ndarray, delay_frames: int, rate_hz: float,
                     params: dict | None = None) -> LinearDesign:
    """``C = H / (1 - z^-d H)`` for the predictor taps h (R2 = 1 - z^-d H)."""
    h = np.asarray(h, dtype=float)
    a = np.zeros(delay_frames + h.size)
    a[0] = 1.0
    a[delay_frames:] -= h
    return LinearDesign("predictive", h, a, delay_frames, rate_hz, dict(params or {}))


def design(name: str, params: CascadeParams, psd=None, notch_gain: float = 0.05,
           notch_radius: float = 0.99, order: int = 6, f_hz=None) -> LinearDesign:
    """The stage-2 controller ``name`` (one of :data:`CONTROLLERS`) for the loops ``params``
    (g2 = ``params.gain2``); "predictive" needs the input ``psd`` (its predictor is the
    Wiener predictor of the model POL spectrum, module docstring)."""
    p = params
    d, f2 = p.delay_frames, p.f2_hz
    if name == "integrator":
        return LinearDesign(name, np.array([p.gain2]), np.array([1.0, -1.0]), d, f2,
                            {"gain": p.gain2})
    if name == "integrator_notch":
        b, a = notch_integrator_coefficients(p.gain2, notch_gain, notch_radius, p.f1_hz,
                                             f2, d)
        return LinearDesign(name, b, a, d, f2, {"gain": p.gain2, "notch_gain": notch_gain,
                                                "notch_radius": notch_radius})
    if name == "predictive":
        if psd is None:
            raise ValueError("predictive: the design needs the input PSD")
        f = default_grid(p.f1_hz, f2, psd, 1500) if f_hz is None else f_hz
        s_psi, s_n1 = stage2_input_psd(f, p, psd)
        r = psd_autocovariance(f, s_psi + s_n1, f2, order + d)
        r[0] += p.noise_var2                         # white stage-2 noise, per frame
        h, _ = wiener_predictor(r[None, :], order, d)
        return predictor_design(h[0], d, f2, {"order": order})
    raise ConfigError(f"--controller: must be one of {', '.join(CONTROLLERS)}, got {name!r}")


def residual_psd(f_hz, params: CascadeParams, psd, stage2: LinearDesign) -> dict:
    """Stage-2 input and residual PSDs [arb^2/Hz] with the stage-2 controller ``stage2``:
    ``{"stage2_input", "residual", "residual_noise_free", "stage2_noise"}``."""
    s_psi, s_n1 = stage2_input_psd(f_hz, params, psd)
    _, r2, n2 = stage2.responses(f_hz)
    r2sq = np.abs(r2) ** 2
    s_n2 = np.abs(n2) ** 2 * params.noise_var2 * params.t2_s
    return {"stage2_input": s_psi + s_n1, "residual_noise_free": r2sq * s_psi,
            "stage2_noise": s_n2, "residual": r2sq * (s_psi + s_n1) + s_n2}


def require_stable(stage2: LinearDesign) -> Margins:
    """The margins of ``stage2``; ConfigError (one line) if its loop is unstable."""
    m = stage2.margins()
    if not m.stable:
        raise ConfigError(f"--controller {stage2.name}: the stage-2 loop is unstable "
                          f"(largest closed-loop pole modulus {m.spectral_radius:.4g} >= 1; "
                          f"parameters {stage2.params})")
    return m


def analyze_controller(params: CascadeParams, psd, stage2: LinearDesign,
                       f_hz=None) -> dict:
    """Residual variances [arb^2] and margins of the cascade with ``stage2`` (refused if
    unstable), beside the integrator with the same g2, as a plain dict."""
    m = require_stable(stage2)
    f = default_grid(params.f1_hz, params.f2_hz, psd) if f_hz is None else f_hz
    out = {"controller": stage2.name, "parameters": dict(stage2.params),
           "b": stage2.b.tolist(), "a": stage2.a.tolist(),
           "spectral_radius": m.spectral_radius, "gain_margin_db": m.gain_margin_db,
           "kappa_low": m.kappa_low, "kappa_high": m.kappa_high,
           "phase_margin_deg": m.phase_margin_deg,
           "phase_crossover_hz": m.phase_crossover_hz, "modulus_margin": m.modulus_margin}
    for label, des in (("", stage2), ("integrator_", design("integrator", params))):
        s = residual_psd(f, params, psd, des)
        for k in ("residual", "residual_noise_free", "stage2_noise"):
            out[f"var_{label}{k}"] = integrate_psd(f, s[k])
    out["var_stage2_input"] = integrate_psd(f, s["stage2_input"])
    lines = np.array([0.0, *np.arange(1, params.ratio // 2 + 1) * params.f1_hz])
    out["line_frequencies_hz"] = lines.tolist()
    out["abs_rtf_at_lines"] = np.abs(stage2.responses(lines + 1e-9)[1]).tolist()
    return out
