"""Input spectra and their sampling (paper, Sec. 2.2): the schematic Zernike temporal PSD
(Conan, Rousset and Madec 1995), the PSD of frame averages, the inter-sampling variance
(paper Eq. 4), and the frequency grids and integral that turn PSDs into variances.

All PSDs are two-sided densities [arb^2 / Hz]; a variance is the integral over the band
(for the cascade, [-F2/2, F2/2]).  Derivations: ``docs/CONTROL.md``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy import integrate

from caosweep.control.loops import require_number

#: Number of spectral aliases kept on each side when a continuous PSD is sampled.
N_ALIASES = 12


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
        require_number("radial_order", self.radial_order, ge=1, integer=True)
        require_number("variance", self.variance, gt=0)
        require_number("band_hz", self.band_hz, gt=0)
        require_number("wind_speed_mps", self.wind_speed_mps, gt=0)
        require_number("diameter_m", self.diameter_m, gt=0)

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
