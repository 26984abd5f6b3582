"""The science accumulator of one job: short-exposure images of the final residual at the
science cadence after the burn-in, summed into the long exposures, and the contrast
metrics of their mean (the loop's module docstring; docs/ARCHITECTURE.md)."""

from __future__ import annotations

import numpy as np

from caosweep.config import ScienceConfig
from caosweep.optics.science import (
    ANNULI_LAMBDA_D,
    ScienceCamera,
    annulus_mask,
    contrast_curve,
)


class ScienceAccumulator:
    """Long-exposure PSF and coronagraphic sums of one job.

    At every step ``k >= burn_steps`` with ``(k + 1) % every_steps == 0``, :meth:`step`
    calls the observer's ``science_residual(k, residual_m, turbulence_m)`` (if it has
    one), images the residual with ``camera`` (plain and perfect-coronagraph PSFs), calls
    ``science_frame(k, psf, coro)`` and adds the images to the sums.  The camera takes
    the pupil grid: the residual vector is placed on this accumulator's grid (zeros
    outside the pupil).  ``segments`` (an engine.stats.SegmentedExposure, optional) also
    receives every image, for the statistical errors of :meth:`errors`."""

    def __init__(self, camera: ScienceCamera, every_steps: int, burn_steps: int,
                 observer=None, segments=None):
        self.camera = camera
        self.every_steps = int(every_steps)
        self.burn_steps = int(burn_steps)
        self._mask = camera.pupil.mask
        self._grid = np.zeros(self._mask.shape)
        self._on_residual = getattr(observer, "science_residual", None)
        self._on_frame = getattr(observer, "science_frame", None)
        self.psf_sum: np.ndarray | None = None
        self.coro_sum: np.ndarray | None = None
        self.n_psf = 0
        self.segments = segments

    def step(self, k: int, residual_m: np.ndarray, turbulence_m: np.ndarray) -> None:
        """Step ``k`` with the final residual and the turbulence over the pupil pixels [m]."""
        if k < self.burn_steps or (k + 1) % self.every_steps:
            return
        if self._on_residual is not None:
            self._on_residual(k, residual_m, turbulence_m)
        self._grid[self._mask] = residual_m
        psf, coro = self.camera.images(self._grid)
        if self._on_frame is not None:
            self._on_frame(k, psf, coro)
        if self.psf_sum is None:
            self.psf_sum, self.coro_sum = psf.copy(), coro.copy()
        else:
            self.psf_sum += psf
            self.coro_sum += coro
        if self.segments is not None:
            self.segments.add(k, psf, coro)
        self.n_psf += 1

    def errors(self, wfe_m: np.ndarray, ok: bool) -> dict:
        """The JobResult fields of the statistical errors (engine.stats.SegmentedExposure
        .errors: ``wfe_nm_stderr`` from the final per-step WFE ``wfe_m`` [m] after the
        burn-in, ``contrast_stderr``, ``contrast_40mas_stderr``, ``segment_s``,
        ``n_segments``); empty without segments (the JobResult's NaN defaults)."""
        return {} if self.segments is None else self.segments.errors(wfe_m, ok)

    def summary(self, science: ScienceConfig, ok: bool) -> dict:
        """The science fields of a :class:`caosweep.engine.result.JobResult`: the long
        exposures (mean images), the contrast curve (``contrast_curve``), the contrast at
        ``science.contrast_separation_mas``, the annulus means and the Strehl ratio; empty
        (NaN, None) unless ``ok`` and at least one image was taken."""
        cam = self.camera
        out = {"separation_lambda_d": np.zeros(0), "contrast": None, "contrast_mean": None,
               "contrast_40mas": float("nan"), "annulus_mean_contrast": {}, "psf": None,
               "coronagraphic_psf": None, "strehl": float("nan"),
               "lambda_over_d_mas": cam.lambda_over_d_mas, "n_psf": self.n_psf}
        if not (self.n_psf and ok):
            return out
        psf_long = self.psf_sum / self.n_psf
        coro_long = self.coro_sum / self.n_psf
        sep, contrast, contrast_mean = contrast_curve(
            coro_long, psf_long.max(), cam.radius_lambda_d,
            width_lambda_d=science.annulus_width_lambda_d,
            r_max_lambda_d=science.field_lambda_d)
        sep_40 = science.contrast_separation_mas / cam.lambda_over_d_mas
        annuli = {}
        for name, (a, b) in ANNULI_LAMBDA_D.items():
            m = annulus_mask(cam.radius_lambda_d, a, b)
            annuli[name] = float(coro_long[m].mean() / psf_long.max())
        out.update(separation_lambda_d=np.asarray(sep), contrast=contrast,
                   contrast_mean=contrast_mean,
                   contrast_40mas=float(np.interp(sep_40, sep, contrast)),
                   annulus_mean_contrast=annuli, psf=psf_long, coronagraphic_psf=coro_long,
                   strehl=float(psf_long.max()))
        return out
