"""Von Karman turbulence: statistics, FFT phase screens and frozen-flow layers.

Conventions (see :mod:`caosweep.optics`): r0 is quoted at 550 nm
(:data:`caosweep.config.R0_REFERENCE_WAVELENGTH_M`); phase maps are in radians at 550 nm
and OPD maps in metres, ``opd_m = phase_rad * 550e-9 / (2 pi)``, so that the phase at any
other wavelength, ``2 pi opd_m / wavelength_m``, has r0 scaling as lambda^(6/5).
Spatial frequencies ``k_cpm`` are in cycles per metre.

References
----------
- Kolmogorov / von Karman phase spectrum and Fried's r0: Fried, JOSA 56, 1372 (1966);
  Roddier, Progress in Optics 19, 281 (1981), eq. (3.19)-(3.23).
- Von Karman covariance and structure function with K_{5/6}: Conan, Rousset & Madec,
  JOSA A 12, 1559 (1995), eq. (A5)-(A6); Sasiela, *Electromagnetic wave propagation in
  turbulence* (1994); Conan, PhD thesis (1994), ch. 2.
- Piston-removed phase variance over an aperture, Kolmogorov limit 1.0299 (D/r0)^(5/3):
  Noll, JOSA 66, 207 (1976).
- FFT phase screens: McGlamery, Proc. SPIE 74, 225 (1976).  Low-frequency subharmonics:
  Lane, Glindemann & Dainty, Waves in Random Media 2, 209 (1992); Johansson & Gavel,
  Proc. SPIE 2200, 372 (1994).
- Frozen flow: Taylor, Proc. R. Soc. A 164, 476 (1938).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numba import njit, uint64
from scipy import integrate, special

from caosweep.config import R0_REFERENCE_WAVELENGTH_M, AtmosphereConfig, ConfigError
from caosweep.optics.kernels import prefetch
from caosweep.optics.pupil import pixel_coordinates

# ---- constants ------------------------------------------------------------------------

#: (24/5 Gamma(6/5))^(5/6) = 3.4420: 2x this is Fried's 6.8839 in D = 6.88 (r/r0)^(5/3).
_FRIED_K = (24.0 / 5.0 * math.gamma(6.0 / 5.0)) ** (5.0 / 6.0)

#: Coefficient of the phase PSD, Phi(k) = c r0^(-5/3) (k^2 + 1/L0^2)^(-11/6), k in
#: cycles/m: c = Gamma(11/6)^2 / (2 pi^(11/3)) (24/5 Gamma(6/5))^(5/6) = 0.022896
#: (the "0.023" of the literature, kept exact so PSD, D and B are mutually consistent).
VON_KARMAN_PSD_COEFF = math.gamma(11.0 / 6.0) ** 2 / (2.0 * math.pi ** (11.0 / 3.0)) * _FRIED_K

#: Prefactor A of B(r) = A (L0/r0)^(5/3) x^(5/6) K_{5/6}(x), x = 2 pi r / L0.
_COV_COEFF = math.gamma(11.0 / 6.0) / (2.0 ** (5.0 / 6.0) * math.pi ** (8.0 / 3.0)) * _FRIED_K

_NU = 5.0 / 6.0
#: lim_{x->0} x^nu K_nu(x) = Gamma(nu) 2^(nu - 1).
_XK0 = math.gamma(_NU) * 2.0 ** (_NU - 1.0)
#: pi 2^nu / (2 sin(nu pi)), the factor of the I_{-nu} - I_nu series of x^nu K_nu(x).
_SERIES_PREF = math.pi * 2.0 ** _NU / (2.0 * math.sin(_NU * math.pi))
#: Below this x the power series is used (exact to ~1e-15); above it scipy's kv.
_X_SERIES_MAX = 4.0

#: Levels of 3x3 subharmonics added below the FFT grid (Lane et al. 1992 use 3).
SUBHARMONIC_LEVELS = 3
#: Gauss-Legendre points per axis used to integrate the PSD over a subharmonic cell.
_SUBHARMONIC_QUAD = 6


def _check_positive(name: str, value: float, allow_inf: bool = False) -> None:
    v = float(value)
    if not (v > 0) or (math.isinf(v) and not allow_inf) or math.isnan(v):
        raise ConfigError(f"{name}: must be a positive finite number, got {value!r}")


# ---- spectrum and second-order statistics ---------------------------------------------

def von_karman_psd(k_cpm, r0_m: float, L0_m: float):
    """Von Karman phase power spectral density [rad^2 m^2] at 550 nm.

    ``Phi(k) = 0.022896 r0^(-5/3) (k^2 + 1/L0^2)^(-11/6)`` with ``k`` in cycles/m
    (Roddier 1981, eq. 3.23 with the von Karman outer-scale modification; the exact
    coefficient is Gamma(11/6)^2 / (2 pi^(11/3)) (24/5 Gamma(6/5))^(5/6), usually rounded
    to 0.023).  Its integral over the plane is :func:`phase_variance_von_karman`.

    Parameters
    ----------
    k_cpm : array_like
        Spatial frequency modulus [cycles/m].
    r0_m : float
        Fried parameter at 550 nm [m].
    L0_m : float
        Outer scale [m]; ``np.inf`` gives the Kolmogorov spectrum.

    Returns
    -------
    ndarray or float
        PSD [rad^2 m^2], same shape as ``k_cpm``.
    """
    _check_positive("r0_m", r0_m)
    _check_positive("L0_m", L0_m, allow_inf=True)
    k = np.asarray(k_cpm, dtype=np.float64)
    with np.errstate(divide="ignore"):
        out = VON_KARMAN_PSD_COEFF * r0_m ** (-5.0 / 3.0) * (k * k + L0_m ** -2.0) ** (-11.0 / 6.0)
    return out if out.ndim else float(out)


def _series_coefficients(n_terms: int) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients 1 / (k! Gamma(k+1+nu)) (k >= 0) and 1 / (k! Gamma(k+1-nu)) (k >= 1,
    index 0 unused) of the two power series in (x/2)^2 of :func:`_vk_series_kernel`."""
    k = np.arange(n_terms, dtype=np.float64)
    cp = 1.0 / (special.gamma(k + 1.0) * special.gamma(k + 1.0 + _NU))
    cm = 1.0 / (special.gamma(k + 1.0) * special.gamma(k + 1.0 - _NU))
    cm[0] = 0.0
    return cp, cm


_CP, _CM = _series_coefficients(40)


