"""Residual OPD PSD -> long-exposure PSF, perfect-coronagraph image and contrast
(analytic tier).

For a stationary Gaussian residual phase of covariance ``B(r)`` (``B(r) = int W(f)
exp(2 pi i f.r) d^2f (2 pi / lambda)^2``) the long-exposure field correlation over the
pupil ``A`` is ``<E(x + r) E*(x)> = A(x + r) A(x) exp(B(r) - B(0))`` (Roddier 1981), so

    PSF(k)  = DFT[ acorr_A(r) G(r) ](k) / (sum A)^2,    G = exp(B(r) - B(0)).

The perfect coronagraph of Cavarroc et al. (2006) removes, in every short exposure, the
field's projection on the pupil, ``E_c = E - c A`` with ``c = sum A E / S2`` (``S2 = sum
A^2``; module ``optics.science``, the physical camera: same pixels, same normalisation to
the diffraction-limited peak).  Its long exposure ``<|E^ - c A^|^2>`` is, for the same
Gaussian phase, exactly (``<exp(i(phi(r') - phi(r)))> = G(r' - r)``)

    coro(k) = [ DFT[acorr_A G] - 2 Re(conj(V) A^) / S2 + (sum A^2 u / S2^2) |A^|^2 ] / (sum A)^2
    u = A^2 * G  (convolution over the pupil),   V = DFT[A u],   A^ = DFT[A],

the per-frame projection (to first order it removes the piston of each frame: the image
is ``int W(f) |A^(k - f) - A^(k) A^(-f) / S|^2 df`` over ``S^2``, the pupil-convolved PSD
``W / S`` far from the core, Guyon 2005).  The mean-field subtraction ``DFT[acorr_A (G -
exp(-B(0)))]`` (removing only ``|<c>|^2 |A^|^2``) would leave each frame's piston and the
fluctuation of ``c`` in the image: 5 % above this at 2 lambda/D for a noise-like
``|f|^-2`` PSD, up to 13 % at 4 lambda/D for a steep servo-lag one (tested against a
Monte Carlo of the physical camera).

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
import scipy.fft as sfft

from caosweep.optics.science import ANNULI_LAMBDA_D, annulus_mask, contrast_curve

_PUPIL_MEMO: dict = {}


def _pupil_transforms(geo) -> tuple:
    """(A, A^2, DFT[A], DFT[A^2], (sum A)^2, sum A^2) of the geometry's pupil, kept per
    geometry."""
    key = (geo.key, id(geo))
    if key not in _PUPIL_MEMO:
        if len(_PUPIL_MEMO) > 8:
            _PUPIL_MEMO.clear()
        a = geo.amplitude
        _PUPIL_MEMO[key] = (a, a * a, np.fft.fft2(a), np.fft.fft2(a * a),
                            float(np.sum(a)) ** 2, float(np.sum(a * a)))
    return _PUPIL_MEMO[key]


def _pupil_half(geo) -> tuple:
    """(rfft2 of A^2, the crop of DFT[A]) of the geometry's pupil, kept per geometry."""
    key = (geo.key, id(geo), "half")
    if key not in _PUPIL_MEMO:
        if len(_PUPIL_MEMO) > 8:
            _PUPIL_MEMO.clear()
        a, a2, fa, _, _, _ = _pupil_transforms(geo)
        idx = _crop_index(geo)
        _PUPIL_MEMO[key] = (sfft.rfft2(a2), fa[np.ix_(idx, idx)])
    return _PUPIL_MEMO[key]


def _crop_index(geo) -> np.ndarray:
    return np.arange(-geo.half_width_px, geo.half_width_px + 1) % geo.n_fft


def _crop_of_half(r: np.ndarray, idx: np.ndarray, n: int) -> np.ndarray:
    """The crop ``F[np.ix_(idx, idx)]`` of the full 2-D DFT ``F`` of a real (n, n) array
    from its ``rfft2`` half ``r`` (n, n // 2 + 1): ``F[ky, kx] = conj(F[-ky, -kx])``."""
    pos = idx <= n // 2
    out = np.empty((idx.size, idx.size), dtype=complex)
    out[:, pos] = r[np.ix_(idx, idx[pos])]
    out[:, ~pos] = np.conj(r[np.ix_((-idx) % n, (-idx[~pos]) % n)])
    return out


def _full_real_of_half(r: np.ndarray, n: int) -> np.ndarray:
    """``Re F`` on the whole (n, n) grid from the ``rfft2`` half ``r`` of a real array:
    ``Re F[ky, kx] = Re F[-ky, -kx]``."""
    out = np.empty((n, n))
    h = r.shape[1]
    out[:, :h] = r.real
    ky = (-np.arange(n)) % n
    kx = (-np.arange(h, n)) % n
    out[:, h:] = r.real[np.ix_(ky, kx)]
    return out


def images(w_opd: np.ndarray, df_cpm: float, wavelength_m: float, geo
           ) -> tuple[np.ndarray, np.ndarray, float]:
    """Long-exposure PSF and perfect-coronagraph image, cropped like the science camera.

    The module docstring's formulas with real-input FFTs (``scipy.fft.rfft2``; every
    transformed array is real) and the image transforms evaluated on the crop only: the
    numbers of :func:`images_reference` (full complex FFTs) to rounding (tested), in about
    a third of its time.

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
    # B = Re ifft2(W) n^2 df^2 k^2 = Re fft2(W) df^2 k^2 (cosine transform of a real W)
    b = _full_real_of_half(sfft.rfft2(w_opd), n) * (df_cpm * df_cpm * k2)
    b0 = float(b[0, 0])
    e = np.exp(b - b0)
    a, a2, fa, fa2, norm, s2 = _pupil_transforms(geo)
    ra2, fa_crop = _pupil_half(geo)
    idx = _crop_index(geo)
    full = _crop_of_half(sfft.rfft2(geo.acorr * e), idx, n).real
    psf = full / norm
    u = sfft.irfft2(ra2 * sfft.rfft2(e), s=(n, n))                # (A^2 * G)(r)
    v = _crop_of_half(sfft.rfft2(a * u), idx, n)
    coro = (full - 2.0 * np.real(np.conj(v) * fa_crop) / s2
            + float(np.sum(a2 * u)) / s2 ** 2 * np.abs(fa_crop) ** 2) / norm
    return psf, np.maximum(coro, 0.0), b0


def images_reference(w_opd: np.ndarray, df_cpm: float, wavelength_m: float, geo
                     ) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`images` with full complex 2-D FFTs (numpy) and the crop taken at the end,
    the form used before: the reference of the test of :func:`images` (equal to
    rounding)."""
    n = geo.n_fft
    k2 = (2 * np.pi / wavelength_m) ** 2
    b = np.fft.ifft2(w_opd).real * (n * n * df_cpm * df_cpm * k2)
    b0 = float(b[0, 0])
    e = np.exp(b - b0)
    a, a2, fa, fa2, norm, s2 = _pupil_transforms(geo)
    full = np.fft.fft2(geo.acorr * e).real
    psf = full / norm
    u = np.fft.ifft2(fa2 * np.fft.fft2(e)).real                   # (A^2 * G)(r)
    v = np.fft.fft2(a * u)
    coro = (full - 2.0 * np.real(np.conj(v) * fa) / s2
            + float(np.sum(a2 * u)) / s2 ** 2 * np.abs(fa) ** 2) / norm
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
