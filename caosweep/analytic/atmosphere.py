"""Von Karman turbulence in the spatial-frequency domain, frozen-flow layers and the
control regions of the two DMs (analytic tier, docs/ANALYTIC.md).

All PSDs are of the optical path difference (OPD): ``W(f)`` [m^2 m^2] on spatial
frequencies ``f`` [cycles/m], so that ``int W d^2f`` is an OPD variance [m^2] (independent
of wavelength).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import integrate, special

from caosweep.config import R0_REFERENCE_WAVELENGTH_M, SystemConfig

#: Coefficient of the Kolmogorov / von Karman phase PSD,
#: ``Phi(f) = 0.0229 r0^(-5/3) (f^2 + 1/L0^2)^(-11/6)`` [rad^2 m^2] (Noll 1976; Roddier
#: 1981, Prog. Optics 19, 281: ``0.023``; exact ``(24/5 Gamma(6/5))^(5/6) Gamma(11/6)^2
#: / (2 pi^(11/3))``).
VK_COEFF = (24.0 / 5.0 * math.gamma(6.0 / 5.0)) ** (5.0 / 6.0) \
    * math.gamma(11.0 / 6.0) ** 2 / (2.0 * math.pi ** (11.0 / 3.0))


def von_karman_psd(f_cpm, r0_m: float, L0_m: float) -> np.ndarray:
    """OPD PSD of von Karman turbulence [m^2 m^2] at spatial frequency ``|f|`` [cycles/m].

    ``W(f) = VK_COEFF r0^(-5/3) (f^2 + L0^-2)^(-11/6) (lambda0 / 2 pi)^2`` with ``r0_m``
    the Fried parameter at ``lambda0`` = 550 nm (the phase PSD of Roddier 1981 converted to
    OPD, which does not depend on wavelength since r0 ~ lambda^(6/5)).  ``L0_m = inf``
    gives Kolmogorov.
    """
    f2 = np.asarray(f_cpm, dtype=float) ** 2
    a2 = 0.0 if math.isinf(L0_m) else 1.0 / L0_m ** 2
    scale = VK_COEFF * r0_m ** (-5.0 / 3.0) * (R0_REFERENCE_WAVELENGTH_M / (2 * math.pi)) ** 2
    with np.errstate(divide="ignore"):
        return scale * (f2 + a2) ** (-11.0 / 6.0)


def layer_velocities(cfg: SystemConfig) -> np.ndarray:
    """Wind velocity of each layer [m/s], shape (n_layers, 2) as (vx, vy): speed times
    ``wind_scale``, direction 0 deg = +x (columns), 90 deg = +y (rows), as the phase
    screens (``optics.atmosphere``)."""
    a = cfg.atmosphere
    speed = np.asarray(a.wind_speed_mps, dtype=float) * a.wind_scale
    th = np.deg2rad(np.asarray(a.wind_direction_deg, dtype=float))
    return np.stack([speed * np.cos(th), speed * np.sin(th)], axis=1)


def layer_weights(cfg: SystemConfig) -> np.ndarray:
    """Share of the turbulence (Cn2 dh) of each layer, summing to 1: layer l has PSD
    ``w_l W(f)`` (r0^(-5/3) adds over layers)."""
    return np.asarray(cfg.atmosphere.layer_weights, dtype=float)


def piston_filter(f_cpm, diameter_m: float, obstruction_m: float = 0.0) -> np.ndarray:
    """``|FT(A)(f)|^2 / S^2`` for an annular pupil (Airy pattern of the annulus): the power
    fraction of a wave of frequency f that is piston over the pupil (Sasiela 1994).
    ``1 - piston_filter`` removes the piston from a PSD."""
    f = np.abs(np.asarray(f_cpm, dtype=float))
    eps = obstruction_m / diameter_m

    def airy(x):
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(x == 0, 1.0, 2 * special.j1(np.pi * x) / (np.pi * np.where(
                x == 0, 1.0, x)))

    amp = (airy(f * diameter_m) - eps ** 2 * airy(f * diameter_m * eps)) / (1 - eps ** 2)
    return amp ** 2


def piston_removed_variance(r0_m: float, L0_m: float, diameter_m: float,
                            obstruction_m: float = 0.0, f_max_cpm: float = np.inf) -> float:
    """Piston-removed OPD variance of von Karman turbulence over the pupil [m^2]:
    ``int_0^fmax W(f) (1 - piston_filter(f)) 2 pi f df`` (the uncorrected WFE^2 that the
    physical path reports as ``wfe_turbulence_nm``).  ``f_max_cpm``: upper limit (the
    pupil sampling's Nyquist frequency to match a sampled screen)."""
    def integrand(f):
        return von_karman_psd(f, r0_m, L0_m) * (1 - piston_filter(f, diameter_m,
                                                                   obstruction_m)) * 2 * np.pi * f
    edges = [0.0, 0.5 / diameter_m, 4.0 / diameter_m, 40.0 / diameter_m, f_max_cpm]
    edges = sorted({min(e, f_max_cpm) for e in edges})
    total = 0.0
    for a, b in zip(edges[:-1], edges[1:]):
        val, _ = integrate.quad(integrand, a, b, limit=400)
        total += val
    return total


def kl_radius_lambda_d(n_modes: int, obstruction_ratio: float) -> float:
    """Radius [lambda/D] of the disk of spatial frequencies holding ``n_modes`` modes on an
    annular pupil: each mode takes ``1 / S`` of frequency space, ``n = S pi fc^2`` with
    ``S = pi/4 D^2 (1 - eps^2)``, so ``fc D = sqrt(4 n / (pi^2 (1 - eps^2)))`` (the KL basis
    is ordered by turbulent variance, i.e. by spatial frequency)."""
    return math.sqrt(4.0 * n_modes / (math.pi ** 2 * (1.0 - obstruction_ratio ** 2)))


def control_region(fx_cpm, fy_cpm, cfg: SystemConfig, stage: int) -> np.ndarray:
    """Boolean mask of the spatial frequencies that stage ``stage`` corrects: inside the
    DM's square band ``|fx|, |fy| < (n_act - 1) / (2 D)`` (Fried geometry) and inside the
    disk of its ``n_modes`` KL modes (:func:`kl_radius_lambda_d`); for a spatially
    filtered SH also inside the stop's band ``|fx|, |fy| < w / (2 d)``."""
    st = cfg.stage(stage)
    tel = cfg.telescope
    fx, fy = np.abs(np.asarray(fx_cpm)), np.abs(np.asarray(fy_cpm))
    fc = (st.n_act - 1) / (2 * tel.diameter_m)
    rc = kl_radius_lambda_d(st.n_modes, tel.obstruction_m / tel.diameter_m) / tel.diameter_m
    mask = (fx < fc) & (fy < fc) & (fx ** 2 + fy ** 2 < rc ** 2)
    w = st.sh.spatial_filter_lambda_d if st.sh is not None else 0.0
    if w and w < 1:
        fs = w * st.n_subap / (2 * tel.diameter_m)
        mask &= (fx < fs) & (fy < fs)
    return mask
