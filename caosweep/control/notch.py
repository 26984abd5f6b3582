"""Integrator with resonant terms at the multiples of F1: notches in the stage-2 rejection
at the inter-sampling lines (paper, Sec. 2.2 and Sec. 4: "a notch filter in the 2nd stage
loop").

The stage-2 input of the cascade holds, besides the held stage-1 residual, the
inter-sampling signal ``phi - phibar_k`` (paper, Eq. 1): turbulence content moved to every
multiple of F1 by the T1-periodic sampling (docs/CONTROL.md, Sec. 4).  With F2 = n F1 these
lines fall at ``omega_m = 2 pi m F1 / F2`` (m = 1 .. n/2), where the integrator does not
reject and even amplifies (|R2| = 1.26 at F1 for g2 = 0.5, d = 2, F2 = 4 F1).  By the
internal-model principle (Francis and Wonham 1976) a controller with a (near-)infinite
gain at omega_m makes R2(omega_m) (near) zero.  Each resonant term is

    C_m(z) = k (cos phi_m - rho cos(omega_m - phi_m) z^-1)
             / (1 - 2 rho cos(omega_m) z^-1 + rho^2 z^-2),       phi_m = d omega_m,

the real part of ``k exp(i phi_m) / (1 - rho exp(i omega_m) z^-1)``: near omega_m it is
about ``k exp(i phi_m) / (2 (1 - rho))``, and the phase ``phi_m = d omega_m`` cancels the
pure delay ``z^-d`` there, so the loop ``L = z^-d C`` is real and positive at the line
(negative feedback).  At the Nyquist frequency (omega = pi) the term reduces to
``(k / 2) cos(d pi) / (1 + rho z^-1)`` (same peak gain).  rho < 1 sets the width of each
notch (about ``(1 - rho) F2 / pi`` Hz); k its depth and the cost in stability margins,
which :func:`caosweep.control.margins.loop_margins` computes.  The controller is

    C(z) = g / (1 - z^-1) + sum_m C_m(z).
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial import polynomial as P

from caosweep.control.linear import LinearModalController
from caosweep.control.transfer import DiscreteController


def line_frequencies_hz(f1_hz: float, f2_hz: float) -> np.ndarray:
    """The inter-sampling lines m F1 in (0, F2/2] [Hz]."""
    n = round(f2_hz / f1_hz)
    return np.array([m * f1_hz for m in range(1, n // 2 + 1)])


def resonant_term(omega_rad: float, gain: float, radius: float,
                  delay_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) in powers of z^-1 of one delay-compensated resonant term (module docstring).

    Parameters
    ----------
    omega_rad : line frequency 2 pi f / F2 in (0, pi]; gain : k; radius : rho in [0, 1);
    delay_frames : d.
    """
    phi = delay_frames * omega_rad
    if np.isclose(omega_rad, np.pi):
        return np.array([0.5 * gain * np.cos(phi)]), np.array([1.0, radius])
    b = gain * np.array([np.cos(phi), -radius * np.cos(omega_rad - phi)])
    a = np.array([1.0, -2.0 * radius * np.cos(omega_rad), radius ** 2])
    return b, a


def _add(b1, a1, b2, a2):
    """b1/a1 + b2/a2 as one fraction."""
    return P.polyadd(P.polymul(b1, a2), P.polymul(b2, a1)), P.polymul(a1, a2)


def notch_integrator(gain: float, notch_gain: float, notch_radius: float, f1_hz: float,
                     f2_hz: float, delay_frames: int = 2) -> DiscreteController:
    """``C = g / (1 - z^-1) + sum_m C_m`` with one resonant term at every line m F1 in
    (0, F2/2] (``a_0 = 1``), named "integrator_notch".  ``notch_gain = 0`` gives the plain
    integrator's coefficients."""
    b, a = np.array([float(gain)]), np.array([1.0, -1.0])
    if notch_gain != 0:
        for f in line_frequencies_hz(f1_hz, f2_hz):
            b, a = _add(b, a, *resonant_term(2 * np.pi * f / f2_hz, notch_gain,
                                             notch_radius, delay_frames))
    return DiscreteController(b, a, "integrator_notch",
                              {"gain": gain, "notch_gain": notch_gain,
                               "notch_radius": notch_radius})


def make_notch_integrator(n_modes: int, gain: float, notch_gain: float, notch_radius: float,
                          f1_hz: float, f2_hz: float,
                          delay_frames: int = 2) -> LinearModalController:
    """The stage-2 controller ``integrator_notch`` (same design for every mode)."""
    return LinearModalController.from_transfer(
        n_modes, notch_integrator(gain, notch_gain, notch_radius, f1_hz, f2_hz, delay_frames),
        delay_frames)