@njit(cache=True)
def _vk_series_kernel(r: np.ndarray, x_per_m: float, scale: float, covariance: bool,
                      out: np.ndarray) -> int:
    """Von Karman D (``covariance=False``) or B (True) of |r| by a power series (numba).

    With x = x_per_m |r| and G(x) = Gamma(5/6) 2^(-1/6) - x^(5/6) K_{5/6}(x), writes
    ``scale * G`` (D) or ``scale * (Gamma(5/6) 2^(-1/6) - G)`` (B) where x <= 4, and
    returns how many entries have x > 4 (left untouched, for scipy's kv).  From
    K_nu = pi / (2 sin nu pi) (I_{-nu} - I_nu) (Abramowitz & Stegun 9.6.2, 9.6.10):
    ``G = pi 2^nu / (2 sin nu pi) [sum_{k>=0} (x/2)^(2nu+2k) / (k! Gamma(k+1+nu))
    - sum_{k>=1} (x/2)^(2k) / (k! Gamma(k+1-nu))]``, free of cancellation at small x.
    Horner evaluation with 12 + 2.5 x terms (the k-th term falls as (x/2)^(2k) / k!^2:
    below 1e-17 of the sum for x <= 4).  Both series grow like e^x, so beyond x = 4
    their difference would lose more than 1e-14 and scipy's kv is used instead.
    """
    cp = _CP
    cm = _CM
    n_big = 0
    for i in range(r.size):
        xi = abs(r[i]) * x_per_m
        if not (xi <= _X_SERIES_MAX):
            n_big += 1
            continue
        if xi <= 0.0:
            g = 0.0
        else:
            h = 0.25 * xi * xi
            nt = 12 + int(2.5 * xi)
            sp = cp[nt]
            sm = cm[nt]
            for k in range(nt - 1, -1, -1):
                sp = sp * h + cp[k]
                sm = sm * h + cm[k]
            g = _SERIES_PREF * ((0.5 * xi) ** (2.0 * _NU) * sp - sm)
        out[i] = scale * (_XK0 - g) if covariance else scale * g
    return n_big


def _vk_eval(r_m, r0_m: float, L0_m: float, covariance: bool) -> np.ndarray:
    """D (covariance=False) or B (True) [rad^2] of the von Karman phase at |r_m|."""
    r = np.asarray(r_m, dtype=np.float64)
    flat = np.ascontiguousarray(r).ravel()
    out = np.empty_like(flat)
    x_per_m = 2.0 * np.pi / L0_m
    pref = _COV_COEFF * (L0_m / r0_m) ** (5.0 / 3.0)
    scale = pref if covariance else 2.0 * pref
    if _vk_series_kernel(flat, x_per_m, scale, covariance, out):
        xb = np.abs(flat) * x_per_m
        big = ~(xb <= _X_SERIES_MAX)
        xk = xb[big] ** _NU * special.kv(_NU, xb[big])      # direct: no cancellation in B
        out[big] = pref * xk if covariance else 2.0 * pref * (_XK0 - xk)
    return out.reshape(r.shape)


def _vk_g_reference(x: np.ndarray) -> np.ndarray:
    """Plain scipy G(x) = Gamma(5/6) 2^(-1/6) - x^(5/6) K_{5/6}(x), the reference of
    :func:`_vk_series_kernel` (loses precision to cancellation at x << 1)."""
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        xk = np.where(x > 0, x ** _NU * special.kv(_NU, np.where(x > 0, x, 1.0)), _XK0)
    return _XK0 - xk


def structure_function_von_karman(r_m, r0_m: float, L0_m: float):
    """Von Karman phase structure function D_phi(r) [rad^2] at 550 nm.

    ``D(r) = (L0/r0)^(5/3) 2^(1/6) Gamma(11/6) / pi^(8/3) (24/5 Gamma(6/5))^(5/6)
    [Gamma(5/6) / 2^(1/6) - x^(5/6) K_{5/6}(x)]`` with ``x = 2 pi r / L0``
    (Conan et al. 1995, eq. A6; equal to 2 (B(0) - B(r))).  For r << L0 it tends to
    Fried's ``6.88 (r/r0)^(5/3)`` and for r >> L0 to twice the phase variance.  The
    bracket is evaluated by its power series for x <= 4 (no cancellation at small r).

    Parameters
    ----------
    r_m : array_like
        Separation(s) [m], >= 0.
    r0_m : float
        Fried parameter at 550 nm [m].
    L0_m : float
        Outer scale [m]; ``np.inf`` gives Kolmogorov ``6.88 (r/r0)^(5/3)`` exactly.

    Returns
    -------
    ndarray or float
        D_phi [rad^2], same shape as ``r_m``.
    """
    _check_positive("r0_m", r0_m)
    _check_positive("L0_m", L0_m, allow_inf=True)
    r = np.abs(np.asarray(r_m, dtype=np.float64))
    if math.isinf(L0_m):
        out = 2.0 * _FRIED_K * (r / r0_m) ** (5.0 / 3.0)
    else:
        out = _vk_eval(r, r0_m, L0_m, covariance=False)
    return out if out.ndim else float(out)


def phase_covariance_von_karman(r_m, r0_m: float, L0_m: float):
    """Von Karman phase covariance B_phi(r) [rad^2] at 550 nm.

    ``B(r) = (L0/r0)^(5/3) Gamma(11/6) / (2^(5/6) pi^(8/3)) (24/5 Gamma(6/5))^(5/6)
    x^(5/6) K_{5/6}(x)``, ``x = 2 pi r / L0`` (Conan et al. 1995, eq. A5), finite at
    r = 0 where it equals :func:`phase_variance_von_karman`.  Vectorised: a numba power
    series for x <= 4 and scipy's ``kv`` beyond; ~10^7 separations take well under 1 s.

    Parameters
    ----------
    r_m : array_like
        Separation(s) [m], >= 0.
    r0_m : float
        Fried parameter at 550 nm [m].
    L0_m : float
        Outer scale [m], finite.

    Returns
    -------
    ndarray or float
        B_phi [rad^2], same shape as ``r_m``.
    """
    _check_positive("r0_m", r0_m)
    _check_positive("L0_m", L0_m)
    out = _vk_eval(r_m, r0_m, L0_m, covariance=True)
    return out if out.ndim else float(out)


def phase_variance_von_karman(r0_m: float, L0_m: float) -> float:
    """Von Karman phase variance [rad^2] at 550 nm (piston included, infinite aperture).

    ``sigma^2 = B(0) = Gamma(11/6) Gamma(5/6) / (2 pi^(8/3)) (24/5 Gamma(6/5))^(5/6)
    (L0/r0)^(5/3) = 0.0863 (L0/r0)^(5/3)`` (Conan et al. 1995; also the integral of
    :func:`von_karman_psd` over the plane, 2 pi c (3/5) (L0/r0)^(5/3)).
    """
    _check_positive("r0_m", r0_m)
    _check_positive("L0_m", L0_m)
    return _COV_COEFF * _XK0 * (L0_m / r0_m) ** (5.0 / 3.0)


