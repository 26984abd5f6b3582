"""Stability margins of one discrete loop ``L = C z^-d`` (one stage, one mode), ``C`` a
:class:`~caosweep.control.transfer.DiscreteController` ``B / A``.

* Gain margins: the loop gain may be scaled by kappa in ``(kappa_low, kappa_high)``
  with every closed-loop pole (roots of ``A + kappa z^-d B``,
  :meth:`~caosweep.control.transfer.DiscreteController.characteristic_polynomial`) inside
  the unit circle; found by bisection on the
  :func:`~caosweep.control.transfer.spectral_radius` from kappa = 1.
  ``20 log10 kappa_high`` is the classical (upper) gain margin; ``kappa_low`` matters for
  an optical gain < 1 (a pyramid's), which scales the loop gain.  Unlike a Bode reading
  this is valid when L itself has unstable poles (e.g. the predictor's
  ``1 / (1 - z^-d H)``).
* Phase margin: ``min (180 deg + arg L)`` over the unit-gain crossings ``|L| = 1`` on a
  fine frequency grid (Franklin, Powell and Workman, *Digital Control of Dynamic
  Systems*, Sec. 7.4); none (inf) if |L| never crosses 1.
* Modulus margin: ``1 / max |R|``, the distance of the Nyquist curve to -1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from caosweep.control.transfer import DiscreteController, spectral_radius, stability_limit


def _radius(controller: DiscreteController, delay_frames: int, kappa: float) -> float:
    return spectral_radius(controller.characteristic_polynomial(delay_frames, kappa))


def _bisect(controller, d, stable_x, unstable_x, tol=1e-6):
    return stability_limit(lambda kappa: _radius(controller, d, kappa), stable_x, unstable_x,
                           atol=tol, rtol=tol)


@dataclass(frozen=True)
class Margins:
    """Stability of one loop: spectral radius at kappa = 1, gain-scaling range
    (kappa_low, kappa_high) and phase [deg] and modulus margins."""

    spectral_radius: float
    kappa_low: float
    kappa_high: float
    phase_margin_deg: float
    phase_crossover_hz: float
    modulus_margin: float

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    @property
    def gain_margin_db(self) -> float:
        return float(20 * np.log10(self.kappa_high)) if self.kappa_high > 0 else -np.inf


def loop_margins(controller: DiscreteController, delay_frames: int, rate_hz: float,
                 kappa_max: float = 100.0, n_freq: int = 20001) -> Margins:
    """The margins of ``L = C z^-d`` at ``rate_hz`` [Hz] (module docstring)."""
    d = int(delay_frames)
    rho = _radius(controller, d, 1.0)
    if rho >= 1.0:
        lo = hi = float("nan")
    else:
        hi = kappa_max if _radius(controller, d, kappa_max) < 1 else \
            _bisect(controller, d, 1.0, kappa_max)
        lo = 0.0 if _radius(controller, d, 1e-9) < 1 else \
            _bisect(controller, d, 1.0, 1e-9)
    f = np.linspace(1e-6, 0.5, n_freq) * rate_hz
    den, num = controller.polynomials(f, rate_hz, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        lmag = np.abs(num / den)
        r = den / (den + num)
    cross = np.nonzero(np.diff(np.sign(lmag - 1.0)) != 0)[0]
    pm, fc = np.inf, float("nan")
    for i in cross:
        ph = np.degrees(np.angle(num[i] / den[i]))
        m = (180.0 + ph) % 360.0
        m = m - 360.0 if m > 180.0 else m
        if abs(m) < abs(pm):
            pm, fc = m, float(f[i])
    rmax = float(np.nanmax(np.abs(r)))
    return Margins(spectral_radius=rho, kappa_low=float(lo), kappa_high=float(hi),
                   phase_margin_deg=float(pm), phase_crossover_hz=fc,
                   modulus_margin=1.0 / rmax if rmax > 0 else np.inf)
