"""Temporal behaviour of the cascade at one spatial frequency (analytic tier).

A frozen-flow layer of velocity v contributes to the spatial frequency k a complex
exponential in time at ``f0 = k . v`` [Hz].  The multi-rate cascade turns that one line
into the lines ``f0 - m F1`` (m = 0..n-1, folded into [-F2/2, F2/2]) of the stage-2
residual, with the alias responses of the paper's Sec. 2 analysis
(:func:`caosweep.control.multirate.multirate_alias_responses`, same conventions: stage 1
sees the mean over its frame T1 of the T2 samples, delays d1 and d2 frames, zero-order
hold of the stage-1 command at F2).  The residual *power* of a unit line is the sum of the
squared moduli of its output lines, because distinct output frequencies are orthogonal
over a long run:

    H_cao(f0) = s(f0) sum_m |R2(f0 - m F1)|^2 |G_m(f0 - m F1)|^2
    G_m(fo)   = delta_m0 - T1(fo) D(fo) exp(i 2 pi (fo + m F1)(n - 1) T2) D(fo + m F1)

with ``T1 = 1 - R1`` stage 1's complementary sensitivity, ``D`` the hold response
(:func:`caosweep.control.multirate.hold_response`) and ``s(f0) = sinc^2(pi f0 T2)`` when the
input is averaged over T2 (the Sec. 2 convention, ``t2_average=True``) or 1 when it is
sampled at F2 (the physical path: the screens are evaluated at each step).  Stage 1 alone
(observed at F2, as the physical path does): the same with ``R2 = 1``.

A stage-1 measurement error (noise, aliasing) that is a line at ``fa`` in the T1 sequence
of measurements enters the stage-1 command as ``-N1(fa)`` times it, is held at F2 (lines
``fa - m F1`` of amplitude ``D(fa - m F1)``) and rejected by stage 2:

    Q1(fa) = |N1(fa)|^2 sum_m |D(fa - m F1)|^2 |R2(fa - m F1)|^2

(``sum_m |D(fa - m F1)|^2 = 1``: stage 1 alone gives ``|N1|^2``).  A stage-2 measurement
error line at fa leaves ``|N2(fa)|^2``.  For white noise the integrals of these over the
band are the noise gains.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from caosweep.control.multirate import hold_response
from caosweep.control.spectra import wrap_frequency
from caosweep.control.transfer import z_inverse


@dataclass(frozen=True)
class Loops:
    """The two integrator loops: rates [Hz], gains (effective: times the optical gain for
    the pyramid), delays [frames]; ``stages`` 1 = stage 1 alone, 2 = CAO."""

    f1_hz: float
    f2_hz: float
    gain1: float
    gain2: float
    delay1: int
    delay2: int
    stages: int = 2

    @property
    def ratio(self) -> int:
        return round(self.f2_hz / self.f1_hz)

    def stable(self) -> bool:
        """Both integrator loops stable (closed-loop poles inside the unit circle)."""
        from caosweep.control.transfer import integrator_characteristic_polynomial, spectral_radius
        gains = [(self.gain1, self.delay1)] + ([(self.gain2, self.delay2)]
                                               if self.stages == 2 else [])
        return all(g == 0 or spectral_radius(integrator_characteristic_polynomial(g, d)) < 1
                   for g, d in gains)


#: Gain-independent responses kept between calls (:func:`_kept`): the z^-1 and hold
#: responses at the tables' frequencies, the same for every gain of a configuration.
#: Arrays of more points than this are not kept.
KEPT_SIZE = 64
KEPT_MAX_POINTS = 20_000
_KEPT: dict = {}


def _kept(kind: str, f: np.ndarray, build, *params):
    """``build()`` once per (``kind``, ``params``, the exact values of ``f``); the result
    is shared: callers do not modify it.  Looked up by ``f``'s shape and three of its
    values, then ``f``'s bytes compared in full with the kept ones (exact, as a key of its
    bytes, without hashing them)."""
    if f.size > KEPT_MAX_POINTS:
        return build()
    flat = f.reshape(-1)
    n = flat.size
    key = (kind, params, f.shape, f.dtype.str) + ((float(flat[0]), float(flat[n // 2]),
                                                   float(flat[-1])) if n else ())
    raw = f.tobytes()
    for kept_raw, val in _KEPT.get(key, ()):
        if kept_raw == raw:
            return val
    if len(_KEPT) >= KEPT_SIZE or len(_KEPT.get(key, ())) >= 8:
        _KEPT.clear()
    val = build()
    _KEPT.setdefault(key, []).append((raw, val))
    return val


def _zi(f, rate_hz: float) -> np.ndarray:
    """:func:`caosweep.control.transfer.z_inverse`, kept."""
    return _kept("zi", f, lambda: z_inverse(f, rate_hz), rate_hz)


def _zid(f, rate_hz: float, d: int) -> np.ndarray:
    """``z^-d``, kept."""
    return _kept("zid", f, lambda: _zi(f, rate_hz) ** d, rate_hz, d)


def _hold(f, f1_hz: float, f2_hz: float) -> np.ndarray:
    """:func:`caosweep.control.multirate.hold_response`, kept."""
    return _kept("hold", f, lambda: hold_response(f, f1_hz, f2_hz), f1_hz, f2_hz)


def _ntf(f, rate_hz: float, gain: float, d: int) -> np.ndarray:
    """:func:`caosweep.control.transfer.integrator_ntf` with the kept ``z^-1`` (the same
    arithmetic, so the same numbers)."""
    zi = _zi(f, rate_hz)
    if gain == 0:
        return np.zeros_like(zi)
    zid = _zid(f, rate_hz, d)
    return gain * zid / (1.0 - zi + gain * zid)


def _rtf(f, rate_hz: float, gain: float, d: int) -> np.ndarray:
    """:func:`caosweep.control.transfer.integrator_rtf` with the kept ``z^-1``."""
    zi = _zi(f, rate_hz)
    if gain == 0:
        return np.ones_like(zi)
    return (1.0 - zi) / (1.0 - zi + gain * _zid(f, rate_hz, d))


def _t2_factor(f0, loops: Loops, t2_average: bool):
    return np.sinc(f0 / loops.f2_hz) ** 2 if t2_average else np.ones_like(f0)


def turbulence_line_power(f0_hz, loops: Loops, t2_average: bool = False,
                          with_stage2: bool = True) -> np.ndarray:
    """Residual power of a unit complex exponential at ``f0_hz`` entering the cascade
    (module docstring: ``H_cao``; ``with_stage2=False``: the stage-1 residual at F2)."""
    f0 = np.asarray(f0_hz, dtype=float)
    n, f1, f2 = loops.ratio, loops.f1_hz, loops.f2_hz
    t1 = _ntf(f0, f1, loops.gain1, loops.delay1)
    d0 = _hold(f0, f1, f2)
    phase = _kept("phase", f0, lambda: np.exp(2j * np.pi * f0 * (n - 1) / f2), n, f2)
    out = np.zeros(f0.shape)
    for m in range(n):
        fo = f0 - m * f1
        g = (1.0 if m == 0 else 0.0) - t1 * _hold(fo, f1, f2) * phase * d0
        p = np.abs(g) ** 2
        if with_stage2:
            p = p * np.abs(_rtf(fo, f2, loops.gain2, loops.delay2)) ** 2
        out += p
    return out * _t2_factor(f0, loops, t2_average)


def stage1_error_power(fa_hz, loops: Loops, with_stage2: bool = True) -> np.ndarray:
    """``Q1(fa)``: residual power left by a unit line at ``fa`` in the stage-1 measurement
    sequence (module docstring); ``with_stage2=False``: ``|N1(fa)|^2``."""
    fa = np.asarray(fa_hz, dtype=float)
    n1 = np.abs(_ntf(fa, loops.f1_hz, loops.gain1, loops.delay1)) ** 2
    if not with_stage2:
        return n1
    acc = np.zeros(fa.shape)
    for m in range(loops.ratio):
        fo = fa - m * loops.f1_hz
        acc += np.abs(_hold(fo, loops.f1_hz, loops.f2_hz)) ** 2 \
            * np.abs(_rtf(fo, loops.f2_hz, loops.gain2, loops.delay2)) ** 2
    return n1 * acc


def stage2_error_power(fa_hz, loops: Loops) -> np.ndarray:
    """``|N2(fa)|^2``: residual power of a unit line in the stage-2 measurements."""
    return np.abs(_ntf(np.asarray(fa_hz, dtype=float), loops.f2_hz, loops.gain2,
                       loops.delay2)) ** 2


def stage1_measurement_line(fa_hz, loops: Loops, t2_average: bool = False) -> np.ndarray:
    """Power of the T1 measurement of a unit line at ``fa`` (the SH sees the mean of the n
    T2 samples of a frame): ``|D(fa)|^2`` (times ``sinc^2(pi fa T2)`` if averaged over
    T2)."""
    fa = np.asarray(fa_hz, dtype=float)
    return np.abs(_hold(fa, loops.f1_hz, loops.f2_hz)) ** 2 \
        * _t2_factor(fa, loops, t2_average)


def noise_gains(loops: Loops, points: int = 4001) -> tuple[float, float, float]:
    """White-noise gains [residual variance per unit measurement variance per frame]:
    (stage 1 alone ``int |N1|^2 df / F1``, stage 1 through the cascade
    ``int Q1 df / F1`` over [-F1/2, F1/2], stage 2 ``int |N2|^2 df / F2``).  For d = 2
    the first and last are ``g (1 + g) / ((1 - g)(2 + g))`` (analysis.integrator_ntf)."""
    f1 = np.linspace(-0.5, 0.5, points) * loops.f1_hz
    a = float(np.trapezoid(stage1_error_power(f1, loops, False), f1)) / loops.f1_hz
    c = float(np.trapezoid(stage1_error_power(f1, loops, True), f1)) / loops.f1_hz
    f2 = np.linspace(-0.5, 0.5, points) * loops.f2_hz
    b = float(np.trapezoid(stage2_error_power(f2, loops), f2)) / loops.f2_hz
    return a, c, b


@dataclass(frozen=True)
class Tables:
    """The temporal powers tabulated on a uniform grid of ``f`` [Hz] for fast
    interpolation (they are smooth on the scale of the grid step; tested against the
    direct evaluation)."""

    f_hz: np.ndarray
    h_stage1: np.ndarray      # turbulence -> stage-1 residual
    h_cao: np.ndarray         # turbulence -> CAO residual
    m1: np.ndarray            # stage-1 measurement of a line (|D|^2 [s])
    q1_alone: np.ndarray      # |N1|^2
    q1_cao: np.ndarray        # Q1
    q2: np.ndarray            # |N2|^2

    def __call__(self, name: str, f_hz) -> np.ndarray:
        """Linear interpolation of the table ``name`` at ``f_hz`` (uniform grid; clipped
        to its ends)."""
        return self.at(name, self.index(f_hz))

    def index(self, f_hz) -> tuple[np.ndarray, ...]:
        """Where ``f_hz`` falls on the grid: (i, i + 1, 1 - t, t) of :meth:`at`; the same
        for every table of this grid (kept by callers that interpolate many tables at the
        same frequencies)."""
        f0, step = self.f_hz[0], self.f_hz[1] - self.f_hz[0]
        x = np.clip((np.asarray(f_hz, dtype=float) - f0) / step, 0.0,
                    self.f_hz.size - 1.000001)
        i = x.astype(np.intp)
        t = x - i
        return i, i + 1, 1.0 - t, t

    def at(self, name: str, index: tuple[np.ndarray, ...]) -> np.ndarray:
        """The table ``name`` linearly interpolated at an :meth:`index` of its grid."""
        y = getattr(self, name)
        i, j, u, t = index
        out = np.take(y, i)
        out *= u
        out += np.take(y, j) * t
        return out


def make_tables(loops: Loops, f_max_hz: float, points: int = 8001,
                t2_average: bool = False, stage1: Tables | None = None) -> Tables:
    """:class:`Tables` on ``[-f_max, f_max]``; with ``stage1`` (tables of the same grid
    and the same stage-1 loop) its stage-1 tables (``h_stage1``, ``m1``, ``q1_alone``:
    they do not depend on stage 2) are taken and only the others computed."""
    f = np.linspace(-f_max_hz, f_max_hz, points)
    two = loops.stages == 2
    cao = dict(h_cao=turbulence_line_power(f, loops, t2_average) if two else
               np.full_like(f, np.nan),
               q1_cao=stage1_error_power(f, loops, True) if two else np.full_like(f, np.nan),
               q2=stage2_error_power(f, loops) if two else np.full_like(f, np.nan))
    if stage1 is not None:
        return replace(stage1, **cao)
    return Tables(f_hz=f,
                  h_stage1=turbulence_line_power(f, loops, t2_average, with_stage2=False),
                  m1=stage1_measurement_line(f, loops, t2_average),
                  q1_alone=stage1_error_power(f, loops, False), **cao)


__all__ = ["Loops", "Tables", "make_tables", "noise_gains", "stage1_error_power",
           "stage1_measurement_line", "stage2_error_power", "turbulence_line_power",
           "wrap_frequency"]