def piston_removed_variance_von_karman(diameter_m: float, r0_m: float, L0_m: float,
                                       obstruction_m: float = 0.0) -> float:
    """Expected phase variance [rad^2, 550 nm] over an (annular) aperture, piston removed.

    ``sigma^2 = int Phi(k) (1 - |A(k)|^2) d^2k`` where ``A`` is the Fourier transform of
    the normalised aperture, ``A = [2 J1(pi D k)/(pi D k) - eps^2 2 J1(pi eps D k)/
    (pi eps D k)] / (1 - eps^2)`` (Noll 1976; Kolmogorov limit for a filled disk
    1.0299 (D/r0)^(5/3)).  Evaluated as a 1-D integral in log k with scipy ``quad``.

    Parameters
    ----------
    diameter_m, obstruction_m : float
        Outer and central-obstruction diameters [m].
    r0_m : float
        Fried parameter at 550 nm [m].
    L0_m : float
        Outer scale [m]; ``np.inf`` for Kolmogorov.
    """
    _check_positive("diameter_m", diameter_m)
    _check_positive("r0_m", r0_m)
    _check_positive("L0_m", L0_m, allow_inf=True)
    if not 0 <= obstruction_m < diameter_m:
        raise ConfigError(f"obstruction_m: must be in [0, diameter_m), got {obstruction_m!r}")
    e2 = (obstruction_m / diameter_m) ** 2
    # 1 - A(u) by the series of 2 J1(u)/u = sum_k (-1)^k (u/2)^(2k) / (k! (k+1)!) at
    # small u (no cancellation), with (1 - eps^(2k+2)) / (1 - eps^2) for the annulus.
    ks = np.arange(1, 9)
    series_c = -(-1.0) ** ks / (special.factorial(ks) * special.factorial(ks + 1)) \
        * (1.0 - e2 ** (ks + 1)) / (1.0 - e2)

    def one_minus_a(u):
        if u < 0.5:
            return float(np.sum(series_c * (0.25 * u * u) ** ks))
        eu = math.sqrt(e2) * u
        inner = 2.0 * special.j1(eu) / eu if eu > 0 else 1.0
        a = (2.0 * special.j1(u) / u - e2 * inner) / (1.0 - e2)
        return 1.0 - a

    def integrand(lnk):                      # k * 2 pi k Phi(k) (1 - A^2), dk = k dlnk
        k = math.exp(lnk)
        d = one_minus_a(math.pi * diameter_m * k)
        return 2.0 * math.pi * k * k * von_karman_psd(k, r0_m, L0_m) * d * (2.0 - d)

    # Low end: the integrand ~ k^(1/3) (Kolmogorov) or k^3 (von Karman): what lies
    # below 1e-18 / D is < 1e-6 of the total.  High end: |A|^2 ~ k^-3, so above kmax
    # = 1e3 / D the rest is the analytic tail of the plain spectrum,
    # 2 pi c r0^(-5/3) (3/5) (kmax^2 + 1/L0^2)^(-5/6), to a relative error ~1e-9.
    kmax = 1e3 / diameter_m
    edges = np.concatenate([np.log([1e-18 / diameter_m, 1e-2 / diameter_m]),
                            np.linspace(np.log(1e-2 / diameter_m), np.log(kmax), 200)[1:]])
    total = 0.0
    for lo, hi in itertools.pairwise(edges):
        total += integrate.quad(integrand, lo, hi, epsabs=0.0, epsrel=1e-10, limit=100)[0]
    tail = 2.0 * math.pi * VON_KARMAN_PSD_COEFF * r0_m ** (-5.0 / 3.0) * 0.6 \
        * (kmax ** 2 + L0_m ** -2.0) ** (-5.0 / 6.0)
    return total + tail


# ---- FFT phase screens ----------------------------------------------------------------

def _subharmonic_components(n_px: int, pixel_m: float, r0_m: float, L0_m: float):
    """Frequencies (fx, fy) [cycles/m] and powers P [rad^2] of the subharmonic cells.

    Level p = 1..SUBHARMONIC_LEVELS splits the central cell of the previous grid into 3x3
    cells of side df / 3^p (df = 1 / (n_px pixel_m)) and keeps the 8 outer ones (Lane et
    al. 1992).  Each cell's power is the PSD integrated over the cell (Gauss-Legendre),
    not the PSD at its centre, following Johansson & Gavel (1994)'s point that the
    PSD varies strongly across these cells.
    """
    df = 1.0 / (n_px * pixel_m)
    nodes, weights = np.polynomial.legendre.leggauss(_SUBHARMONIC_QUAD)
    fx, fy, power = [], [], []
    for p in range(1, SUBHARMONIC_LEVELS + 1):
        dfp = df / 3.0 ** p
        for m in (-1, 0, 1):
            for n in (-1, 0, 1):
                if m == 0 and n == 0:
                    continue
                qx = (m + 0.5 * nodes)[None, :] * dfp
                qy = (n + 0.5 * nodes)[:, None] * dfp
                w = np.outer(weights, weights) * 0.25 * dfp * dfp
                psd = von_karman_psd(np.hypot(qx, qy), r0_m, L0_m)
                fx.append(m * dfp)
                fy.append(n * dfp)
                power.append(float(np.sum(w * psd)))
    return np.array(fx), np.array(fy), np.array(power)


#: Alias orders summed explicitly on each side by :func:`_fft_grid_power` (``aliased``):
#: (2 M + 1)^2 = 25 shifted copies of the PSD, the rest by its integral (the tail).
ALIAS_ORDERS = 2

#: J = int_0^{2 pi} max(|cos t|, |sin t|)^(5/3) dt = 8 int_0^{pi/4} cos^(5/3) t dt: the
#: angular factor of the integral of |q|^(-11/3) outside a square (tail of the alias sum).
_SQUARE_TAIL_J = 8.0 * integrate.quad(lambda t: math.cos(t) ** (5.0 / 3.0), 0.0, math.pi / 4.0,
                                      epsabs=0.0, epsrel=1e-13)[0]


@njit(cache=True, fastmath=True)
def _folded_psd_kernel(fabs, inv_dx, inv_l0_sq, orders, tail, out):
    """``out[i, j] = sum_{|m|, |n| <= orders} (|(fabs[j] + m / dx, fabs[i] + n / dx)|^2
    + 1/L0^2)^(-11/6) + tail``: the von Karman spectrum's shape (without its coefficient)
    folded over the alias orders, on the non-negative frequencies ``fabs`` [cycles/m]
    (symmetric in i, j: the upper triangle is computed and mirrored)."""
    e = -11.0 / 6.0
    for i in range(fabs.size):
        for j in range(i, fabs.size):
            acc = 0.0
            for n in range(-orders, orders + 1):
                ky = fabs[i] + n * inv_dx
                for m in range(-orders, orders + 1):
                    kx = fabs[j] + m * inv_dx
                    acc += math.exp(e * math.log(kx * kx + ky * ky + inv_l0_sq))
            out[i, j] = acc + tail
            out[j, i] = acc + tail


_FOLDED_CACHE: dict = {}


