"""Scalar modal control analysis of the two-stage cascade AO system (paper, Sec. 2).

One modal coefficient phi(t) (arbitrary units) enters stage 1 (frame T1 = 1/F1); the
stage-1 residual enters stage 2 (frame T2 = 1/F2 = T1/n, n integer).  Each stage is

* a WFS that averages its input over its own frame (and adds white noise of variance
  ``noise_var`` per frame),
* an integrator ``x_k = x_{k-1} - g y_k`` on the residual ``phi + u`` (the package's sign
  convention, :mod:`caosweep.control`),
* a pure delay: the measurement integrated during frame k is applied from the start of
  frame k + d on (``delay_frames`` d = 2 is the paper's "standard two-frame delay" and
  the simulator's convention),
* a DM that holds its command between updates (zero-order hold).

In the frame-averaged domain this gives the exact discrete loop
``L(z) = g z^-d / (1 - z^-1)``, rejection ``R = 1 / (1 + L)`` and noise propagation
``N = L / (1 + L)`` (Sec. 2.2; Madec 1999, Adaptive Optics in Astronomy, ch. 6).

The multi-rate part follows the decomposition of Eq. (1) of the paper: the T2-averaged
input is split into the T1 average (rejected by R1 then R2) and the inter-sampling signal
(rejected by R2 only); the stage-1 residual is periodised at F1 and multiplied by the
zero-order-hold envelope of the upsampling to F2.  Besides the paper's formula, which
drops the cross-correlation of the two parts, :func:`cascade_psds` also evaluates the
exact time-averaged PSD of the linear periodically time-varying (LPTV) cascade from its
alias-component responses (Vaidyanathan 1993, Multirate Systems and Filter Banks,
Sec. 4.1 and 10.2).  All PSDs are two-sided densities [arb^2 / Hz] on [-F2/2, F2/2], so a
variance is the integral over that band.  Derivations: ``docs/CONTROL.md``.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy import integrate, optimize

from caosweep.config import ConfigError

#: Number of spectral aliases kept on each side when a continuous PSD is sampled.
N_ALIASES = 12


# ---------------------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------------------
def _require(name: str, value, *, ge=None, gt=None, lt=None, integer=False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{name}: must be a number, got {value!r}")
    if not np.isfinite(value):
        raise ConfigError(f"{name}: must be finite, got {value!r}")
    if integer and int(value) != value:
        raise ConfigError(f"{name}: must be an integer, got {value!r}")
    if ge is not None and value < ge:
        raise ConfigError(f"{name}: must be >= {ge}, got {value:g}")
    if gt is not None and value <= gt:
        raise ConfigError(f"{name}: must be > {gt}, got {value:g}")
    if lt is not None and value >= lt:
        raise ConfigError(f"{name}: must be < {lt}, got {value:g}")


@dataclass(frozen=True)
class CascadeParams:
    """The two integrator loops of the CAO (paper, Sec. 2.1).

    Attributes
    ----------
    f1_hz, f2_hz : frame rates of stage 1 and stage 2 [Hz]; F2 / F1 must be an integer.
    gain1, gain2 : integrator gains (dimensionless).
    delay_frames : d, frames between the end of a WFS integration and the frame from
        which its command is applied (same for both stages; 2 = the paper's).
    noise_var1, noise_var2 : white measurement-noise variance per frame of each WFS
        [arb^2], at that stage's own rate.
    """

    f1_hz: float = 1000.0
    f2_hz: float = 4000.0
    gain1: float = 0.5
    gain2: float = 0.5
    delay_frames: int = 2
    noise_var1: float = 0.0
    noise_var2: float = 0.0

    def __post_init__(self):
        _require("f1_hz", self.f1_hz, gt=0)
        _require("f2_hz", self.f2_hz, gt=0)
        ratio = self.f2_hz / self.f1_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(f"f2_hz: must be an integer multiple of f1_hz = {self.f1_hz:g}, "
                              f"got {self.f2_hz:g}")
        _require("gain1", self.gain1, ge=0)
        _require("gain2", self.gain2, ge=0)
        _require("delay_frames", self.delay_frames, ge=1, integer=True)
        _require("noise_var1", self.noise_var1, ge=0)
        _require("noise_var2", self.noise_var2, ge=0)

    @property
    def ratio(self) -> int:
        """n = F2 / F1, stage-2 frames per stage-1 frame."""
        return round(self.f2_hz / self.f1_hz)

    @property
    def t1_s(self) -> float:
        return 1.0 / self.f1_hz

    @property
    def t2_s(self) -> float:
        return 1.0 / self.f2_hz


@dataclass(frozen=True)
class DoubleIntegratorParams:
    """Single-stage double integrator at F2 with a lead-lag term (paper, Sec. 2.2).

    Controller ``C(z) = g (1 + alpha (1 - z^-1)) / (1 - z^-1)^2`` with the same frame
    delay d as the integrators; noise of variance ``noise_var`` per frame at F2.
    """

    rate_hz: float = 4000.0
    gain: float = 0.0625
    alpha: float = 4.0
    delay_frames: int = 2
    noise_var: float = 0.0

    def __post_init__(self):
        _require("rate_hz", self.rate_hz, gt=0)
        _require("gain", self.gain, ge=0)
        _require("alpha", self.alpha, ge=0)
        _require("delay_frames", self.delay_frames, ge=1, integer=True)
        _require("noise_var", self.noise_var, ge=0)


def matched_double_integrator_gain(params: CascadeParams) -> float:
    """Gain of the double integrator at F2 with the CAO's low-frequency rejection.

    For f -> 0, ``R1 R2 ~ (i 2 pi f)^2 / (g1 F1 g2 F2)`` and the double integrator's
    ``R ~ (i 2 pi f)^2 / (g F2^2)``; equal asymptotes give ``g = g1 g2 F1 / F2``
    (0.0625 for the paper's g1 = g2 = 0.5, F2 = 4 F1).

    Parameters
    ----------
    params : the CAO loops.

    Returns
    -------
    float : the double-integrator gain g (dimensionless).
    """
    return params.gain1 * params.gain2 * params.f1_hz / params.f2_hz


# ---------------------------------------------------------------------------------------
# single-rate transfer functions
# ---------------------------------------------------------------------------------------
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
    lo, hi = 0.0, 2.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if spectral_radius(integrator_characteristic_polynomial(mid, delay_frames)) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo


# ---------------------------------------------------------------------------------------
# averaging, sampling and upsampling
# ---------------------------------------------------------------------------------------
def wrap_frequency(f_hz, rate_hz: float) -> np.ndarray:
    """Fold frequencies into the base band [-F/2, F/2) of a sampled signal at rate F."""
    f = np.asarray(f_hz, dtype=float)
    return (f + 0.5 * rate_hz) % rate_hz - 0.5 * rate_hz


def frame_averaged_psd(f_hz, psd, frame_s: float, n_aliases: int = N_ALIASES) -> np.ndarray:
    """PSD of a continuous signal averaged over frames of length T and sampled at 1/T.

    ``S_bar(f) = sum_l S(f + l/T) sinc^2(pi (f + l/T) T)``, periodic in f with period 1/T
    (box-car average = convolution with a T-wide rectangle, then sampling; the paper's
    phi_bar of Sec. 2.2).  ``sinc(x) = sin(x)/x``.

    Parameters
    ----------
    f_hz : frequencies [Hz]; psd : callable, two-sided continuous PSD [arb^2/Hz];
    frame_s : T [s]; n_aliases : aliases kept on each side.

    Returns
    -------
    ndarray : S_bar(f) [arb^2/Hz], two-sided density on [-1/(2T), 1/(2T)].
    """
    rate = 1.0 / frame_s
    f0 = wrap_frequency(f_hz, rate)
    out = np.zeros_like(f0)
    for lag in range(-n_aliases, n_aliases + 1):
        fl = f0 + lag * rate
        out += psd(fl) * np.sinc(fl * frame_s) ** 2
    return out


def hold_response(f_hz, f1_hz: float, f2_hz: float) -> np.ndarray:
    """Frequency response of repeating each T1 value n = F2/F1 times at F2, divided by n:
    ``D(f) = (1/n) sum_{p=0}^{n-1} exp(-i 2 pi f p T2)`` (the upsampling zero-order hold)."""
    n = round(f2_hz / f1_hz)
    zi = z_inverse(f_hz, f2_hz)
    return sum(zi ** p for p in range(n)) / n


def zoh_upsampling_envelope(f_hz, f1_hz: float, f2_hz: float) -> np.ndarray:
    """``|D(f)|^2 = (sin(pi f T1) / (n sin(pi f T2)))^2``, the zero-order-hold envelope.

    A stationary sequence x at F1 with PSD S_x, held n times at F2, has the time-averaged
    PSD ``|D(f)|^2 S_x(f)`` on [-F2/2, F2/2]; the n translates ``f + m F1`` of ``|D|^2``
    sum to 1, so the variance is kept (docs/CONTROL.md).
    """
    return np.abs(hold_response(f_hz, f1_hz, f2_hz)) ** 2


def periodize(f_hz, psd_t1, f1_hz: float, f2_hz: float) -> np.ndarray:
    """The paper's ``perio(G)``: a T1-sampled PSD ``G`` repeated with period F1 onto
    [-F2/2, F2/2], times the zero-order-hold envelope of the upsampling.

    Parameters
    ----------
    f_hz : frequencies in [-F2/2, F2/2] [Hz]; psd_t1 : callable, PSD of the T1 sequence
    on [-F1/2, F1/2) [arb^2/Hz]; f1_hz, f2_hz : rates [Hz].

    Returns
    -------
    ndarray : ``G(wrap_F1(f)) |D(f)|^2`` [arb^2/Hz].
    """
    return psd_t1(wrap_frequency(f_hz, f1_hz)) * zoh_upsampling_envelope(f_hz, f1_hz, f2_hz)


def _hold_paths(f_hz, f1_hz: float, f2_hz: float) -> np.ndarray:
    """``P_m(f) = n D(f) (1/n) exp(i 2 pi (f + m F1)(n - 1) T2) D(f + m F1)``, m = 0..n-1:
    moving average over a T1 frame, decimation at its last T2 sample, n-fold hold."""
    f = np.asarray(f_hz, dtype=float)
    n = round(f2_hz / f1_hz)
    d0 = hold_response(f, f1_hz, f2_hz)
    out = np.empty((n,) + f.shape, dtype=complex)
    for m in range(n):
        fm = f + m * f1_hz
        out[m] = d0 * np.exp(2j * np.pi * fm * (n - 1) / f2_hz) * hold_response(fm, f1_hz, f2_hz)
    return out


def multirate_alias_responses(f_hz, params: CascadeParams, stage1_response=None) -> np.ndarray:
    """Alias-component responses from the T2-averaged input to the stage-2 input.

    The stage-2 input (T2 average of phi + u1) at frequency f collects the T2-averaged
    input ``A`` at ``f + m F1``, m = 0..n-1:
    ``Psi(f) = sum_m G_m(f) A(f + m F1)`` with

    ``G_m(f) = delta_m0 - T(f) D(f) exp(i 2 pi (f + m F1)(n - 1) T2) D(f + m F1)``

    where ``T = 1 - R1`` is stage 1's complementary sensitivity at F1 and D the hold
    response of :func:`hold_response` (moving average of n samples, decimation at the end
    of each T1 frame, integrator loop, n-fold hold; Vaidyanathan 1993, Eq. 4.1.9 for
    decimation, Sec. 10.2 for LPTV systems; derivation in docs/CONTROL.md).

    Parameters
    ----------
    f_hz : frequencies [Hz]; params : loops; stage1_response : complex array T(f) to use
        instead of ``1 - R1`` (T = 1 gives the inter-sampling signal phi - phi_bar).

    Returns
    -------
    complex ndarray of shape (n, len(f)) : G_m(f).
    """
    f = np.asarray(f_hz, dtype=float)
    if stage1_response is None:
        stage1_response = integrator_ntf(f, params.f1_hz, params.gain1, params.delay_frames)
    out = -stage1_response * _hold_paths(f, params.f1_hz, params.f2_hz)
    out[0] += 1.0
    return out


def sine_response_lines(f0_hz: float, params: CascadeParams, amplitude: float = 1.0,
                        phase_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Spectral lines of the stage-2 residual (T2 frame averages) for the input
    ``a cos(2 pi f0 t + phase)`` in steady state, noise free (paper, Fig. "sinus").

    The component ``(a/2) exp(+-i (2 pi f0 t + phase))`` is averaged over the T2 frame
    ``[j T2, (j + 1) T2)`` (factor ``sinc(pi f0 T2) exp(+-i pi f0 T2)``) and leaves the
    cascade at ``+-f0 - m F1`` (folded into [-F2/2, F2/2)) with the alias response
    ``R2 G_m`` of :func:`multirate_alias_responses`: the support ``{+-f0 + m F1}``.

    Parameters
    ----------
    f0_hz : sine frequency [Hz]; params : loops; amplitude : a; phase_rad : phase [rad].

    Returns
    -------
    (frequencies [Hz], complex amplitudes c) : the residual is ``sum c exp(i 2 pi f t)``
    at the frame times ``t = j T2``; coincident lines are summed.
    """
    lines: dict[float, complex] = {}
    for sign in (1.0, -1.0):
        fs = sign * f0_hz
        a_in = 0.5 * amplitude * np.exp(1j * sign * phase_rad) * np.sinc(fs * params.t2_s) \
            * np.exp(1j * np.pi * fs * params.t2_s)
        for m in range(params.ratio):
            fo = np.array([fs - m * params.f1_hz])
            gain = (integrator_rtf(fo, params.f2_hz, params.gain2, params.delay_frames)
                    * multirate_alias_responses(fo, params)[m])[0]
            key = round(float(wrap_frequency(fo, params.f2_hz)[0]), 9)
            lines[key] = lines.get(key, 0.0) + gain * a_in
    freqs = np.array(sorted(lines))
    return freqs, np.array([lines[k] for k in freqs])


def one_minus_sinc2(f_hz, frame_s: float) -> np.ndarray:
    """``1 - sinc^2(pi f T)`` without cancellation at small ``f T`` (series
    ``1 - sin(u)/u = u^2/6 - u^4/120 + u^6/5040 - ...`` for u = pi f T < 1e-2)."""
    u = np.pi * np.abs(np.asarray(f_hz, dtype=float)) * frame_s
    s = np.sinc(u / np.pi)
    small = u < 1e-2
    one_minus = np.where(small, u ** 2 / 6 - u ** 4 / 120 + u ** 6 / 5040, 1.0 - s)
    return one_minus * (1.0 + s)


def intersampling_variance_sinc(psd, frame_s: float, f_max_hz: float = np.inf) -> float:
    """Variance of the inter-sampling signal phi - phi_bar_k (paper, Eq. 4;
    Kulcsar et al. 2012): ``int (1 - sinc^2(pi f T)) S(f) df`` over [-f_max, f_max].

    Parameters
    ----------
    psd : callable, two-sided continuous PSD [arb^2/Hz], even in f; frame_s : T [s];
    f_max_hz : integration limit [Hz] (default: infinite, in practice 1e8 / T).

    Returns
    -------
    float : Var(phi_is) [arb^2].
    """
    def integrand(f):
        return one_minus_sinc2(f, frame_s) * psd(np.asarray(f))

    edges = [0.0]
    fc = getattr(psd, "cutoff_hz", None)
    if fc is not None and fc < f_max_hz:
        edges.append(fc)
    if 1.0 / frame_s < f_max_hz:
        edges.append(1.0 / frame_s)
    edges.append(min(f_max_hz, 1e8 / frame_s))  # "infinite": S is negligible beyond
    total = 0.0
    for a, b in itertools.pairwise(edges):
        if a == 0.0:
            val, _ = integrate.quad(integrand, a, b, limit=400, epsabs=0.0, epsrel=1e-10)
        else:                                    # power laws: integrate over ln f
            val, _ = integrate.quad(lambda x: integrand(np.exp(x)) * np.exp(x), np.log(a),
                                    np.log(b), limit=400, epsabs=1e-12 * total,
                                    epsrel=1e-10)
        total += val
    return 2.0 * total


# ---------------------------------------------------------------------------------------
# input spectrum
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SchematicZernikePSD:
    """Schematic temporal PSD of a Zernike mode of radial order n (Conan, Rousset and
    Madec 1995, JOSA A 12, 1559): flat below ``fc = 0.3 (n + 1) V / D`` and ``f^(-17/3)``
    above, two-sided, scaled so that ``int_{-B}^{B} S df = variance``.

    Attributes
    ----------
    radial_order : n (>= 1); variance : [arb^2] over [-B, B]; band_hz : B [Hz] (the paper
    normalises over [-F2/2, F2/2]); wind_speed_mps : V [m/s]; diameter_m : D [m].
    """

    radial_order: int = 3
    variance: float = 3.4
    band_hz: float = 2000.0
    wind_speed_mps: float = 10.0
    diameter_m: float = 8.0

    def __post_init__(self):
        _require("radial_order", self.radial_order, ge=1, integer=True)
        _require("variance", self.variance, gt=0)
        _require("band_hz", self.band_hz, gt=0)
        _require("wind_speed_mps", self.wind_speed_mps, gt=0)
        _require("diameter_m", self.diameter_m, gt=0)

    @property
    def cutoff_hz(self) -> float:
        """fc = 0.3 (n + 1) V / D [Hz] (1.5 Hz for n = 3, V = 10 m/s, D = 8 m)."""
        return 0.3 * (self.radial_order + 1) * self.wind_speed_mps / self.diameter_m

    @property
    def plateau(self) -> float:
        """Level of the flat part [arb^2/Hz]: variance / (2 int_0^B shape)."""
        fc, b = self.cutoff_hz, self.band_hz
        if b <= fc:
            half = b
        else:
            half = fc + fc * 3.0 / 14.0 * (1.0 - (b / fc) ** (-14.0 / 3.0))
        return self.variance / (2.0 * half)

    def __call__(self, f_hz) -> np.ndarray:
        """S(f) [arb^2/Hz] at frequencies ``f_hz`` [Hz] (any sign)."""
        x = np.abs(np.asarray(f_hz, dtype=float)) / self.cutoff_hz
        with np.errstate(divide="ignore"):
            return self.plateau * np.where(x <= 1.0, 1.0, np.maximum(x, 1.0) ** (-17.0 / 3.0))


# ---------------------------------------------------------------------------------------
# PSDs of the cascade and of the double integrator
# ---------------------------------------------------------------------------------------
def analysis_frequency_grid(f1_hz: float, f2_hz: float, points_per_side: int = 3000,
                            min_offset_hz: float = 1e-4, breakpoints_hz=()) -> np.ndarray:
    """Non-uniform grid on [-F2/2, F2/2] for integrating the PSDs [Hz].

    The cascade PSDs have narrow structures (width ~ fc) at every multiple of F1, so the
    grid is geometric in the distance to each m F1 (from ``min_offset_hz`` to F1/2);
    ``breakpoints_hz`` (e.g. +-fc, where the schematic PSD has a kink) are added at
    every m F1 as well.
    """
    n = round(f2_hz / f1_hz)
    offs = np.geomspace(min_offset_hz, 0.5 * f1_hz, points_per_side)
    extra = np.concatenate([[0.0], np.abs(np.asarray(breakpoints_hz, dtype=float))])
    pts = [np.array([-0.5 * f2_hz, 0.5 * f2_hz])]
    for m in range(-(n // 2), n // 2 + 1):
        c = m * f1_hz
        pts += [c - extra, c + extra, c - offs, c + offs]
    f = np.unique(np.concatenate(pts))
    return f[(f >= -0.5 * f2_hz) & (f <= 0.5 * f2_hz)]


def default_grid(f1_hz: float, f2_hz: float, psd, points_per_side: int = 3000) -> np.ndarray:
    """:func:`analysis_frequency_grid` with the PSD's cut-off (if any) as breakpoint."""
    fc = getattr(psd, "cutoff_hz", None)
    return analysis_frequency_grid(f1_hz, f2_hz, points_per_side,
                                   breakpoints_hz=() if fc is None else (fc,))


def integrate_psd(f_hz, psd_values) -> float:
    """Trapezoidal integral of a two-sided PSD over its grid: the variance [arb^2]."""
    return float(integrate.trapezoid(psd_values, f_hz))


@dataclass(frozen=True)
class CascadePSDs:
    """Time-averaged two-sided PSDs [arb^2/Hz] of the CAO signals on ``f_hz`` (T2 domain).

    Attributes
    ----------
    f_hz : frequency grid on [-F2/2, F2/2] [Hz].
    input : continuous input PSD S(f).
    input_t2 : PSD of the T2-averaged, T2-sampled input.
    averaged_t1 : PSD of the T1-averaged input phi_bar, periodised and held at F2.
    intersampling : PSD of the T2-sampled inter-sampling signal phi - phi_bar.
    stage1_residual : perio(|R1|^2 S_phibar) |D|^2, stage-1 residual (turbulence).
    stage1_noise : perio(|N1|^2 s1 T1) |D|^2, stage-1 noise in the stage-1 residual.
    stage2_input : exact PSD of the stage-2 input phi_res1 (turbulence + stage-1 noise).
    intersampling_after_stage2 : |R2|^2 S_is.
    stage2_noise : |N2|^2 s2 T2, stage-2 noise in the residual.
    residual : exact (LPTV) PSD of the stage-2 residual, turbulence + both noises.
    residual_noise_free : exact residual, turbulence only.
    residual_decomposition : the paper's Eq. (3),
        ``|R2|^2 [S_is + perio(|R1|^2 S_phibar) + stage-1 noise] + stage-2 noise``.
    """

    f_hz: np.ndarray
    input: np.ndarray
    input_t2: np.ndarray
    averaged_t1: np.ndarray
    intersampling: np.ndarray
    stage1_residual: np.ndarray
    stage1_noise: np.ndarray
    stage2_input: np.ndarray
    intersampling_after_stage2: np.ndarray
    stage2_noise: np.ndarray
    residual: np.ndarray
    residual_noise_free: np.ndarray
    residual_decomposition: np.ndarray

    def variance(self, name: str) -> float:
        """Integral over [-F2/2, F2/2] of the PSD called ``name`` [arb^2]."""
        return integrate_psd(self.f_hz, getattr(self, name))


@dataclass(frozen=True)
class _GainFreeSpectra:
    """Gain-independent factors of the cascade PSDs on a grid (computed once per tuning)."""

    f: np.ndarray
    s_a: np.ndarray        # (n, F): T2-averaged input PSD at f + m F1
    paths: np.ndarray      # (n, F): _hold_paths
    env: np.ndarray        # |D(f)|^2
    s_bar: np.ndarray      # T1-averaged input PSD (F1-periodic)


def _gain_free_spectra(f, params: CascadeParams, psd) -> _GainFreeSpectra:
    p = params
    s_a = np.stack([frame_averaged_psd(f + m * p.f1_hz, psd, p.t2_s) for m in range(p.ratio)])
    return _GainFreeSpectra(f=f, s_a=s_a, paths=_hold_paths(f, p.f1_hz, p.f2_hz),
                            env=zoh_upsampling_envelope(f, p.f1_hz, p.f2_hz),
                            s_bar=frame_averaged_psd(f, psd, p.t1_s))


def _exact_residual(sp: _GainFreeSpectra, p: CascadeParams):
    """(|R2|^2, stage-2 input PSD from turbulence, stage-1 noise PSD, stage-2 noise PSD)."""
    t1 = integrator_ntf(sp.f, p.f1_hz, p.gain1, p.delay_frames)
    g_m = -t1 * sp.paths
    g_m[0] += 1.0
    s_psi = np.sum(np.abs(g_m) ** 2 * sp.s_a, axis=0)
    r2sq = np.abs(integrator_rtf(sp.f, p.f2_hz, p.gain2, p.delay_frames)) ** 2
    s_noise1 = np.abs(t1) ** 2 * p.noise_var1 * p.t1_s * sp.env
    n2 = integrator_ntf(sp.f, p.f2_hz, p.gain2, p.delay_frames)
    s_noise2 = np.abs(n2) ** 2 * p.noise_var2 * p.t2_s
    return r2sq, s_psi, s_noise1, s_noise2


def cascade_psds(f_hz, params: CascadeParams, psd) -> CascadePSDs:
    """All PSDs of the multi-rate decomposition of the CAO (paper, Sec. 2.2, Eq. 3).

    * T2-averaged input: ``S_a = frame_averaged_psd(S, T2)``;
    * T1-averaged input: ``S_phibar = frame_averaged_psd(S, T1)``;
    * inter-sampling (T2 samples of phi - phi_bar): ``sum_m |K_m|^2 S_a(f + m F1)``, K_m
      from :func:`multirate_alias_responses` with T = 1;
    * stage-1 residual held at F2: ``perio(|R1|^2 S_phibar)``, noise
      ``perio(|N1|^2 s1 T1)``;
    * exact residual: ``|R2|^2 sum_m |G_m|^2 S_a(f + m F1) + |R2|^2 perio(|N1|^2 s1 T1)
      + |N2|^2 s2 T2`` (time-averaged PSD of an LPTV system with stationary input;
      the two noises are white, independent of each other and of phi);
    * paper's decomposition: the same with ``sum_m |G_m|^2 S_a`` replaced by
      ``S_is + perio(|R1|^2 S_phibar)`` (cross-correlation of the two parts dropped).

    Parameters
    ----------
    f_hz : frequencies in [-F2/2, F2/2] [Hz] (see :func:`default_grid`);
    params : the loops; psd : callable continuous two-sided input PSD [arb^2/Hz].

    Returns
    -------
    CascadePSDs
    """
    f = np.asarray(f_hz, dtype=float)
    p = params
    sp = _gain_free_spectra(f, p, psd)
    r2sq, s_psi, s_noise1, s_noise2 = _exact_residual(sp, p)
    k_m = -sp.paths
    k_m[0] += 1.0
    s_is = np.sum(np.abs(k_m) ** 2 * sp.s_a, axis=0)
    r1 = integrator_rtf(f, p.f1_hz, p.gain1, p.delay_frames)
    s_res1 = np.abs(r1) ** 2 * sp.s_bar * sp.env
    exact_free = r2sq * s_psi
    return CascadePSDs(
        f_hz=f,
        input=psd(f),
        input_t2=sp.s_a[0],
        averaged_t1=sp.s_bar * sp.env,
        intersampling=s_is,
        stage1_residual=s_res1,
        stage1_noise=s_noise1,
        stage2_input=s_psi + s_noise1,
        intersampling_after_stage2=r2sq * s_is,
        stage2_noise=s_noise2,
        residual=exact_free + r2sq * s_noise1 + s_noise2,
        residual_noise_free=exact_free,
        residual_decomposition=r2sq * (s_is + s_res1 + s_noise1) + s_noise2,
    )


@dataclass(frozen=True)
class DoubleIntegratorPSDs:
    """PSDs [arb^2/Hz] of the single-stage double integrator at F2 on ``f_hz``:
    T2-averaged input, noise-free residual, propagated noise, and their sum."""

    f_hz: np.ndarray
    input_t2: np.ndarray
    residual_noise_free: np.ndarray
    noise: np.ndarray
    residual: np.ndarray

    def variance(self, name: str) -> float:
        """Integral over the grid of the PSD called ``name`` [arb^2]."""
        return integrate_psd(self.f_hz, getattr(self, name))


def _di_residual(f, s_a, p: DoubleIntegratorParams):
    r = double_integrator_rtf(f, p.rate_hz, p.gain, p.alpha, p.delay_frames)
    nt = double_integrator_ntf(f, p.rate_hz, p.gain, p.alpha, p.delay_frames)
    return np.abs(r) ** 2 * s_a, np.abs(nt) ** 2 * p.noise_var / p.rate_hz


def double_integrator_psds(f_hz, params: DoubleIntegratorParams, psd) -> DoubleIntegratorPSDs:
    """Residual PSD of the double integrator, ``|R|^2 S_a + |N|^2 s T2``, with ``S_a`` the
    T2-averaged input PSD (a single-rate LTI loop; Madec 1999)."""
    f = np.asarray(f_hz, dtype=float)
    s_a = frame_averaged_psd(f, psd, 1.0 / params.rate_hz)
    free, noise = _di_residual(f, s_a, params)
    return DoubleIntegratorPSDs(f_hz=f, input_t2=s_a, residual_noise_free=free, noise=noise,
                                residual=free + noise)


# ---------------------------------------------------------------------------------------
# stability, variances and tuning
# ---------------------------------------------------------------------------------------
def cascade_is_stable(params: CascadeParams) -> bool:
    """Both loops stable (the stage-2 loop does not feed stage 1, paper Sec. 2.1).

    g = 0 (loop open, R = 1) counts as stable: its pole at z = 1 is cancelled by the zero
    of R and never excited.
    """
    return all(g == 0 or
               spectral_radius(integrator_characteristic_polynomial(g, params.delay_frames)) < 1
               for g in (params.gain1, params.gain2))


def double_integrator_is_stable(params: DoubleIntegratorParams) -> bool:
    """All closed-loop poles of the double integrator inside the unit circle."""
    poly = double_integrator_characteristic_polynomial(params.gain, params.alpha,
                                                       params.delay_frames)
    return spectral_radius(poly) < 1.0


def cascade_residual_variance(params: CascadeParams, psd, f_hz=None) -> float:
    """Exact residual variance after stage 2 [arb^2] (inf if a loop is unstable)."""
    if not cascade_is_stable(params):
        return np.inf
    f = default_grid(params.f1_hz, params.f2_hz, psd) if f_hz is None else f_hz
    return cascade_psds(f, params, psd).variance("residual")


def double_integrator_residual_variance(params: DoubleIntegratorParams, psd,
                                        f_hz=None) -> float:
    """Residual variance of the double integrator [arb^2] (inf if unstable)."""
    if not double_integrator_is_stable(params):
        return np.inf
    f = default_grid(params.rate_hz / 4, params.rate_hz, psd) if f_hz is None else f_hz
    return double_integrator_psds(f, params, psd).variance("residual")


@dataclass(frozen=True)
class TuningResult:
    """Outcome of a global gain tuning: the best parameters, their residual variance
    [arb^2] on the full analysis grid, and the number of objective evaluations."""

    params: object
    variance: float
    evaluations: int


def _tune(objective, grid_axes, bounds) -> tuple[np.ndarray, int]:
    """Coarse grid search then bounded Nelder-Mead from the best grid point."""
    mesh = np.stack(np.meshgrid(*grid_axes, indexing="ij"), -1).reshape(-1, len(grid_axes))
    vals = np.array([objective(x) for x in mesh])
    x0 = mesh[int(np.argmin(vals))]
    res = optimize.minimize(objective, x0, method="Nelder-Mead", bounds=bounds,
                            options={"xatol": 1e-5, "fatol": 1e-15, "maxiter": 400})
    x = res.x if res.fun <= vals.min() else x0
    return np.asarray(x, dtype=float), len(mesh) + int(res.nfev)


#: Grid density used inside the tuning loops (the result is re-evaluated on the full grid).
TUNING_POINTS_PER_SIDE = 600


def tune_cascade_gains(params: CascadeParams, psd) -> TuningResult:
    """Gains (g1, g2) minimising the exact residual variance after stage 2.

    Global tuning as in the paper (Sec. 2.2): a 13 x 13 grid over the stable range
    0 < g < g_max(d), then bounded Nelder-Mead.  Noise variances and delay are kept.
    """
    f = default_grid(params.f1_hz, params.f2_hz, psd, TUNING_POINTS_PER_SIDE)
    sp = _gain_free_spectra(f, params, psd)
    gmax = integrator_max_stable_gain(params.delay_frames)

    def objective(x):
        if not (0 < x[0] < gmax and 0 < x[1] < gmax):
            return np.inf
        r2sq, s_psi, s_n1, s_n2 = _exact_residual(
            sp, replace(params, gain1=float(x[0]), gain2=float(x[1])))
        return integrate_psd(f, r2sq * (s_psi + s_n1) + s_n2)

    axis = np.linspace(0.02, 0.98, 13) * gmax
    x, nev = _tune(objective, [axis, axis], [(1e-6, gmax * (1 - 1e-6))] * 2)
    best = replace(params, gain1=float(x[0]), gain2=float(x[1]))
    return TuningResult(best, cascade_residual_variance(best, psd), nev)


def tune_double_integrator(params: DoubleIntegratorParams, psd,
                           alpha_max: float = 40.0) -> TuningResult:
    """Gain g and lead-lag alpha minimising the double-integrator residual variance
    (16 x 17 grid over 1e-3 <= g <= 0.5, 0 <= alpha <= ``alpha_max`` with unstable points
    excluded, then bounded Nelder-Mead)."""
    f = default_grid(params.rate_hz / 4, params.rate_hz, psd, TUNING_POINTS_PER_SIDE)
    s_a = frame_averaged_psd(f, psd, 1.0 / params.rate_hz)

    def objective(x):
        trial = replace(params, gain=float(x[0]), alpha=float(x[1]))
        if not double_integrator_is_stable(trial):
            return np.inf
        free, noise = _di_residual(f, s_a, trial)
        return integrate_psd(f, free + noise)

    gains = np.geomspace(1e-3, 0.5, 16)
    alphas = np.linspace(0.0, alpha_max, 17)
    x, nev = _tune(objective, [gains, alphas], [(1e-6, 1.0), (0.0, alpha_max)])
    best = replace(params, gain=float(x[0]), alpha=float(x[1]))
    return TuningResult(best, double_integrator_residual_variance(best, psd), nev)


@dataclass(frozen=True)
class AnalysisSummary:
    """The Sec. 2 numbers for one set of loops and one input spectrum [arb^2]."""

    cascade: CascadeParams
    double_integrator: DoubleIntegratorParams
    cutoff_hz: float
    var_input: float
    var_intersampling: float
    var_intersampling_decomposition: float
    var_intersampling_stage2: float
    var_residual_stage1: float
    var_stage2_input: float
    var_residual_cao: float
    var_residual_cao_noise_free: float
    var_residual_cao_decomposition: float
    var_residual_double_integrator: float
    var_residual_double_integrator_noise_free: float

    def to_dict(self) -> dict:
        """Plain dict (floats and the two parameter sets as dicts) for JSON output."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__
             if k not in ("cascade", "double_integrator")}
        d["cascade"] = asdict(self.cascade)
        d["double_integrator"] = asdict(self.double_integrator)
        return d


def analyze(params: CascadeParams, di: DoubleIntegratorParams, psd,
            f_hz=None) -> AnalysisSummary:
    """Variances of the Sec. 2 analysis for given loops and input PSD.

    ``var_intersampling`` is the paper's Eq. (4) with T1 (continuous-time inter-sampling
    signal); ``var_intersampling_decomposition`` the integral of the PSD of its T2 frame
    averages from the decomposition, which equals Eq. (4) minus the stage-2
    inter-sampling variance ``var_intersampling_stage2`` (Eq. 4 with T2).  The residual
    variances are those of the stage-2 frame averages (what the paper integrates over
    [-F2/2, F2/2]); ``var_residual_cao`` is exact, ``..._decomposition`` the paper's
    Eq. (3).
    """
    f = default_grid(params.f1_hz, params.f2_hz, psd) if f_hz is None else f_hz
    c = cascade_psds(f, params, psd)
    d = double_integrator_psds(f, di, psd)
    return AnalysisSummary(
        cascade=params, double_integrator=di,
        cutoff_hz=float(getattr(psd, "cutoff_hz", np.nan)),
        var_input=c.variance("input"),
        var_intersampling=intersampling_variance_sinc(psd, params.t1_s),
        var_intersampling_decomposition=c.variance("intersampling"),
        var_intersampling_stage2=intersampling_variance_sinc(psd, params.t2_s),
        var_residual_stage1=c.variance("stage1_residual") + c.variance("stage1_noise"),
        var_stage2_input=c.variance("stage2_input"),
        var_residual_cao=c.variance("residual"),
        var_residual_cao_noise_free=c.variance("residual_noise_free"),
        var_residual_cao_decomposition=c.variance("residual_decomposition"),
        var_residual_double_integrator=d.variance("residual"),
        var_residual_double_integrator_noise_free=d.variance("residual_noise_free"),
    )
