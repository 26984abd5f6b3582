"""Photon + read-out noise of the two wavefront sensors and its reconstruction PSD
(analytic tier).

Counts: :func:`caosweep.optics.photometry.photons_per_subap_frame` (the same as the
physical path).  Sensor constants (spot, centroid gain, pyramid sensitivity) come from the
physical sensor models in :mod:`caosweep.analytic.setup`.

Shack-Hartmann, expected-flux centroid ``c = sum_i v_i x_i / (N E)`` (``E`` the flat
spot's energy in the window per photon): ``Var c = (N sum s_i x_i^2 + ron^2 sum x_i^2) /
(N E)^2`` [px^2], ``s_i`` the flat spot per photon, ``x_i`` the pixel coordinate from the
window centre.  Centre of gravity: the same with ``x_i - xbar`` and ``N sum s_i`` in the
denominator (first order; Rousset 1999, in *Adaptive Optics in Astronomy*, ch. 5).  A
centroid of 1 px is an OPD difference ``pixel_scale * d / gain`` across the lenslet.

Pyramid, ``Sx = (I1 + I2 - I3 - I4) / <I>``: ``Var Sx = (N t + 4 ron^2) / (N t)^2`` with
``t`` the fraction of a subaperture's light in its four pixels.

Reconstruction (Rigaut et al. 1998): white measurement noise of variance ``sigma_s^2`` per
subaperture and axis has the PSD ``sigma_s^2 d^2`` per axis over the band; least squares
through the in-band response ``G`` gives the OPD PSD ``sigma_s^2 d^2 / |G(f)|^2``:
``sigma_dopd^2 / (4 pi^2 |f|^2 sinc^2(d fx) sinc^2(d fy))`` for the SH (``sigma_dopd`` the
OPD difference across a lenslet), ``sigma_s^2 d^2 (lambda / 2 pi)^2 / |S(f)|^2`` for the
pyramid (``S`` the signal per radian).  The loop multiplies them by its noise gain.
"""

from __future__ import annotations

import numpy as np


def sh_centroid_variance_px2(spot: np.ndarray, photons: float, ron_e: float,
                             centroid: str, energy_per_photon: float) -> float:
    """Variance of one SH centroid [px^2] (module docstring) for the flat spot ``spot``
    (p, p) per photon, ``photons`` photo-electrons per subaperture and frame, read-out
    noise ``ron_e`` [e- RMS per pixel], ``centroid`` "expected-flux" or "cog"."""
    p = spot.shape[0]
    x = np.arange(p) - (p - 1) / 2.0
    xx = np.broadcast_to(x[None, :], spot.shape)
    if photons <= 0:
        return np.inf
    if centroid == "expected-flux":
        num = photons * np.sum(spot * xx ** 2) + ron_e ** 2 * np.sum(xx ** 2)
        return float(num / (photons * energy_per_photon) ** 2)
    xbar = np.sum(spot * xx) / np.sum(spot)
    num = photons * np.sum(spot * (xx - xbar) ** 2) + ron_e ** 2 * np.sum((xx - xbar) ** 2)
    return float(num / (photons * np.sum(spot)) ** 2)


def pyramid_signal_variance(photons: float, ron_e: float, transmitted: float) -> float:
    """Variance of one normalised pyramid signal ``Sx`` per frame (module docstring)."""
    n = photons * transmitted
    if n <= 0:
        return np.inf
    return float((n + 4.0 * ron_e ** 2) / n ** 2)


def sh_noise_psd(fx, fy, d_m: float, sigma_dopd_m: float) -> np.ndarray:
    """OPD PSD [m^2 m^2] of the SH reconstruction noise per frame: ``sigma_dopd^2 /
    (4 pi^2 |f|^2 sinc^2(d fx) sinc^2(d fy))`` (0 at f = 0: piston is not measured)."""
    fx, fy = np.asarray(fx, float), np.asarray(fy, float)
    g2 = 4 * np.pi ** 2 * (fx ** 2 + fy ** 2) * (np.sinc(d_m * fx) * np.sinc(d_m * fy)) ** 2
    with np.errstate(divide="ignore"):
        return np.where(g2 > 0, sigma_dopd_m ** 2 / np.where(g2 > 0, g2, 1.0), 0.0)


def sh_noise_psd_measured(d_m: float, sigma_c_px: float, k2) -> np.ndarray:
    """OPD PSD [m^2 m^2] of the SH reconstruction noise per frame with the measured
    lenslet response: ``sigma_c^2 d^2 / (|Kx|^2 + |Ky|^2)`` (``k2`` in px^2 / m^2,
    ``sigma_c`` the centroid noise [px]); 0 where the response vanishes."""
    k2 = np.asarray(k2, float)
    ok = k2 > 1e-8 * max(float(k2.max(initial=0.0)), 1e-300)    # aliasing.RESPONSE_FLOOR
    return np.where(ok, sigma_c_px ** 2 * d_m ** 2 / np.where(ok, k2, 1.0), 0.0)


def pyramid_noise_psd(fx, fy, d_m: float, sigma_s: float, sensitivity2,
                      wavelength_m: float) -> np.ndarray:
    """OPD PSD [m^2 m^2] of the pyramid reconstruction noise per frame:
    ``sigma_s^2 d^2 (lambda / 2 pi)^2 / |S(f)|^2`` with ``sensitivity2`` = ``|S(f)|^2``
    (array like fx, signal^2 per rad^2, both axes summed)."""
    s2 = np.asarray(sensitivity2, float)
    with np.errstate(divide="ignore"):
        return np.where(s2 > 0, sigma_s ** 2 * d_m ** 2 * (wavelength_m / (2 * np.pi)) ** 2
                        / np.where(s2 > 0, s2, 1.0), 0.0)
