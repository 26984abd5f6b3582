"""Science camera: PSF, perfect coronagraph and raw contrast curves (paper, Sec. 3.2).

The focal-plane field is the Fraunhofer transform of the pupil field
``E = A exp(i 2 pi opd / lambda)`` (Goodman, *Introduction to Fourier Optics*, Sec. 4.2),
computed as a zero-padded DFT of size ``n_fft = round(n_pupil * sampling)`` so that one
image pixel is ``1 / sampling`` lambda/D.  The perfect coronagraph of Cavarroc et al.
(2006, A&A 447, 397, Sec. 2) removes the coherent part of the field in the pupil plane,

    E_c = E - (<A* E> / <|A|^2>) A,

so a flat wavefront is nulled exactly.  Images are in units of the peak of the
diffraction-limited non-coronagraphic PSF.  The 1-D raw contrast is the standard deviation
of the coronagraphic intensity in a thin annulus divided by the peak of the
non-coronagraphic PSF (paper, Sec. 3.2).  See ``docs/physics/science.md``.

Speed: :meth:`ScienceCamera.images` (called ~1000 times per simulated second) builds the
coronagraphic pupil field with a numba kernel (numpy reference: ``_coro_pupil_field_numpy``),
transforms it once with a pruned single-precision FFT (only the cropped columns and rows
of the padded 2-D DFT are kept), and obtains the non-coronagraphic field by linearity,
``FT(E) = FT(E_c) + c FT(A)``, with ``FT(A)`` precomputed in double precision.
:meth:`ScienceCamera.reference_images` is the plain float64 full-FFT implementation the
tests compare it with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft
from numba import njit

from caosweep.optics.kernels import SINCOS_MAX_ARG, sincos
from caosweep.optics.pupil import Pupil

#: Annuli of the speckle-lifetime analysis [lambda/D] (paper, Sec. 3.3, Fig. 10).
ANNULI_LAMBDA_D: dict[str, tuple[float, float]] = {"A1": (2.0, 5.0), "A2": (5.0, 8.0),
                                                   "A3": (12.0, 15.0)}

_RAD_TO_MAS = 180.0 / math.pi * 3600e3


def separation_mas(sep_lambda_d, wavelength_m: float, diameter_m: float):
    """Angular separation [mas] of ``sep_lambda_d`` (scalar or array) in units of
    lambda/D: ``theta = sep * lambda / D`` [rad] converted to milli-arcseconds."""
    if wavelength_m <= 0 or diameter_m <= 0:
        raise ValueError("separation_mas: wavelength_m and diameter_m must be > 0")
    scale = wavelength_m / diameter_m * _RAD_TO_MAS
    if np.ndim(sep_lambda_d):
        return np.asarray(sep_lambda_d, dtype=float) * scale
    return float(sep_lambda_d) * scale


def separation_lambda_d(sep_mas, wavelength_m: float, diameter_m: float):
    """Inverse of :func:`separation_mas`: ``sep_mas`` [mas] in units of lambda/D."""
    return sep_mas / separation_mas(1.0, wavelength_m, diameter_m)


# ---- coronagraphic pupil field: numba kernel and its numpy reference -------------------

@njit(cache=True, fastmath={"reassoc", "contract"})
def _coro_pupil_field_numba(opd_flat_m, valid_idx, amp, wavenumber_rad_m, out_flat):
    """Numba kernel: write ``E_c = A exp(i k opd) - c A`` at the valid pixels of
    ``out_flat`` (complex64, flattened pupil grid) and return ``c = <A E>/<A^2>``
    (Cavarroc et al. 2006; ``A`` real).  Pixels outside ``valid_idx`` are not touched.
    The phases go through :func:`caosweep.optics.kernels.sincos` (vectorised; libm
    beyond its range) and the sums are reassociated (vectorised): equal to the numpy
    reference up to rounding."""
    nv = valid_idx.size
    ph = np.empty(nv)
    re = np.empty(nv)
    im = np.empty(nv)
    n_big = 0
    for j in range(nv):
        x = wavenumber_rad_m * opd_flat_m[valid_idx[j]]
        ph[j] = x
        n_big += abs(x) > SINCOS_MAX_ARG
    if n_big == 0:
        for j in range(nv):
            sn, cs = sincos(ph[j])
            re[j] = amp[j] * cs
            im[j] = amp[j] * sn
    else:
        for j in range(nv):
            re[j] = amp[j] * math.cos(ph[j])
            im[j] = amp[j] * math.sin(ph[j])
    sr = 0.0
    si = 0.0
    sa = 0.0
    for j in range(nv):
        a = amp[j]
        sr += a * re[j]
        si += a * im[j]
        sa += a * a
    cr = sr / sa
    ci = si / sa
    for j in range(nv):
        a = amp[j]
        out_flat[valid_idx[j]] = complex(re[j] - cr * a, im[j] - ci * a)
    return complex(cr, ci)


def _coro_pupil_field_numpy(opd_m: np.ndarray, amplitude: np.ndarray,
                            wavelength_m: float) -> tuple[np.ndarray, np.ndarray, complex]:
    """Reference (float64): pupil field ``E = A exp(2 pi i opd / lambda)``, the perfect
    coronagraph field ``E_c = E - (<A* E> / <|A|^2>) A`` (Cavarroc et al. 2006, Sec. 2)
    and the coherent coefficient ``c = <A* E> / <|A|^2>``."""
    e = amplitude * np.exp(2j * np.pi * opd_m / wavelength_m)
    c = np.sum(np.conj(amplitude) * e) / np.sum(np.abs(amplitude) ** 2)
    return e, e - c * amplitude, complex(c)


def _pruned_dft(field: np.ndarray, n_fft: int, freq_idx: np.ndarray) -> np.ndarray:
    """The ``(freq_idx, freq_idx)`` block of the ``n_fft x n_fft`` zero-padded 2-D DFT of
    ``field`` (placed at the origin), by two 1-D FFT passes that keep only the needed
    columns, then rows.  Same dtype precision as ``field``."""
    f1 = scipy.fft.fft(field, n=n_fft, axis=1, workers=1)[:, freq_idx]
    return scipy.fft.fft(f1, n=n_fft, axis=0, workers=1)[freq_idx, :]


@dataclass(frozen=True, eq=False)
class ScienceCamera:
    """Precomputed science camera (build it with :func:`make_science_camera`).

    Attributes
    ----------
    pupil : the telescope pupil (amplitude ``A`` = its mask).
    wavelength_m : science wavelength [m].
    n_fft : padded FFT size, ``round(n_pupil * sampling)``.
    px_per_lambda_d : actual image sampling [pixels per lambda/D] (``n_fft / n_pupil``
        for a grid spanning exactly D).
    half_width_px : the crop keeps ``-half_width_px .. +half_width_px`` pixels around the
        optical axis; cropped images are ``(m, m)`` with ``m = 2 half_width_px + 1`` and
        the axis at ``(half_width_px, half_width_px)``.
    radius_lambda_d : ``(m, m)`` distance of each cropped pixel from the axis [lambda/D].
    peak : diffraction-limited PSF peak ``|FT(A)(0)|^2 = (sum A)^2`` (normalisation).
    lambda_over_d_mas : lambda/D [mas].
    """

    pupil: Pupil
    wavelength_m: float
    n_fft: int
    px_per_lambda_d: float
    half_width_px: int
    radius_lambda_d: np.ndarray
    peak: float
    lambda_over_d_mas: float
    _valid_idx: np.ndarray
    _amp_valid: np.ndarray
    _freq_idx: np.ndarray
    _field_a: np.ndarray        # cropped FT(A), complex128, fast-path placement

    @property
    def shape(self) -> tuple[int, int]:
        m = 2 * self.half_width_px + 1
        return (m, m)

    @property
    def center(self) -> tuple[int, int]:
        """Index of the optical axis in the cropped images."""
        return (self.half_width_px, self.half_width_px)

    def _check_opd(self, opd_m: np.ndarray) -> np.ndarray:
        opd = np.asarray(opd_m, dtype=np.float64)
        if opd.shape != self.pupil.mask.shape:
            raise ValueError(f"opd_m must have the pupil's shape {self.pupil.mask.shape}, "
                             f"got {opd.shape}")
        return opd

    def images(self, opd_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Non-coronagraphic and perfect-coronagraph images of a residual wavefront.

        Parameters
        ----------
        opd_m : ``(n, n)`` residual optical path difference on the pupil grid [m]
            (values outside the pupil are ignored; not modified).

        Returns
        -------
        psf, coro : ``(m, m)`` float64 intensities in units of the diffraction-limited
            PSF peak: ``psf = |FT(E)|^2 / |FT(A)(0)|^2`` and ``coro = |FT(E_c)|^2 /
            |FT(A)(0)|^2`` with ``E_c = E - (<A* E>/<|A|^2>) A`` (Cavarroc et al. 2006).
            A flat wavefront gives ``psf.max() == 1`` and ``coro == 0``;
            ``psf[center]`` is the Strehl ratio.

        Notes
        -----
        ``FT(E_c)`` is computed in single precision from a pupil field built in double
        precision (so its error is relative to the *coronagraphic* field, not to the PSF
        peak); ``FT(E) = FT(E_c) + c FT(A)`` by linearity.
        """
        opd = self._check_opd(opd_m)
        n = self.pupil.n
        field_c = np.zeros(n * n, dtype=np.complex64)
        c = _coro_pupil_field_numba(opd.ravel(), self._valid_idx, self._amp_valid,
                                    2.0 * np.pi / self.wavelength_m, field_c)
        f_c = _pruned_dft(field_c.reshape(n, n), self.n_fft, self._freq_idx)
        f_e = f_c + c * self._field_a
        inv = 1.0 / self.peak
        coro = (f_c.real.astype(np.float64) ** 2 + f_c.imag.astype(np.float64) ** 2) * inv
        psf = (f_e.real ** 2 + f_e.imag ** 2) * inv
        return psf, coro

    def reference_images(self, opd_m: np.ndarray, crop: bool = True
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Plain numpy float64 implementation of :meth:`images` (full padded FFT).

        The pupil field is centred in an ``n_fft x n_fft`` zero array, both ``E`` and the
        coronagraphic ``E_c`` are transformed with ``numpy.fft.fft2`` and shifted so that
        the optical axis is at ``(n_fft // 2, n_fft // 2)``.  With ``crop=False`` the full
        padded images are returned (used for the Parseval check).
        """
        opd = self._check_opd(opd_m)
        amp = self.pupil.amplitude
        e, e_c, _ = _coro_pupil_field_numpy(opd, amp, self.wavelength_m)
        n, nf = self.pupil.n, self.n_fft
        o = (nf - n) // 2
        out = []
        for f in (e, e_c):
            big = np.zeros((nf, nf), dtype=np.complex128)
            big[o:o + n, o:o + n] = f
            out.append(np.abs(np.fft.fftshift(np.fft.fft2(big))) ** 2)
        peak = float(np.sum(amp)) ** 2
        psf, coro = out[0] / peak, out[1] / peak
        if crop:
            c0, h = nf // 2, self.half_width_px
            sl = slice(c0 - h, c0 + h + 1)
            psf, coro = psf[sl, sl], coro[sl, sl]
        return psf, coro


def make_science_camera(pupil: Pupil, wavelength_m: float,
                        sampling_px_per_lambda_d: float = 2.0,
                        field_lambda_d: float = 20.0) -> ScienceCamera:
    """Precompute a science camera for ``pupil`` at ``wavelength_m``.

    Parameters
    ----------
    pupil : telescope pupil (amplitude = mask).
    wavelength_m : science wavelength [m] (paper: 760 nm).
    sampling_px_per_lambda_d : image pixels per lambda/D; the padded FFT size is
        ``n_fft = round(n_pupil * sampling)`` (2 = Nyquist sampling of the intensity).
    field_lambda_d : half-width of the cropped field [lambda/D] (clipped to the FFT field).

    Notes
    -----
    Fraunhofer diffraction: the focal-plane field is the Fourier transform of the pupil
    field; with a pupil grid of pixel ``p`` and an FFT of size ``n_fft`` one image pixel
    is ``lambda / (n_fft p)`` radians, i.e. ``D / (n_fft p)`` lambda/D.
    """
    if wavelength_m <= 0:
        raise ValueError(f"wavelength_m must be > 0, got {wavelength_m!r}")
    if sampling_px_per_lambda_d < 1:
        raise ValueError(f"sampling_px_per_lambda_d must be >= 1, got "
                         f"{sampling_px_per_lambda_d!r}")
    if field_lambda_d <= 0:
        raise ValueError(f"field_lambda_d must be > 0, got {field_lambda_d!r}")
    n = pupil.n
    n_fft = round(n * sampling_px_per_lambda_d)
    px_per_lambda_d = n_fft * pupil.pixel_m / pupil.diameter_m
    half = min(math.ceil(field_lambda_d * px_per_lambda_d - 1e-9), (n_fft - 1) // 2)
    freq_idx = np.arange(-half, half + 1) % n_fft
    k = np.arange(-half, half + 1)
    radius = np.hypot(k[None, :], k[:, None]) / px_per_lambda_d
    amp = pupil.amplitude
    valid_idx = np.flatnonzero(amp.ravel() != 0).astype(np.int64)
    field_a = _pruned_dft(amp.astype(np.complex128), n_fft, freq_idx)
    peak = float(np.abs(field_a[half, half]) ** 2)
    lam_over_d_mas = float(separation_mas(1.0, wavelength_m, pupil.diameter_m))
    return ScienceCamera(pupil=pupil, wavelength_m=float(wavelength_m), n_fft=n_fft,
                         px_per_lambda_d=px_per_lambda_d, half_width_px=half,
                         radius_lambda_d=radius, peak=peak, lambda_over_d_mas=lam_over_d_mas,
                         _valid_idx=valid_idx,
                         _amp_valid=np.ascontiguousarray(amp.ravel()[valid_idx]),
                         _freq_idx=freq_idx, _field_a=field_a)


# ---- contrast analysis -------------------------------------------------------------------

def annulus_mask(radius_lambda_d: np.ndarray, r_in: float, r_out: float) -> np.ndarray:
    """Boolean mask of the pixels with ``r_in <= r < r_out`` [lambda/D]."""
    if not (0 <= r_in < r_out):
        raise ValueError(f"annulus needs 0 <= r_in < r_out, got {r_in!r}, {r_out!r}")
    r = np.asarray(radius_lambda_d)
    return (r >= r_in) & (r < r_out)


def contrast_curve(coro: np.ndarray, psf_peak: float, radius_lambda_d: np.ndarray,
                   width_lambda_d: float = 0.5, r_max_lambda_d: float | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1-D raw contrast of a coronagraphic image (paper, Sec. 3.2).

    The contrast at separation ``s_k = k w`` (``k = 1, 2, ...``; ``w = width_lambda_d``)
    is the standard deviation (population, ddof = 0) of the coronagraphic intensity over
    the annulus ``s_k - w/2 <= r < s_k + w/2``, divided by the peak of the
    non-coronagraphic PSF; the annular mean divided by the same peak is returned too.

    Parameters
    ----------
    coro : ``(m, m)`` coronagraphic image (e.g. a long exposure from
        :meth:`ScienceCamera.images`; any intensity unit).
    psf_peak : peak of the non-coronagraphic PSF in the same unit (the paper normalises
        by the peak of the non-coronagraphic PSF, e.g. ``psf_long.max()``; pass 1.0 to
        normalise by the diffraction-limited peak of images from a ScienceCamera).
    radius_lambda_d : ``(m, m)`` radius map [lambda/D] (``camera.radius_lambda_d``).
    width_lambda_d : annulus width [lambda/D].
    r_max_lambda_d : largest outer annulus edge; default: the radius of the largest
        circle fully inside the image.

    Returns
    -------
    sep_lambda_d, contrast_std, contrast_mean : 1-D arrays.
    """
    coro = np.asarray(coro, dtype=np.float64)
    r = np.asarray(radius_lambda_d, dtype=np.float64)
    if coro.shape != r.shape:
        raise ValueError(f"coro and radius_lambda_d shapes differ: {coro.shape} vs {r.shape}")
    if not (psf_peak > 0):
        raise ValueError(f"psf_peak must be > 0, got {psf_peak!r}")
    if not (width_lambda_d > 0):
        raise ValueError(f"width_lambda_d must be > 0, got {width_lambda_d!r}")
    if r_max_lambda_d is None:
        r_max_lambda_d = float(min(r[0].min(), r[-1].min(), r[:, 0].min(), r[:, -1].min()))
    w = float(width_lambda_d)
    n_sep = math.floor(r_max_lambda_d / w - 0.5 + 1e-9)
    if n_sep < 1:
        raise ValueError(f"r_max_lambda_d = {r_max_lambda_d:g} leaves no annulus of width {w:g}")
    k = np.floor(r.ravel() / w + 0.5).astype(np.int64)
    keep = (k >= 1) & (k <= n_sep)
    kk, vals = k[keep], coro.ravel()[keep]
    count = np.bincount(kk, minlength=n_sep + 1)[1:].astype(np.float64)
    total = np.bincount(kk, weights=vals, minlength=n_sep + 1)[1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
        dev = vals - np.concatenate([[0.0], mean])[kk]
        var = np.bincount(kk, weights=dev * dev, minlength=n_sep + 1)[1:] / count
    sep = w * np.arange(1, n_sep + 1)
    return sep, np.sqrt(var) / psf_peak, mean / psf_peak
