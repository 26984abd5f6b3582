"""Residual OPD PSD -> long-exposure PSF, perfect-coronagraph image and contrast
(analytic tier).

For a stationary Gaussian residual phase of covariance ``B(r)`` (``B(r) = int W(f)
exp(2 pi i f.r) d^2f (2 pi / lambda)^2``) the long-exposure field correlation over the
pupil ``A`` is ``<E(x + r) E*(x)> = A(x + r) A(x) exp(B(r) - B(0))`` (Roddier 1981), so

    PSF(k)  = DFT[ acorr_A(r) exp(B(r) - B(0)) ](k) / (sum A)^2
    coro(k) = DFT[ acorr_A(r) (exp(B(r) - B(0)) - exp(-B(0))) ](k) / (sum A)^2

the second with the perfect coronagraph of Cavarroc et al. (2006) removing the coherent
field ``c A``, ``|c|^2 = exp(-B(0))`` taken at its mean (module ``optics.science``: same
pixels, same normalisation to the diffraction-limited peak).  To first order coro is the
pupil-convolved PSD, ``W(f) / S`` in units of the peak (Guyon 2005).

Speckle noise of a finite exposure T (the annulus standard deviation of the physical path
contains it): the halo is a circular Gaussian field, so a short-exposure pixel has
``std I = <I>``, and the time mean over T has the relative variance

    kappa = (2 / T) int_0^T (1 - t / T) |rho_E(t)|^2 dt

with the field correlation of frozen flow at the pixel's frequency f
``rho_E(t) = sum_l u_l exp(2 pi i f . v_l t) gamma(v_l t)`` (``u_l`` the share of layer l in
the pixel's residual, ``gamma`` the normalised pupil autocorrelation: the pixel integrates
over a 1/D-wide patch of frequencies, which decorrelates as the layer crosses the pupil).
The cross terms between layers oscillate at ``f . (v_l - v_l')`` and are dropped; the
non-turbulent part (aliasing, noise) decorrelates within a science frame and contributes
``u_fast^2 / N_frames``.  The annulus variance is that of the mean image's azimuthal
structure plus the mean of ``kappa <I>^2`` over the annulus.
"""

from __future__ import annotations

import numpy as np

from caosweep.optics.science import ANNULI_LAMBDA_D, annulus_mask, contrast_curve


def images(w_opd: np.ndarray, df_cpm: float, wavelength_m: float, geo
           ) -> tuple[np.ndarray, np.ndarray, float]:
    """Long-exposure PSF and perfect-coronagraph image, cropped like the science camera.

    Parameters
    ----------
    w_opd : (n_fft, n_fft) residual OPD PSD [m^2 m^2] on the FFT-order frequency grid of
        pitch ``df_cpm``; geo : :class:`caosweep.analytic.setup.Geometry`.

    Returns
    -------
    psf, coro : (m, m) in units of the diffraction-limited peak; sigma2 : the residual
        phase variance B(0) [rad^2] at ``wavelength_m``.
    """
    n = geo.n_fft
    k2 = (2 * np.pi / wavelength_m) ** 2
    b = np.fft.ifft2(w_opd).real * (n * n * df_cpm * df_cpm * k2)
    b0 = float(b[0, 0])
    e = np.exp(b - b0)
    norm = float(geo.n_valid) ** 2
    psf = np.fft.fft2(geo.acorr * e).real / norm
    coro = np.fft.fft2(geo.acorr * (e - np.exp(-b0))).real / norm
    idx = np.arange(-geo.half_width_px, geo.half_width_px + 1) % n
    sel = np.ix_(idx, idx)
    return psf[sel], np.maximum(coro[sel], 0.0), b0


def pupil_otf_radial(geo) -> tuple[np.ndarray, np.ndarray]:
    """``gamma(r)``: the pupil autocorrelation along x normalised to 1 at r = 0, as
    (r [m], gamma) for r >= 0."""
    row = geo.acorr[0, : geo.n_fft // 2]
    return np.arange(row.size) * geo.pixel_m, np.maximum(row / row[0], 0.0)


def layer_kappa(speeds_mps: np.ndarray, exposure_s: float, geo) -> np.ndarray:
    """``kappa_l = (2 / T) int_0^T (1 - t / T) gamma(|v_l| t)^2 dt`` per layer (module
    docstring); 1 for a static layer."""
    r, g = pupil_otf_radial(geo)
    out = []
    for v in np.asarray(speeds_mps, float):
        if v <= 0:
            out.append(1.0)
            continue
        t = np.linspace(0.0, min(exposure_s, r[-1] / v), 2001)
        y = (1 - t / exposure_s) * np.interp(v * t, r, g) ** 2
        out.append(2.0 * float(np.trapezoid(y, t)) / exposure_s)
    return np.array(out)


def speckle_kappa(layer_power: np.ndarray, fast_power: np.ndarray, kappa_l: np.ndarray,
                  n_frames: int) -> np.ndarray:
    """Relative variance of the long exposure per pixel: ``sum_l u_l^2 kappa_l +
    u_fast^2 / N`` with ``u`` the shares of ``layer_power`` (L, ...) and ``fast_power``
    (...) in their sum (module docstring)."""
    tot = layer_power.sum(axis=0) + fast_power
    safe = np.where(tot > 0, tot, 1.0)
    u = layer_power / safe
    uf = fast_power / safe
    return np.tensordot(kappa_l, u ** 2, axes=1) + uf ** 2 / max(n_frames, 1)


def contrast_products(coro: np.ndarray, psf: np.ndarray, kappa: np.ndarray, sci,
                      radius_lambda_d: np.ndarray, lambda_over_d_mas: float) -> dict:
    """The contrast fields of the physical path's JobResult from the analytic images:
    ``separation_lambda_d``, ``contrast`` (annulus std, with the speckle noise
    ``kappa coro^2``), ``contrast_mean``, ``contrast_40mas``, ``annulus_mean_contrast``
    (optics.science definitions; normalised by the long-exposure PSF peak)."""
    peak = float(psf.max())
    sep, std, mean = contrast_curve(coro, peak, radius_lambda_d,
                                    width_lambda_d=sci.annulus_width_lambda_d,
                                    r_max_lambda_d=sci.field_lambda_d)
    w = sci.annulus_width_lambda_d
    k = np.floor(radius_lambda_d.ravel() / w + 0.5).astype(np.int64)
    keep = (k >= 1) & (k <= sep.size)
    noise = np.bincount(k[keep], weights=(kappa * coro ** 2).ravel()[keep],
                        minlength=sep.size + 1)[1:]
    count = np.bincount(k[keep], minlength=sep.size + 1)[1:]
    noise = noise / np.maximum(count, 1)
    contrast = np.sqrt((std * peak) ** 2 + noise) / peak
    sep_40 = sci.contrast_separation_mas / lambda_over_d_mas
    annuli = {name: float(coro[annulus_mask(radius_lambda_d, a, b)].mean() / peak)
              for name, (a, b) in ANNULI_LAMBDA_D.items()}
    return {"separation_lambda_d": sep, "contrast": contrast, "contrast_mean": mean,
            "contrast_40mas": float(np.interp(sep_40, sep, contrast)),
            "annulus_mean_contrast": annuli, "strehl": peak}
