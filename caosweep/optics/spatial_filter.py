"""Fourier filters on the pupil plane: the perfect anti-aliasing filter of the error budget
and the focal-plane field stop (spatial filter) of a Shack-Hartmann (SPHERE SAXO).

Both act on a pupil map sampled at ``dx`` [m] on an ``n x n`` grid, zero-padded to
``pad n`` before the FFT (so the circular convolution of the filter does not wrap the
pupil onto itself).  A spatial frequency ``f`` [cycles/m] of the pupil plane is the
focal-plane angle ``theta = lambda f``; a square stop of full width ``w lambda/d`` passes
``|fx|, |fy| < w / (2 d)`` (Goodman, *Introduction to Fourier Optics*, ch. 5).

* :class:`PhaseLowPass` -- the **perfect anti-aliasing filter** (``run.anti_aliasing``): the
  OPD a WFS receives is replaced by its low-pass version, every spatial frequency with
  ``|fx| >= 1/(2 p)`` or ``|fy| >= 1/(2 p)`` removed, ``p`` the pitch of that stage's DM
  (the DM's correctable band; Rigaut et al. 1998, Proc. SPIE 3353, 1038: the aliasing
  of the Fried-geometry WFS comes from exactly these frequencies).  It is a numerical
  switch of the error budget, not an optical component: it acts on the phase, is
  lossless and does not change the calibration.  The OPD is known only inside the
  pupil: the piston-removed map, zero outside, is low-passed and cut back to the pupil.
  The pupil edge makes this imperfect, measured on the 72-px test pupil
  (tests/test_spatial_filter.py): a wave at 0.3 of the cutoff comes back with a 16 %
  RMS error (at the edge: for the closed loop a gain error there, not a blind spot), one
  at 1.6 x the cutoff leaks 7 % of its RMS (0.5 % of its power).  Optional Gerchberg
  (1974, Optica Acta 21, 709) iterations (low-pass, re-impose the pupil values) extend the
  map outside the pupil: they cut the first error (5 % after 10) but raise the leakage
  (16 %), the wrong trade for an anti-aliasing filter, so the default is 0.
* :class:`FieldStop` -- the **spatial filter** of a SH (Poyneer & Macintosh 2004, JOSA A 21,
  810; Fusco et al. 2004, SPIE 5490 for SAXO): a square hole of full width
  ``w lambda/d`` in a focal plane before the lenslet array.  It acts on the complex field
  ``A exp(2 pi i opd / lambda)`` (FFT, mask, inverse FFT) and removes the light outside
  the hole: the flux loss is part of the model (a fraction ~0.1-0.2 at ``w = 1`` for a
  flat wavefront, 4 % on the 72-px test pupil with d = D/12; more with turbulence).
  Measured at ``w = 1`` (docs/physics/budget.md, small system, closed loop): it removes
  98 % of the aliasing variance of turbulence that holds only out-of-band frequencies,
  but only 55 % on full turbulence at 0.8 rad RMS, because it filters the field and the
  product of in-band and out-of-band phase falls inside it (second order in the phase);
  the band within ~1/D above the cutoff leaks through the finite pupil.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft

#: Zero padding of the filters' FFTs (grid = PAD x pupil pixels).
PAD = 2


def _box_mask_rfft(n_fft: int, dx_m: float, cutoff_cycles_per_m: float) -> np.ndarray:
    """(n_fft, n_fft // 2 + 1) bool: ``|fx| < fc and |fy| < fc`` on an rfft2 grid."""
    fy = np.abs(np.fft.fftfreq(n_fft, dx_m))
    fx = np.abs(np.fft.rfftfreq(n_fft, dx_m))
    return (fy[:, None] < cutoff_cycles_per_m) & (fx[None, :] < cutoff_cycles_per_m)


@dataclass(frozen=True, eq=False)
class PhaseLowPass:
    """Perfect anti-aliasing filter of one WFS (module docstring): the OPD low-passed to
    ``|fx|, |fy| < cutoff_cycles_per_m`` inside ``mask``.  Build with
    :func:`make_phase_lowpass`."""

    mask: np.ndarray                 # (n, n) bool, pupil pixels
    cutoff_cycles_per_m: float
    iterations: int
    _pass: np.ndarray                # (N, N // 2 + 1) bool rfft2 pass band

    def filter_pupil(self, values: np.ndarray) -> np.ndarray:
        """Low-passed OPD on the pupil pixels ``(n_valid,)`` [m] of the OPD ``values``
        ``(n_valid,)`` [m] on the same pixels (row-major order of ``mask``)."""
        mask = self.mask
        n = mask.shape[0]
        n_fft = self._pass.shape[0]
        v = np.asarray(values, dtype=np.float64)
        piston = v.mean()
        grid = np.zeros((n_fft, n_fft))
        sub = grid[:n, :n]
        sub[mask] = v - piston
        for it in range(self.iterations + 1):
            spec = scipy.fft.rfft2(grid, workers=1)
            spec[~self._pass] = 0.0
            low = scipy.fft.irfft2(spec, s=grid.shape, workers=1)
            if it < self.iterations:                 # Gerchberg: keep the pupil values
                low[:n, :n][mask] = v - piston
                grid = low
        return low[:n, :n][mask] + piston

    def filter_map(self, opd_m: np.ndarray) -> np.ndarray:
        """``(n, n)`` map whose pupil pixels are low-passed (outside: unchanged, 0 in the
        loop)."""
        out = np.array(opd_m, dtype=np.float64)
        out[self.mask] = self.filter_pupil(out[self.mask])
        return out


def make_phase_lowpass(mask: np.ndarray, pixel_m: float, dm_pitch_m: float,
                       iterations: int = 0) -> PhaseLowPass:
    """The perfect anti-aliasing filter for a DM of pitch ``dm_pitch_m`` [m] on the pupil
    ``mask`` sampled at ``pixel_m`` [m]: cutoff ``1 / (2 dm_pitch_m)`` cycles/m."""
    if not (pixel_m > 0 and dm_pitch_m > 0):
        raise ValueError("pixel_m and dm_pitch_m must be > 0")
    n = mask.shape[0]
    fc = 1.0 / (2.0 * dm_pitch_m)
    return PhaseLowPass(mask=np.asarray(mask, bool), cutoff_cycles_per_m=fc,
                        iterations=int(iterations),
                        _pass=_box_mask_rfft(PAD * n, pixel_m, fc))


@dataclass(frozen=True, eq=False)
class FieldStop:
    """Square focal-plane field stop of full width ``width_lambda_d`` lambda/d (d =
    ``subap_m``) in front of a SH (module docstring).  Build with
    :func:`make_field_stop`."""

    width_lambda_d: float
    subap_m: float
    _pass: np.ndarray                # (N, N) bool full-FFT pass band

    def filter_field(self, field: np.ndarray) -> np.ndarray:
        """Complex field ``(n, n)`` after the stop (pupil plane, same grid): FFT of the
        zero-padded field, mask, inverse FFT, cropped.  The energy removed is the light
        the stop blocks."""
        n = field.shape[0]
        n_fft = self._pass.shape[0]
        grid = np.zeros((n_fft, n_fft), dtype=np.complex128)
        grid[:n, :n] = field
        spec = scipy.fft.fft2(grid, workers=1)
        spec[~self._pass] = 0.0
        return scipy.fft.ifft2(spec, workers=1)[:n, :n]


def make_field_stop(n_pupil_px: int, pixel_m: float, subap_m: float,
                    width_lambda_d: float) -> FieldStop:
    """A square stop of full width ``width_lambda_d`` lambda/d for lenslets of side
    ``subap_m`` [m], on a pupil of ``n_pupil_px`` pixels of ``pixel_m`` [m]: the pass band
    ``|fx|, |fy| < width_lambda_d / (2 subap_m)`` cycles/m (independent of wavelength when
    the width is in lambda/d)."""
    if not width_lambda_d > 0:
        raise ValueError(f"width_lambda_d must be > 0, got {width_lambda_d}")
    n_fft = PAD * n_pupil_px
    fc = width_lambda_d / (2.0 * subap_m)
    f = np.abs(np.fft.fftfreq(n_fft, pixel_m))
    band = (f[:, None] < fc) & (f[None, :] < fc)
    return FieldStop(width_lambda_d=float(width_lambda_d), subap_m=float(subap_m),
                     _pass=band)