def _folded_psd_shape(n_px: int, pixel_m: float, L0_m: float, orders: int) -> np.ndarray:
    """The folded shape ``sum_m (|k + m/dx|^2 + 1/L0^2)^(-11/6)`` on the FFT grid (numpy
    order), computed on the (n/2 + 1)^2 non-negative frequencies and mirrored (the fold is
    even in k_x and k_y), read-only; the last two grids are kept (all layers of an
    atmosphere share one: a 2048^2 grid takes ~1 s)."""
    key = (int(n_px), float(pixel_m), float(L0_m), int(orders))
    hit = _FOLDED_CACHE.get(key)
    if hit is not None:
        return hit
    fabs = np.arange(n_px // 2 + 1) / (n_px * pixel_m)
    inv_dx = 1.0 / pixel_m
    # Orders beyond the (2M+1)^2 square: the sum of |q|^(-11/3) over the lattice points
    # outside it ~ dx^2 x its integral outside the square of half-width (M + 1/2)/dx,
    # dx^2 (3/5) ((M + 1/2)/dx)^(-5/3) J (1/L0 negligible there; the offset k inside the
    # cell changes it at second order only).
    tail = pixel_m ** 2 * 0.6 * ((orders + 0.5) * inv_dx) ** (-5.0 / 3.0) * _SQUARE_TAIL_J
    inv_l0_sq = 0.0 if math.isinf(L0_m) else L0_m ** -2.0
    quarter = np.empty((fabs.size, fabs.size))
    _folded_psd_kernel(fabs, inv_dx, inv_l0_sq, int(orders), tail, quarter)
    j = np.arange(n_px)
    idx = np.minimum(j, n_px - j)
    full = quarter[np.ix_(idx, idx)]
    full.setflags(write=False)
    if len(_FOLDED_CACHE) >= 2:
        _FOLDED_CACHE.pop(next(iter(_FOLDED_CACHE)))
    _FOLDED_CACHE[key] = full
    return full


def _fft_grid_power(n_px: int, pixel_m: float, r0_m: float, L0_m: float,
                    aliased: bool = True, orders: int = ALIAS_ORDERS) -> np.ndarray:
    """Power [rad^2] of each FFT-grid Fourier mode (numpy FFT order), zero at k = 0.

    ``aliased=False``: ``P_k = Phi(k) df^2`` (McGlamery 1976), the band-limited field, no
    power beyond the pixel Nyquist frequency.  ``aliased=True`` (default): the spectrum of
    the continuous von Karman field *point-sampled* at the pixels, ``P_k = df^2
    sum_{m, n} Phi(k + (m, n)/dx)``, every alias order folded onto the grid (``orders``
    on each side explicitly, the rest by the integral of the Kolmogorov tail): then
    ``sum_k P_k cos(2 pi k.r)`` at integer-pixel lags r is the Riemann sum over the
    Nyquist cell of the folded spectrum, i.e. the continuous covariance at r up to the
    grid's low-frequency discretisation and the piston (the k = 0 cell, folded orders
    included, is dropped: a constant).  Truncation error of the alias sum at the default
    2 orders plus tail, against 40 explicit orders (tests/test_atmosphere.py): at most
    3.4e-3 of a mode's aliased power (2.7e-3 of its total power, at the Nyquist corner),
    2e-6 (L0 = 25 m) to 3e-6 (Kolmogorov) of the total aliased power.
    """
    df = 1.0 / (n_px * pixel_m)
    if aliased:
        power = (VON_KARMAN_PSD_COEFF * r0_m ** (-5.0 / 3.0) * df * df) \
            * _folded_psd_shape(n_px, pixel_m, L0_m, orders)
    else:
        f = np.fft.fftfreq(n_px, d=pixel_m)
        k = np.hypot(f[None, :], f[:, None])
        k[0, 0] = 1.0                              # placeholder, zeroed below
        power = von_karman_psd(k, r0_m, L0_m) * df * df
    power[0, 0] = 0.0
    return power


def fft_phase_screen(n_px: int, pixel_m: float, r0_m: float, L0_m: float,
                     rng: np.random.Generator, subharmonics: bool = True,
                     aliased: bool = True) -> np.ndarray:
    """Random von Karman phase screen [rad at 550 nm] by the FFT method.

    ``phi(x) = Re sum_k c_k sqrt(P_k) exp(2 pi i k.x)`` with ``c_k`` independent complex
    Gaussians (E|c|^2 = 2) and ``P_k`` the power of :func:`_fft_grid_power` on the
    n_px x n_px FFT grid, ``df = 1 / (n_px pixel_m)``, k = 0 excluded (McGlamery 1976), so
    that the covariance is ``sum_k P_k cos(2 pi k.r)``.  With ``aliased=True`` (default)
    ``P_k`` is the von Karman PSD folded over the alias orders, the spectrum of the
    continuous field point-sampled at the pixels: the covariance at integer-pixel lags is
    then that of von Karman (no deficit at 1-3 px); ``aliased=False`` gives the
    band-limited ``P_k = Phi(k) df^2``, which lacks all power beyond the Nyquist
    frequency (structure function 2 % low at 2.7 px, more at 1 px).  The FFT part is
    periodic and lacks the power at |k| < df / 2; ``subharmonics=True`` adds 3 levels of
    3x3 subharmonics (Lane et al. 1992, cell powers integrated as advocated by Johansson
    & Gavel 1994; not folded: their alias orders only add a near-constant) and removes
    their mean, which restores the large-scale structure function of screens not >> L0
    (the result is then no longer periodic).

    Parameters
    ----------
    n_px : int
        Screen size [pixels] on a side.
    pixel_m : float
        Pixel size [m].
    r0_m : float
        Fried parameter at 550 nm [m].
    L0_m : float
        Outer scale [m] (``np.inf`` allowed: Kolmogorov).
    rng : numpy.random.Generator
        Source of randomness (the only one).
    subharmonics : bool
        Add the low-frequency subharmonics.
    aliased : bool
        Fold the PSD over the alias orders (the point-sampled field).

    Returns
    -------
    ndarray, (n_px, n_px) float64
        Phase [rad] at 550 nm; pixel centres follow :func:`pixel_coordinates`.
    """
    if int(n_px) != n_px or n_px < 2:
        raise ConfigError(f"n_px: must be an integer >= 2, got {n_px!r}")
    n_px = int(n_px)
    _check_positive("pixel_m", pixel_m)
    _check_positive("r0_m", r0_m)
    _check_positive("L0_m", L0_m, allow_inf=True)
    amp = np.sqrt(_fft_grid_power(n_px, pixel_m, r0_m, L0_m, aliased=aliased))
    coeff = rng.standard_normal((n_px, n_px)) + 1j * rng.standard_normal((n_px, n_px))
    coeff *= amp
    phase = np.fft.fft2(coeff).real
    if subharmonics:
        fx, fy, power = _subharmonic_components(n_px, pixel_m, r0_m, L0_m)
        c = (rng.standard_normal(fx.size) + 1j * rng.standard_normal(fx.size)) * np.sqrt(power)
        x, _ = pixel_coordinates(n_px, pixel_m)
        coord = x[0]                            # same 1-D coordinate for rows and columns
        ey = np.exp(2j * np.pi * coord[:, None] * fy[None, :])    # (n, K), rows = y
        ex = np.exp(2j * np.pi * coord[:, None] * fx[None, :])    # (n, K), cols = x
        low = ((ey * c[None, :]) @ ex.T).real
        phase += low - low.mean()
    return phase


def bspline_shift_gain(f_cpm, pixel_m: float, shift_px: float) -> np.ndarray:
    """|H_u(f)| of a cubic B-spline interpolation at the fractional offset ``u`` [pixels]
    (the transfer of :class:`FrozenFlowAtmosphere`'s sub-pixel shift on a periodic
    sampled field, Unser, IEEE Signal Process. Mag. 16(6), 22 (1999)).

    ``H_u(f) = sum_{j=0..3} w_j(u) exp(2 pi i (j - 1) f dx) / B(f)`` with the cubic
    B-spline weights ``w_j`` of :func:`bspline_weights` and ``B(f) = (4 + 2 cos 2 pi f
    dx) / 6`` the transform of the sampled B-spline (the exact prefilter); ``|H_0| = 1``
    (integer shifts reproduce the samples), ``|H_{1/2}| = 0`` at the Nyquist frequency.
    """
    phi = 2.0 * np.pi * np.asarray(f_cpm, dtype=np.float64) * pixel_m
    w = bspline_weights(float(shift_px))
    num = sum(w[j] * np.exp(1j * (j - 1) * phi) for j in range(4))
    return np.abs(num) / ((4.0 + 2.0 * np.cos(phi)) / 6.0)


def fft_screen_structure_function(lag_m, n_px: int, pixel_m: float, r0_m: float,
                                  L0_m: float, subharmonics: bool = True,
                                  aliased: bool = True, shift_px=None) -> np.ndarray:
    """Expected structure function [rad^2] of :func:`fft_phase_screen` along x.

    The exact second moment of the discrete screen model (not of the continuum):
    ``D(r) = 2 sum_k P_k (1 - cos(2 pi k_x r))`` over the FFT grid (``P_k`` of
    :func:`_fft_grid_power` with ``aliased`` as the screen's) and, if enabled, the
    subharmonic cells.  ``shift_px = (u_x, u_y)``: the same screen seen through the
    frozen-flow cubic B-spline interpolation at the fractional shifts u_x, u_y [pixels],
    ``P_k |H_ux(k_x)|^2 |H_uy(k_y)|^2`` (:func:`bspline_shift_gain`; periodic screens
    only, lags a whole number of pixels).  With ``aliased=True`` and integer lags it is the
    point-sampled von Karman D up to the grid's low-frequency deficit.  Used to quantify
    the FFT method's deficit against :func:`structure_function_von_karman` and to test
    the synthesis statistically.
    """
    lag = np.atleast_1d(np.asarray(lag_m, dtype=np.float64))
    power = _fft_grid_power(n_px, pixel_m, r0_m, L0_m, aliased=aliased)
    f = np.fft.fftfreq(n_px, d=pixel_m)
    if shift_px is not None:
        if subharmonics:
            raise ValueError("shift_px: the interpolated model is for periodic screens "
                             "(subharmonics=False)")
        ux, uy = shift_px
        power = power * (bspline_shift_gain(f, pixel_m, ux) ** 2)[None, :] \
            * (bspline_shift_gain(f, pixel_m, uy) ** 2)[:, None]
    pk = power.sum(axis=0)                       # marginal over k_y, indexed by k_x
    out = 2.0 * (pk[None, :] * (1.0 - np.cos(2.0 * np.pi * f[None, :] * lag[:, None]))).sum(1)
    if subharmonics:
        fx, _, p = _subharmonic_components(n_px, pixel_m, r0_m, L0_m)
        out += 2.0 * (p[None, :] * (1.0 - np.cos(2.0 * np.pi * fx[None, :] * lag[:, None]))
                      ).sum(1)
    return out.reshape(np.shape(lag_m))


# ---- frozen-flow multi-layer atmosphere ------------------------------------------------

#: OPD [m] per radian of phase at the r0 reference wavelength (550 nm).
OPD_PER_RAD_M = R0_REFERENCE_WAVELENGTH_M / (2.0 * np.pi)

#: Pixels of screen kept around the pupil window in a :class:`PupilWindow`'s copy (the
#: fastest default layer, 40 m/s at 4 kHz on 37 mm pixels, moves 0.27 px per step: a
#: new copy every ~100 steps).
WINDOW_MARGIN_PX = 64


#: Identifier of the screen model (synthesis and sub-pixel interpolation); part of the
#: cached screens' and the sweep jobs' keys (caosweep.engine.screens.SCREENS_VERSION 2).
SCREEN_MODEL = "von-karman-point-sampled+cubic-bspline"

#: Extra padding [pixels] of the stored coefficient screens beyond ``screen_px +
#: pupil_px``: the 4 taps of the cubic B-spline reach one pixel before and two after.
_PAD_EXTRA = 3


def bspline_weights(u: float) -> np.ndarray:
    """Cubic B-spline weights ``w_0..w_3`` at the fractional offset ``u`` in [0, 1): the
    value at ``i + u`` is ``sum_j w_j c[i - 1 + j]`` (Unser 1999), ``w_0 = (1 - u)^3 / 6,
    w_1 = (4 - 6 u^2 + 3 u^3) / 6, w_2 = (1 + 3 u + 3 u^2 - 3 u^3) / 6, w_3 = u^3 / 6``."""
    u = float(u)
    v = 1.0 - u
    return np.array([v * v * v / 6.0, (4.0 - 6.0 * u * u + 3.0 * u * u * u) / 6.0,
                     (1.0 + 3.0 * u + 3.0 * u * u - 3.0 * u * u * u) / 6.0, u * u * u / 6.0])


@njit(cache=True, inline="always")
def _bspline_w4(u):
    """:func:`bspline_weights` as a tuple (numba)."""
    v = 1.0 - u
    u2 = u * u
    u3 = u2 * u
    return (v * v * v / 6.0, (4.0 - 6.0 * u2 + 3.0 * u3) / 6.0,
            (1.0 + 3.0 * u + 3.0 * u2 - 3.0 * u3) / 6.0, u3 / 6.0)


def bspline_prefilter(screen: np.ndarray) -> np.ndarray:
    """Periodic cubic B-spline coefficients (float64) of the sampled periodic 2-D
    ``screen``: its DFT divided by that of the sampled cubic B-spline, ``B(f) = (4 + 2 cos
    2 pi f dx) / 6`` per axis (exact inverse of the [1, 4, 1] / 6 convolution; Unser
    1999), so the spline through the coefficients interpolates the samples."""
    s = np.asarray(screen, dtype=np.float64)
    by = (4.0 + 2.0 * np.cos(2.0 * np.pi * np.fft.fftfreq(s.shape[0]))) / 6.0
    bx = (4.0 + 2.0 * np.cos(2.0 * np.pi * np.fft.rfftfreq(s.shape[1]))) / 6.0
    return np.fft.irfft2(np.fft.rfft2(s) / (by[:, None] * bx[None, :]), s=s.shape)


@njit(cache=True, fastmath={"contract"})
def _frozen_flow_kernel(coeffs, iy, ix, fy, fx, out):
    """Sum over layers of the cubic-B-spline interpolated (n, n) window (numba).

    ``out[r, c] = sum_l sum_{a, b = 0..3} wy_a wx_b C[iy + r + a, ix + c + b]`` on the
    periodically padded coefficient screens ``C`` (float32, promoted to float64; padded
    index p holds coefficient p - 1, so no index wraps), ``w`` the weights of
    :func:`bspline_weights` at the fractions (fy, fx).  Each screen row is interpolated
    along x once (a ring of 4 rows) and reused for the four output rows it feeds.
    """
    n = out.shape[0]
    for r in range(n):
        for c in range(n):
            out[r, c] = 0.0
    ring = np.empty((4, n), dtype=np.float64)
    for layer in range(coeffs.shape[0]):
        s = coeffs[layer]
        wx0, wx1, wx2, wx3 = _bspline_w4(fx[layer])
        wy0, wy1, wy2, wy3 = _bspline_w4(fy[layer])
        y0 = iy[layer]
        x0 = ix[layer]
        for r in range(-3, n):
            row = s[y0 + r + 3]
            h = ring[(r + 3) & 3]
            for c in range(n):
                h[c] = (wx0 * row[x0 + c] + wx1 * row[x0 + c + 1] + wx2 * row[x0 + c + 2]
                        + wx3 * row[x0 + c + 3])
            if r < 0:
                continue
            h0 = ring[r & 3]
            h1 = ring[(r + 1) & 3]
            h2 = ring[(r + 2) & 3]
            o = out[r]
            for c in range(n):
                o[c] += wy0 * h0[c] + wy1 * h1[c] + wy2 * h2[c] + wy3 * h[c]


def pupil_runs(mask: np.ndarray) -> np.ndarray:
    """The True pixels of a 2-D ``mask`` as row runs, ``(n_runs, 4)`` int64 rows of
    ``(row, first column, last column + 1, offset)``, in row-major order: run ``q`` is
    ``mask[row, c0:c1]`` and lands at ``offset:offset + c1 - c0`` of the 1-D
    ``array[mask]`` order (the input of :func:`_frozen_flow_pupil_kernel`)."""
    m = np.asarray(mask, dtype=bool)
    edges = np.diff(np.pad(m.astype(np.int8), ((0, 0), (1, 1))), axis=1)
    r0, c0 = np.nonzero(edges == 1)
    r1, c1 = np.nonzero(edges == -1)
    assert np.array_equal(r0, r1)
    offset = np.cumsum(c1 - c0) - (c1 - c0)
    runs = np.stack([r0, c0, c1, offset], axis=1).astype(np.int64)
    runs.setflags(write=False)
    return runs


#: Rows ahead of the current one that :func:`_frozen_flow_pupil_kernel` prefetches
#: (1 to 8 measured equal to within 10 %; 4 chosen).
PREFETCH_ROWS = 4


@njit(cache=True, fastmath={"contract"})
def _frozen_flow_pupil_kernel(src, y0, x0, fy, fx, runs, out):
    """:func:`_frozen_flow_kernel` at the pixels of the row ``runs`` only
    (:func:`pupil_runs`), written in ``array[mask]`` order to the 1-D ``out``.

    ``src`` holds the (padded) float32 coefficient screens or a copy of a region of each
    (:class:`PupilWindow`); layer ``l``'s window starts at ``src[l, y0[l], x0[l]]``.
    Same cubic B-spline formula, factored the other way round (each screen column blended
    over its four rows, then the columns): equal up to rounding.  The layers are the
    outer loop (each layer's rows are then read as one ascending stream, which the
    hardware prefetcher follows; each output pixel still sums its layers in order, so the
    result does not depend on the loop order), and the row :data:`PREFETCH_ROWS` beyond
    the last tap row is prefetched (in the loop, whose other kernels evict the screens
    between two steps, the reads of each new row otherwise wait for memory).  Flat
    unsigned indices, so the run loops vectorise (numba's negative-index wrap-around does
    not)."""
    width = src.shape[2]
    uw = uint64(width)
    tmp = np.empty(width)
    for i in range(out.size):
        out[i] = 0.0
    for layer in range(src.shape[0]):
        s = src[layer].ravel()
        wx0, wx1, wx2, wx3 = _bspline_w4(fx[layer])
        wy0, wy1, wy2, wy3 = _bspline_w4(fy[layer])
        base = y0[layer] * width + x0[layer]
        for q in range(runs.shape[0]):
            c0 = runs[q, 1]
            n_px = uint64(runs[q, 2] - c0)
            o = uint64(runs[q, 3])
            b0 = uint64(base + runs[q, 0] * width + c0)
            b1 = b0 + uw
            b2 = b1 + uw
            b3 = b2 + uw
            ahead = b3 + uint64(PREFETCH_ROWS * width)
            if ahead + n_px + uint64(3) < uint64(s.size):
                for m in range(uint64(0), n_px + uint64(19), uint64(16)):
                    prefetch(s, ahead + m)           # 16 float32 per 64-byte line
            for c in range(n_px + uint64(3)):
                tmp[c] = (wy0 * np.float64(s[b0 + c]) + wy1 * np.float64(s[b1 + c])
                          + wy2 * np.float64(s[b2 + c]) + wy3 * np.float64(s[b3 + c]))
            for c in range(n_px):
                out[o + c] += (wx0 * tmp[c] + wx1 * tmp[c + uint64(1)]
                               + wx2 * tmp[c + uint64(2)] + wx3 * tmp[c + uint64(3)])


@njit(cache=True)
def _refresh_windows(screens, iy, ix, span, window, origin):
    """Make ``window[l]`` (a copy of ``screens[l, y:y + h, x:x + w]`` with
    ``(y, x) = origin[l]``) contain the ``span x span`` block at ``(iy[l], ix[l])`` of
    every layer: a layer whose block has left its copy is copied again, centred on the
    block (clipped to the screen)."""
    h, w = window.shape[1], window.shape[2]
    for layer in range(screens.shape[0]):
        y, x = origin[layer, 0], origin[layer, 1]
        if (y >= 0 and y <= iy[layer] and iy[layer] + span <= y + h
                and x <= ix[layer] and ix[layer] + span <= x + w):
            continue
        y = min(max(iy[layer] - (h - span) // 2, 0), screens.shape[1] - h)
        x = min(max(ix[layer] - (w - span) // 2, 0), screens.shape[2] - w)
        for a in range(h):
            for b in range(w):
                window[layer, a, b] = screens[layer, y + a, x + b]
        origin[layer, 0] = y
        origin[layer, 1] = x


def _pad_periodic(screen: np.ndarray, out: np.ndarray, offset: int = 1) -> None:
    """Write the periodic extension of the (N, N) ``screen`` into the (M, M) ``out``,
    M >= N: ``out[i, j] = screen[(i - offset) mod N, (j - offset) mod N]``."""
    idx = (np.arange(out.shape[0]) - offset) % screen.shape[0]
    out[...] = screen[np.ix_(idx, idx)]


def _padded_coefficients(screen_opd_m: np.ndarray, pupil_px: int, out: np.ndarray) -> None:
    """The cubic B-spline coefficients of one periodic (N, N) OPD screen [m], rounded to
    float32, periodically padded into ``out`` (N + pupil_px + 3 square; index p holds
    coefficient p - 1)."""
    _pad_periodic(bspline_prefilter(screen_opd_m).astype(np.float32), out)


@dataclass(frozen=True)
class FrozenFlowAtmosphere:
    """Multi-layer frozen-flow (Taylor 1938) turbulence seen on axis through the pupil.

    Each layer ``l`` is a periodic OPD screen ``S_l`` [m] (``screen_px`` on a side at the
    pupil pixel scale) translating with velocity ``v_l``: the OPD at pupil pixel ``x`` and
    time ``t`` is ``sum_l S_l(x - v_l t)``.  The pattern moves *towards* the wind
    direction: direction 0 deg is +x (increasing column index), 90 deg is +y (increasing
    row index, the ``y`` of :func:`pixel_coordinates`).  The pupil window sits at the
    screen origin (rows/columns 0..pupil_px-1) at t = 0.  For an on-axis star the
    altitude does not change the phase, so ``altitude_m`` is carried only as metadata.

    Sub-pixel positions are interpolated by the cardinal cubic B-spline through the
    samples (Unser 1999): the screens are stored as their periodic B-spline coefficients
    (:func:`bspline_prefilter`, once), evaluated with 4 x 4 taps; integer shifts give the
    samples back (to float32 rounding).

    Build with :func:`make_atmosphere` or :meth:`from_screens`; arrays are read-only.

    Attributes
    ----------
    coeffs_padded_opd_m : (n_layers, N + pupil_px + 3, N + pupil_px + 3) float32
        Cubic B-spline coefficients [m] of the layer OPD screens, periodically extended
        (index p holds coefficient p - 1) so a window's taps never wrap.
    screen_px, pupil_px : int
        Periodic screen size N and window size [pixels].
    pixel_m : float
        Pixel size [m].
    velocity_mps : (n_layers, 2) float64
        (v_x, v_y) per layer [m/s].
    r0_m, L0_m : float
        Total Fried parameter at 550 nm and outer scale [m].
    layer_weights : tuple of float
        Fraction of the phase variance (Cn2 dh) in each layer, summing to 1.
    altitude_m : tuple of float
        Layer altitudes [m] (metadata; unused on axis).
    """

    coeffs_padded_opd_m: np.ndarray
    screen_px: int
    pupil_px: int
    pixel_m: float
    velocity_mps: np.ndarray
    r0_m: float
    L0_m: float
    layer_weights: tuple[float, ...]
    altitude_m: tuple[float, ...]

    @classmethod
    def from_screens(cls, screens_opd_m: np.ndarray, pupil_px: int, pixel_m: float,
                     velocity_mps, r0_m: float = float("nan"), L0_m: float = float("nan"),
                     layer_weights=None, altitude_m=None) -> FrozenFlowAtmosphere:
        """Wrap periodic (n_layers, N, N) OPD screens [m] (their B-spline coefficients,
        float32, padded).

        ``velocity_mps`` is (n_layers, 2) of (v_x, v_y) [m/s].
        """
        s = np.asarray(screens_opd_m)
        if s.ndim == 2:
            s = s[None]
        if s.ndim != 3 or s.shape[1] != s.shape[2]:
            raise ConfigError(f"screens_opd_m: must be (n_layers, N, N), got {s.shape}")
        n_layers, n = s.shape[0], s.shape[1]
        if int(pupil_px) != pupil_px or not 1 <= pupil_px <= n:
            raise ConfigError(f"pupil_px: must be an integer in [1, screen_px = {n}], "
                              f"got {pupil_px!r}")
        pupil_px = int(pupil_px)
        _check_positive("pixel_m", pixel_m)
        vel = np.array(velocity_mps, dtype=np.float64).reshape(n_layers, 2)
        if not np.all(np.isfinite(vel)):
            raise ConfigError("velocity_mps: must be finite")
        side = n + pupil_px + _PAD_EXTRA
        padded = np.empty((n_layers, side, side), dtype=np.float32)
        for i in range(n_layers):
            _padded_coefficients(s[i], pupil_px, padded[i])
        padded.setflags(write=False)
        vel.setflags(write=False)
        weights = (tuple(layer_weights) if layer_weights is not None
                   else (1.0 / n_layers,) * n_layers)
        alt = tuple(altitude_m) if altitude_m is not None else (0.0,) * n_layers
        return cls(coeffs_padded_opd_m=padded, screen_px=n, pupil_px=pupil_px,
                   pixel_m=float(pixel_m), velocity_mps=vel, r0_m=float(r0_m),
                   L0_m=float(L0_m), layer_weights=weights, altitude_m=alt)

    @property
    def n_layers(self) -> int:
        return self.coeffs_padded_opd_m.shape[0]

    @property
    def screens_opd_m(self) -> np.ndarray:
        """The periodic (n_layers, N, N) float64 OPD screens [m]: the samples of the
        spline, ``(c[i-1] + 4 c[i] + c[i+1]) / 6`` per axis from the stored float32
        coefficients (a new array; equal to the drawn screens to float32 rounding)."""
        n = self.screen_px
        out = np.empty((self.n_layers, n, n))
        for i, c in enumerate(self.coeffs_padded_opd_m):
            c = c[:n + 2, :n + 2].astype(np.float64)
            rows = (c[:-2] + 4.0 * c[1:-1] + c[2:]) / 6.0
            out[i] = (rows[:, :-2] + 4.0 * rows[:, 1:-1] + rows[:, 2:]) / 6.0
        return out

    @property
    def layer_r0_m(self) -> tuple[float, ...]:
        """Per-layer Fried parameters r0_l = r0 w_l^(-3/5) [m] (inf for empty layers);
        r0^(-5/3) = sum_l r0_l^(-5/3)."""
        return tuple(self.r0_m * w ** -0.6 if w > 0 else math.inf for w in self.layer_weights)

    def repeat_time_s(self) -> tuple[float, ...]:
        """Time [s] after which layer l has moved one screen length, N pixel_m / |v_l|
        (the exact repeat time for axis-aligned wind; inf for a static layer)."""
        sp = np.hypot(self.velocity_mps[:, 0], self.velocity_mps[:, 1])
        length = self.screen_px * self.pixel_m
        return tuple(float(length / v) if v > 0 else math.inf for v in sp)

    def layer_offsets_px(self, t_s: float) -> np.ndarray:
        """Displacement of each layer's pattern at time ``t_s`` [pixels], (n_layers, 2)
        as (shift_x, shift_y) = v t / pixel_m (not wrapped)."""
        return self.velocity_mps * (float(t_s) / self.pixel_m)

    def _sampling(self, t_s: float):
        """Integer start (iy, ix) in [0, N) and fractions (fy, fx) in [0, 1) of the
        window's sampling position, -v t / pixel_m modulo N."""
        n = self.screen_px
        pos = np.mod(-self.layer_offsets_px(t_s), n)          # (n_layers, 2): x, y
        start = np.floor(pos)
        frac = pos - start
        start = start.astype(np.int64) % n
        return (np.ascontiguousarray(start[:, 1]), np.ascontiguousarray(start[:, 0]),
                np.ascontiguousarray(frac[:, 1]), np.ascontiguousarray(frac[:, 0]))

    def opd_m(self, t_s: float, out: np.ndarray | None = None) -> np.ndarray:
        """Summed OPD [m] through the (pupil_px, pupil_px) window at time ``t_s`` [s].

        Layer l is sampled at ``x - v_l t`` with cubic B-spline interpolation and periodic
        wrap-around (numba kernel; :meth:`opd_m_reference` is the numpy reference).
        ``out``, if given, must be a C-contiguous (pupil_px, pupil_px) float64 array and
        is filled and returned.
        """
        n = self.pupil_px
        if out is None:
            out = np.empty((n, n), dtype=np.float64)
        elif out.shape != (n, n) or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise ValueError(f"out: must be a C-contiguous ({n}, {n}) float64 array")
        iy, ix, fy, fx = self._sampling(t_s)
        _frozen_flow_kernel(self.coeffs_padded_opd_m, iy, ix, fy, fx, out)
        return out

    def opd_pupil_m(self, t_s: float, runs: np.ndarray,
                    out: np.ndarray | None = None) -> np.ndarray:
        """``opd_m(t_s)[mask]`` [m] computed at the pupil pixels only, for the row runs
        ``runs = pupil_runs(mask)`` of a (pupil_px, pupil_px) mask (~1.3x faster than the
        full window plus the mask gather).  ``out``, if given, must be a 1-D float64 array
        of ``mask.sum()`` elements and is filled and returned."""
        runs = np.asarray(runs)
        if runs.ndim != 2 or runs.shape[1] != 4 or runs.dtype != np.int64:
            raise ValueError("runs: must be the (n_runs, 4) int64 array of pupil_runs(mask)")
        n_px = int(runs[-1, 3] + runs[-1, 2] - runs[-1, 1]) if len(runs) else 0
        if len(runs) and not (runs[:, 0].min() >= 0 and runs[:, 0].max() < self.pupil_px
                              and runs[:, 1].min() >= 0
                              and runs[:, 2].max() <= self.pupil_px):
            raise ValueError(f"runs: outside the ({self.pupil_px}, {self.pupil_px}) window")
        if out is None:
            out = np.empty(n_px)
        elif out.shape != (n_px,) or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise ValueError(f"out: must be a C-contiguous ({n_px},) float64 array")
        iy, ix, fy, fx = self._sampling(t_s)
        _frozen_flow_pupil_kernel(self.coeffs_padded_opd_m, iy, ix, fy, fx, runs, out)
        return out

    def pupil_window(self, mask: np.ndarray, margin_px: int = WINDOW_MARGIN_PX
                     ) -> PupilWindow:
        """A :class:`PupilWindow` of this atmosphere for the pupil ``mask``."""
        return PupilWindow(self, mask, margin_px)

    def opd_m_reference(self, t_s: float) -> np.ndarray:
        """Plain numpy reference of :meth:`opd_m` (modulo indexing on the unpadded
        coefficients, the 16 taps summed as shifted blocks)."""
        n, big = self.pupil_px, self.screen_px
        iy, ix, fy, fx = self._sampling(t_s)
        out = np.zeros((n, n))
        coeffs = self.coeffs_padded_opd_m[:, 1:big + 1, 1:big + 1]
        for layer in range(self.n_layers):
            rows = (iy[layer] - 1 + np.arange(n + 3)) % big
            cols = (ix[layer] - 1 + np.arange(n + 3)) % big
            sub = coeffs[layer][np.ix_(rows, cols)].astype(np.float64)
            wy, wx = bspline_weights(fy[layer]), bspline_weights(fx[layer])
            for a in range(4):
                for b in range(4):
                    out += wy[a] * wx[b] * sub[a:a + n, b:b + n]
        return out


class PupilWindow:
    """:meth:`FrozenFlowAtmosphere.opd_pupil_m` step after step, from a contiguous copy of
    the screens around the pupil window (the loop's atmosphere).

    The window ``(pupil_px + 3)^2`` of a layer is a block of rows 9 kB apart in its
    2267-pixel padded screen: each row is a new short stream for the hardware
    prefetcher, and in the loop, whose other work evicts the window from the caches
    between two steps, reading it cost ~2.5x its time in a hot cache.  This object keeps,
    per layer, a contiguous copy of the ``(pupil_px + 3 + margin_px)^2`` screen region
    around the window and copies it again once the window has moved out of it (every
    ~100 steps at the default winds).  The values are the screens' own, read by the same
    kernel: ``opd_m(t)`` equals ``atm.opd_pupil_m(t, pupil_runs(mask))`` bit for bit
    (tested).  Holds mutable scratch state: one per loop, not shared between threads.
    """

    def __init__(self, atmosphere: FrozenFlowAtmosphere, mask: np.ndarray,
                 margin_px: int = WINDOW_MARGIN_PX):
        n = atmosphere.pupil_px
        if np.shape(mask) != (n, n):
            raise ValueError(f"mask: must be ({n}, {n}), got {np.shape(mask)}")
        self.atmosphere = atmosphere
        self.runs = pupil_runs(mask)
        self.n_valid = int(np.count_nonzero(mask))
        self._span = n + _PAD_EXTRA
        side = min(n + _PAD_EXTRA + int(margin_px), atmosphere.coeffs_padded_opd_m.shape[1])
        self._window = np.empty((atmosphere.n_layers, side, side), dtype=np.float32)
        self._origin = np.full((atmosphere.n_layers, 2), -1, dtype=np.int64)

    def opd_m(self, t_s: float, out: np.ndarray | None = None) -> np.ndarray:
        """The OPD [m] at the pupil pixels at time ``t_s`` (``mask`` order), as
        :meth:`FrozenFlowAtmosphere.opd_pupil_m`; ``out`` as there."""
        if out is None:
            out = np.empty(self.n_valid)
        elif out.shape != (self.n_valid,) or out.dtype != np.float64 \
                or not out.flags.c_contiguous:
            raise ValueError(f"out: must be a C-contiguous ({self.n_valid},) float64 array")
        iy, ix, fy, fx = self.atmosphere._sampling(t_s)
        _refresh_windows(self.atmosphere.coeffs_padded_opd_m, iy, ix, self._span,
                         self._window, self._origin)
        _frozen_flow_pupil_kernel(self._window, iy - self._origin[:, 0],
                                  ix - self._origin[:, 1], fy, fx, self.runs, out)
        return out



def make_atmosphere(cfg: AtmosphereConfig, pupil_px: int, pixel_m: float,
                    rng: np.random.Generator) -> FrozenFlowAtmosphere:
    """Frozen-flow atmosphere of ``cfg`` (paper, Table 1) sampled at the pupil scale.

    Layer l is an independent periodic FFT screen (:func:`fft_phase_screen` without
    subharmonics, which would break periodicity, with its default point-sampled, aliased
    spectrum) of ``cfg.screen_px`` pixels with Fried
    parameter ``r0_l = r0 w_l^(-3/5)`` (w_l = ``cfg.layer_weights[l]``), i.e. a total-r0
    screen scaled by sqrt(w_l), so the sum has r0^(-5/3) = sum_l r0_l^(-5/3)
    (Roddier 1981, eq. 3.13).  It moves at ``wind_speed_mps[l] * wind_scale`` towards
    ``wind_direction_deg[l]`` (0 = +x, 90 = +y).  Stored as the OPD's [m] cubic B-spline
    coefficients in float32 (:class:`FrozenFlowAtmosphere`).  Layers are drawn in order
    from ``rng``.
    """
    if int(pupil_px) != pupil_px or pupil_px < 1:
        raise ConfigError(f"pupil_px: must be a positive integer, got {pupil_px!r}")
    if cfg.screen_px < pupil_px:
        raise ConfigError(f"atmosphere.screen_px: must be >= the pupil size {pupil_px} px, "
                          f"got {cfg.screen_px}")
    _check_positive("pixel_m", pixel_m)
    n, pupil_px = int(cfg.screen_px), int(pupil_px)
    weights = cfg.layer_weights
    side = n + pupil_px + _PAD_EXTRA
    padded = np.empty((len(weights), side, side), dtype=np.float32)
    for i, w in enumerate(weights):
        phase = fft_phase_screen(n, pixel_m, cfg.r0_m, cfg.L0_m, rng, subharmonics=False)
        _padded_coefficients(phase * (math.sqrt(w) * OPD_PER_RAD_M), pupil_px, padded[i])
    return atmosphere_from_padded_screens(cfg, padded, pupil_px, pixel_m)


def atmosphere_from_padded_screens(cfg: AtmosphereConfig, padded: np.ndarray, pupil_px: int,
                                   pixel_m: float) -> FrozenFlowAtmosphere:
    """The frozen-flow atmosphere of ``cfg`` on already drawn, periodically padded
    float32 B-spline coefficient screens ``(n_layers, screen_px + pupil_px + 3, same)``
    (as built by :func:`make_atmosphere`; used to reload cached screens)."""
    n, pupil_px = int(cfg.screen_px), int(pupil_px)
    side = n + pupil_px + _PAD_EXTRA
    expected = (len(cfg.layer_weights), side, side)
    if padded.shape != expected or padded.dtype != np.float32:
        raise ValueError(f"screens: expected float32 {expected}, got {padded.dtype} "
                         f"{padded.shape}")
    padded.setflags(write=False)
    weights = cfg.layer_weights
    theta = np.deg2rad(np.asarray(cfg.wind_direction_deg, dtype=np.float64))
    speed = np.asarray(cfg.wind_speed_mps, dtype=np.float64) * cfg.wind_scale
    vel = np.stack([speed * np.cos(theta), speed * np.sin(theta)], axis=1)
    vel.setflags(write=False)
    return FrozenFlowAtmosphere(
        coeffs_padded_opd_m=padded, screen_px=n, pupil_px=pupil_px, pixel_m=float(pixel_m),
        velocity_mps=vel, r0_m=float(cfg.r0_m), L0_m=float(cfg.L0_m),
        layer_weights=tuple(weights), altitude_m=tuple(float(a) for a in cfg.altitude_m))
