"""Single-rate discrete transfer functions of one AO loop (paper, Sec. 2.1-2.2).

A loop at frame rate F is

* a WFS that averages its input over its frame (and adds white noise per frame),
* a controller, the integrator ``x_k = x_{k-1} - g y_k`` on the residual ``phi + u`` (the
  package's sign convention, :mod:`caosweep.control`) or any linear
  :class:`DiscreteController`,
* a pure delay: the measurement integrated during frame k is applied from the start of
  frame k + d on (``delay_frames`` d = 2 is the paper's "standard two-frame delay" and
  the simulator's convention),
* a DM that holds its command between updates (zero-order hold).

In the frame-averaged domain this gives the exact discrete loop
``L(z) = g z^-d / (1 - z^-1)`` (integrator; ``C(z) z^-d`` in general), rejection
``R = 1 / (1 + L)`` and noise propagation ``N = L / (1 + L)`` (Sec. 2.2; Madec 1999,
Adaptive Optics in Astronomy, ch. 6).  Derivations: ``docs/CONTROL.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from caosweep.config import ConfigError


def z_inverse(f_hz, rate_hz: float) -> np.ndarray:
    """``z^-1 = exp(-i 2 pi f / F)`` on the unit circle at frequency ``f_hz`` [Hz]."""
    return np.exp(-2j * np.pi * np.asarray(f_hz, dtype=float) / rate_hz)


def integrator_open_loop(f_hz, rate_hz: float, gain: float, delay_frames: int = 2):
    """Open-loop transfer ``L(z) = g z^-d / (1 - z^-1)`` of an integrator loop.

    Frame-averaged WFS, integrator ``x_k = x_{k-1} - g y_k``, command applied from frame
    k + d and held (Sec. 2.1 of the paper; Madec 1999).  Infinite at f = 0.

    Parameters
    ----------
    f_hz : frequencies [Hz]; rate_hz : loop rate F [Hz]; gain : g; delay_frames : d.

    Returns
    -------
    complex ndarray : L(exp(i 2 pi f / F)).
    """
    zi = z_inverse(f_hz, rate_hz)
    with np.errstate(divide="ignore", invalid="ignore"):
        return gain * zi ** delay_frames / (1.0 - zi)


def integrator_rtf(f_hz, rate_hz: float, gain: float, delay_frames: int = 2):
    """Rejection transfer function of the integrator loop,
    ``R(z) = (1 - z^-1) / (1 - z^-1 + g z^-d)`` (= 1 / (1 + L)).

    The residual frame average is ``R`` times the input frame average.  For d = 2 its
    peak is ``|R|max^2 = 2 / (2 - 6 g + 4 g^1.5)`` at ``cos(2 pi f / F) = 1 - sqrt(g)/2``
    and its low-frequency asymptote is ``|R| ~ 2 pi f / (g F)`` (docs/CONTROL.md).

    Parameters
    ----------
    f_hz : frequencies [Hz]; rate_hz : loop rate F [Hz]; gain : g; delay_frames : d.

    Returns
    -------
    complex ndarray : R(exp(i 2 pi f / F)).
    """
    zi = z_inverse(f_hz, rate_hz)
    if gain == 0:                                  # open loop: R = 1 (also at z = 1)
        return np.ones_like(zi)
    return (1.0 - zi) / (1.0 - zi + gain * zi ** delay_frames)


def integrator_ntf(f_hz, rate_hz: float, gain: float, delay_frames: int = 2):
    """Noise propagation transfer function ``N(z) = g z^-d / (1 - z^-1 + g z^-d)``
    (= L / (1 + L) = 1 - R).

    Measurement noise w enters the residual as ``-N w``.  For d = 2 the noise gain is
    ``int |N|^2 df / F = g (1 + g) / ((1 - g)(2 + g))`` (AR(2) variance; docs/CONTROL.md).

    Parameters
    ----------
    f_hz : frequencies [Hz]; rate_hz : loop rate F [Hz]; gain : g; delay_frames : d.

    Returns
    -------
    complex ndarray : N(exp(i 2 pi f / F)).
    """
    zi = z_inverse(f_hz, rate_hz)
    if gain == 0:                                  # open loop: N = 0 (also at z = 1)
        return np.zeros_like(zi)
    return gain * zi ** delay_frames / (1.0 - zi + gain * zi ** delay_frames)


def integrator_characteristic_polynomial(gain: float, delay_frames: int = 2) -> np.ndarray:
    """Closed-loop characteristic polynomial ``z^d - z^(d-1) + g`` (descending powers).

    Its roots are the closed-loop poles; the loop is stable when all lie inside the unit
    circle (d = 2: poles ``(1 +- sqrt(1 - 4 g)) / 2``, ``|z|^2 = g`` for g > 1/4, so
    stable for 0 < g < 1).
    """
    p = np.zeros(delay_frames + 1)
    p[0], p[1] = 1.0, -1.0
    p[-1] += gain
    return p


def double_integrator_rtf(f_hz, rate_hz: float, gain: float, alpha: float,
                          delay_frames: int = 2):
    """Rejection of the double integrator with lead-lag, ``R = 1 / (1 + L)`` with the open
    loop ``L(z) = g (1 + alpha (1 - z^-1)) z^-d / (1 - z^-1)^2`` (paper, Sec. 2.2):
    ``R(z) = (1 - z^-1)^2 / ((1 - z^-1)^2 + g (1 + alpha (1 - z^-1)) z^-d)``.

    Low-frequency asymptote ``|R| ~ (2 pi f / F)^2 / g`` (40 dB/decade).
    """
    zi = z_inverse(f_hz, rate_hz)
    num = (1.0 - zi) ** 2
    return num / (num + gain * (1.0 + alpha * (1.0 - zi)) * zi ** delay_frames)


def double_integrator_ntf(f_hz, rate_hz: float, gain: float, alpha: float,
                          delay_frames: int = 2):
    """Noise propagation of the double integrator, ``N = L / (1 + L) = 1 - R``."""
    zi = z_inverse(f_hz, rate_hz)
    lead = gain * (1.0 + alpha * (1.0 - zi)) * zi ** delay_frames
    return lead / ((1.0 - zi) ** 2 + lead)


def double_integrator_characteristic_polynomial(gain: float, alpha: float,
                                                delay_frames: int = 2) -> np.ndarray:
    """``z^(d-1) (z - 1)^2 + g ((1 + alpha) z - alpha)`` in descending powers of z.

    With alpha = 0 and d = 2 it is ``z ((z - 1)^2 + g)``: poles ``1 +- i sqrt(g)`` outside
    the unit circle for every g > 0, which is why the lead term is needed.
    """
    p = np.concatenate([[1.0, -2.0, 1.0], np.zeros(delay_frames - 1)])
    p[-2] += gain * (1.0 + alpha)
    p[-1] -= gain * alpha
    return p


def spectral_radius(poly) -> float:
    """Largest modulus of the roots of ``poly`` (descending powers): < 1 means stable."""
    roots = np.roots(np.asarray(poly, dtype=float))
    return float(np.max(np.abs(roots))) if roots.size else 0.0


def integrator_max_stable_gain(delay_frames: int = 2, tol: float = 1e-10) -> float:
    """Largest integrator gain with all closed-loop poles inside the unit circle.

    Bisection on the spectral radius of :func:`integrator_characteristic_polynomial`;
    known values: 2 (d = 1), 1 (d = 2), (sqrt(5) - 1) / 2 (d = 3).
    """
    return stability_limit(
        lambda g: spectral_radius(integrator_characteristic_polynomial(g, delay_frames)),
        0.0, 2.0, atol=tol)


def stability_limit(radius, stable_x: float, unstable_x: float, atol: float,
                    rtol: float = 0.0) -> float:
    """Bisection for the stability boundary of a loop parameter x between ``stable_x`` and
    ``unstable_x`` (either order), ``radius(x)`` the spectral radius of the closed loop
    (< 1 stable); stops when the bracket is within ``max(atol, rtol |hi|)`` and returns
    its stable end."""
    lo, hi = stable_x, unstable_x
    while abs(hi - lo) > max(atol, rtol * abs(hi)):
        mid = 0.5 * (lo + hi)
        if radius(mid) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo


@dataclass(frozen=True)
class DiscreteController:
    """A linear controller given by its discrete transfer function at its stage's rate,
    ``C(z) = B(z^-1) / A(z^-1)``, the frame delay z^-d kept apart: open loop
    ``L = C z^-d``, rejection ``R = A / (A + B z^-d)``, noise ``N = B z^-d / (A + B z^-d)``
    (the package's sign convention: the command is ``-C z^-d`` times the measurement).
    The one type of a linear stage controller: the integrator, the double integrator and
    the stage-2 designs (:mod:`~caosweep.control.notch`, :mod:`~caosweep.control.predictive`)
    are all one; :class:`~caosweep.control.loops.CascadeParams` takes it as ``controller2``
    and :class:`~caosweep.control.linear.LinearModalController` runs it in the loop.

    Attributes
    ----------
    numerator : b_0, b_1, ... (coefficients of z^0, z^-1, ...).
    denominator : a_0, a_1, ... (a_0 != 0).
    name, parameters : what the design is called and the values it was made from (for
        reports and error messages; not part of equality).

    The integrator ``x_k = x_{k-1} - g y_k`` is ``B = g``, ``A = 1 - z^-1``
    (:meth:`integrator`); the double integrator with lead-lag of the paper's Sec. 2.2 is
    ``B = g (1 + alpha - alpha z^-1)``, ``A = (1 - z^-1)^2`` (:meth:`double_integrator`).
    """

    numerator: tuple[float, ...]
    denominator: tuple[float, ...]
    name: str = field(default="linear", compare=False)
    parameters: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        for name in ("numerator", "denominator"):
            try:
                v = tuple(float(x) for x in getattr(self, name))
            except (TypeError, ValueError):
                raise ConfigError(f"{name}: must be a sequence of numbers, got "
                                  f"{getattr(self, name)!r}") from None
            if not v or not np.all(np.isfinite(v)):
                raise ConfigError(f"{name}: must be a non-empty sequence of finite numbers, "
                                  f"got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        if self.denominator[0] == 0:
            raise ConfigError("denominator: the first coefficient a_0 must not be 0")
        object.__setattr__(self, "parameters", dict(self.parameters))

    @classmethod
    def integrator(cls, gain: float) -> DiscreteController:
        """``C = g / (1 - z^-1)``."""
        return cls((gain,), (1.0, -1.0), "integrator", {"gain": gain})

    @classmethod
    def double_integrator(cls, gain: float, alpha: float) -> DiscreteController:
        """``C = g (1 + alpha (1 - z^-1)) / (1 - z^-1)^2`` (paper, Sec. 2.2)."""
        return cls((gain * (1.0 + alpha), -gain * alpha), (1.0, -2.0, 1.0),
                   "double_integrator", {"gain": gain, "alpha": alpha})

    def polynomials(self, f_hz, rate_hz: float, delay_frames: int = 2):
        """``(A, B z^-d)`` on the unit circle at ``f_hz`` [Hz]: ``L = B z^-d / A``."""
        zi = z_inverse(f_hz, rate_hz)
        a = np.polyval(self.denominator[::-1], zi)
        b = zi ** delay_frames * np.polyval(self.numerator[::-1], zi)
        return a, b

    def open_loop(self, f_hz, rate_hz: float, delay_frames: int = 2) -> np.ndarray:
        """``L = C z^-d`` on the unit circle at ``f_hz`` [Hz] (infinite at a pole of C)."""
        a, b = self.polynomials(f_hz, rate_hz, delay_frames)
        with np.errstate(divide="ignore", invalid="ignore"):
            return b / a

    def rtf(self, f_hz, rate_hz: float, delay_frames: int = 2) -> np.ndarray:
        """Rejection ``R = 1 / (1 + L) = A / (A + B z^-d)`` at ``f_hz`` [Hz]."""
        a, b = self.polynomials(f_hz, rate_hz, delay_frames)
        return a / (a + b)

    def ntf(self, f_hz, rate_hz: float, delay_frames: int = 2) -> np.ndarray:
        """Noise propagation ``N = L / (1 + L) = B z^-d / (A + B z^-d)`` at ``f_hz`` [Hz]."""
        a, b = self.polynomials(f_hz, rate_hz, delay_frames)
        return b / (a + b)

    def characteristic_polynomial(self, delay_frames: int = 2,
                                  loop_gain: float = 1.0) -> np.ndarray:
        """``z^N (A(z^-1) + kappa B(z^-1) z^-d)`` in descending powers of z (kappa =
        ``loop_gain``, a factor on the loop gain), N the largest power of z^-1: its roots
        are the closed-loop poles (stable inside the unit circle, :func:`spectral_radius`).
        For the integrator and kappa = 1 it is
        :func:`integrator_characteristic_polynomial`."""
        a, b = np.asarray(self.denominator), np.asarray(self.numerator)
        p = np.zeros(max(a.size, b.size + delay_frames))
        p[:a.size] += a
        p[delay_frames:delay_frames + b.size] += loop_gain * b
        return p
