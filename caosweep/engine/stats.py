"""Statistical errors of a job's time averages: batch means over segments, delete-one jackknife.

A job's WFE and contrast are time averages over the run after the burn-in.  Successive
frames are correlated (the residual keeps its shape for a few loop time constants, the
speckles for a wind crossing of their spatial period), so the plain ``std / sqrt(n)`` of the
frames underestimates the error of the average.  Batch means (e.g. Flegal & Jones 2010,
Ann. Statist. 38, 1034): cut the run into ``B`` contiguous segments longer than the
correlation time; the segment means are then nearly independent and the standard error of
the mean of ``x`` is ``std(segment means, ddof=1) / sqrt(B)``.

The WFE (the square root of the mean variance) and the contrast (a standard deviation in
annuli of the mean coronagraphic image divided by the peak of the mean PSF) are non-linear in
the segment means; their errors are the delete-one-segment jackknife (Efron & Stein 1981)
over the same segments::

    theta_(i) = statistic(all segments but i),   se^2 = (B - 1) / B * sum_i (theta_(i) - mean)^2

which, for the plain mean of equal segments, is exactly the batch-means error above (tested).

Segments (:func:`segment_steps`): ``max(MIN_SEGMENT_S, usable / MAX_SEGMENTS)`` long, in
whole stage-2 steps, where ``usable`` is the run after the burn-in; the last segment takes
the remainder.  ``MIN_SEGMENT_S`` = 0.1 s (100 stage-1 frames).  Measured (docs/STATISTICS.md:
default CAO, I = 7, r0 = 0.157 m, grey 80/20, gains 0.5/0.5, 1 s after a 0.1 s burn-in): the
autocorrelation of the per-step stage-2 residual variance falls to 0.4 within a few steps
(integrated time ~1.5 ms) but keeps a slow tail (0.44 at 25 ms, 0.38 at 100 ms: the
low-order residual follows the frozen-flow screen, crossing time D / v = 0.8 s), so the batch
means error still grows with the segment: 0.24 / 0.32 / 0.37 / 0.43 nm for segments of 5 /
50 / 100 / 200 ms.  0.1 s segments are a compromise between that bias (the error of a short
run is a lower bound, about 15 % low here) and the number of segments (5 in a 0.6 s run:
each error is itself uncertain by ~35 %).  ``MAX_SEGMENTS`` = 20 bounds the memory of the
per-segment long exposures (2 images per segment) in long runs, whose segments then grow
(0.5 s in a 10 s run).  Errors with fewer than 2 segments are NaN.  Speckles at the
smallest separations live longer still (D / (v r) ~ 0.4 s at 2 lambda/D, 10 m/s): there
the contrast error of a short run is a lower bound.

Jobs of a sweep share their turbulence (common random numbers), so the difference of two
jobs' WFE has a much smaller error than either (the slow tail cancels); the per-job error
here is the error against the ensemble of turbulence realisations.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from caosweep.optics.science import contrast_curve

#: Shortest segment [s] (see the module docstring for why).
MIN_SEGMENT_S = 0.1
#: Most segments per run (long runs get longer segments).
MAX_SEGMENTS = 20


def segment_steps(usable_steps: int, step_s: float) -> int:
    """Length of a segment [stage-2 steps] for a run of ``usable_steps`` after the burn-in."""
    n_min = max(1, int(round(MIN_SEGMENT_S / step_s)))
    return max(n_min, int(math.ceil(usable_steps / MAX_SEGMENTS)))


def batch_means_stderr(x: np.ndarray, n_batches: int) -> tuple[float, float]:
    """(mean, standard error of the mean) of the series ``x`` by batch means over
    ``n_batches`` contiguous equal batches (the remainder at the end is dropped); the error is
    NaN with fewer than 2 batches."""
    x = np.asarray(x, float)
    b = int(n_batches)
    m = x.size // b if b > 0 else 0
    if b < 2 or m < 1:
        return (float(np.mean(x)) if x.size else math.nan), math.nan
    means = x[:b * m].reshape(b, m).mean(axis=1)
    return float(means.mean()), float(means.std(ddof=1) / math.sqrt(b))


def jackknife_stderr(sums: np.ndarray, counts: np.ndarray,
                     statistic: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Delete-one-segment jackknife standard error of ``statistic(mean)``.

    ``sums`` (B, ...) are the per-segment sums of the quantity averaged, ``counts`` (B,) the
    number of samples in each; the replicate ``i`` is ``statistic`` of the mean over all
    segments but ``i``.  NaN (of the statistic's shape) with fewer than 2 segments."""
    sums = np.asarray(sums, float)
    counts = np.asarray(counts, float)
    b = counts.size
    total, n = sums.sum(axis=0), counts.sum()
    if b < 2:
        return np.full(np.shape(statistic(total / max(n, 1.0))), np.nan)
    reps = np.array([statistic((total - sums[i]) / (n - counts[i])) for i in range(b)])
    dev = reps - reps.mean(axis=0)
    return np.sqrt((b - 1) / b * np.sum(dev ** 2, axis=0))


def wfe_stderr_nm(wfe_m: np.ndarray, seg_steps: int) -> float:
    """Jackknife standard error [nm] of the WFE ``sqrt(mean(wfe_m**2))`` of the per-step
    RMS series ``wfe_m`` [m] (after the burn-in) over segments of ``seg_steps`` steps (the
    last takes the remainder)."""
    v = np.asarray(wfe_m, float) ** 2
    b = v.size // max(int(seg_steps), 1)
    if b < 2:
        return math.nan
    edges = [i * seg_steps for i in range(b)] + [v.size]
    sums = np.array([v[a:c].sum() for a, c in zip(edges[:-1], edges[1:])])
    counts = np.diff(edges)
    return float(jackknife_stderr(sums, counts, lambda m: np.sqrt(m) * 1e9))


def paired_wfe_difference_stderr_nm(a_nm: np.ndarray, b_nm: np.ndarray,
                                    seg_len: int) -> float:
    """Jackknife standard error [nm] of ``WFE(a) - WFE(b)`` for two jobs on the same
    turbulence (common random numbers), from their RMS series ``a_nm``, ``b_nm`` [nm] (same
    sampling, after the burn-in; e.g. the stored per-frame ``wfe_series_nm``) over segments
    of ``seg_len`` samples: the segments are paired, so the turbulence common to both
    cancels.  WFE = sqrt(mean(series^2)).  NaN with fewer than 2 segments or unequal
    lengths."""
    a, b = np.asarray(a_nm, float) ** 2, np.asarray(b_nm, float) ** 2
    n = a.size
    seg_len = max(int(seg_len), 1)
    nb = n // seg_len
    if b.size != n or nb < 2 or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return math.nan
    edges = [i * seg_len for i in range(nb)] + [n]
    sums = np.array([[a[i:j].sum(), b[i:j].sum()] for i, j in zip(edges[:-1], edges[1:])])
    return float(jackknife_stderr(sums, np.diff(edges),
                                  lambda m: np.sqrt(m[0]) - np.sqrt(m[1])))


class SegmentedExposure:
    """Per-segment long exposures of a job (PSF and coronagraphic image sums) and the
    jackknife errors of its WFE and contrast curve.

    Fed by the loop with every science frame after the burn-in (:meth:`add`); the segment
    of step ``k`` is ``(k - burn_steps) // seg_steps`` (the last one takes the remainder).
    ``contrast`` maps (mean PSF, mean coronagraphic image) to the contrast curve, the
    same function that gives the job's contrast."""

    def __init__(self, burn_steps: int, n_steps: int, step_s: float,
                 contrast: Callable[[np.ndarray, np.ndarray], np.ndarray]):
        self.burn_steps = int(burn_steps)
        usable = max(int(n_steps) - self.burn_steps, 0)
        self.seg_steps = segment_steps(usable, step_s)
        self.n_segments = max(usable // self.seg_steps, 1)
        self.segment_s = self.seg_steps * step_s
        self.contrast = contrast
        self.psf: list = [None] * self.n_segments
        self.coro: list = [None] * self.n_segments
        self.count = np.zeros(self.n_segments)
        self.separation: list = []              # [separations] once computed (for_job)
        self.sep_40_lambda_d = math.nan

    @classmethod
    def for_job(cls, cfg, cam, burn_steps: int, n_steps: int) -> SegmentedExposure:
        """The accumulator of a job of configuration ``cfg`` with the science camera
        ``cam`` (optics.science): its contrast is the job's (optics.science.contrast_curve
        with the configured annulus width and field)."""
        sep: list = []

        def contrast(psf_long, coro_long):
            s, c, _ = contrast_curve(coro_long, psf_long.max(), cam.radius_lambda_d,
                                     width_lambda_d=cfg.science.annulus_width_lambda_d,
                                     r_max_lambda_d=cfg.science.field_lambda_d)
            sep[:] = [s]
            return c

        acc = cls(burn_steps, n_steps, cfg.step_s, contrast)
        acc.separation = sep
        acc.sep_40_lambda_d = cfg.science.contrast_separation_mas / cam.lambda_over_d_mas
        return acc

    def add(self, k: int, psf: np.ndarray, coro: np.ndarray) -> None:
        """Add the science frame of step ``k`` (>= the burn-in) to its segment."""
        i = min((k - self.burn_steps) // self.seg_steps, self.n_segments - 1)
        if self.psf[i] is None:
            self.psf[i], self.coro[i] = psf.copy(), coro.copy()
        else:
            self.psf[i] += psf
            self.coro[i] += coro
        self.count[i] += 1

    def contrast_stderr(self) -> np.ndarray | None:
        """Jackknife standard error of the contrast curve (None without frames)."""
        full = [i for i in range(self.n_segments) if self.count[i] > 0]
        if not full:
            return None
        ny = self.psf[full[0]].size
        sums = np.array([np.concatenate([self.psf[i].ravel(), self.coro[i].ravel()])
                         for i in full])
        shape = self.psf[full[0]].shape

        def stat(mean):
            return self.contrast(mean[:ny].reshape(shape), mean[ny:].reshape(shape))

        return jackknife_stderr(sums, self.count[full], stat)

    def errors(self, wfe_m: np.ndarray, ok: bool) -> dict:
        """The JobResult fields of the errors: ``wfe_nm_stderr`` from the per-step final
        RMS series ``wfe_m`` [m] after the burn-in, ``contrast_stderr``, ``segment_s`` and
        ``n_segments``, and ``contrast_40mas_stderr`` (the contrast error interpolated at
        the job's contrast separation, as the job's ``contrast_40mas``); NaN / None when the
        job did not finish ``ok``."""
        if not ok:
            return {"wfe_nm_stderr": math.nan, "contrast_stderr": None,
                    "contrast_40mas_stderr": math.nan, "segment_s": self.segment_s,
                    "n_segments": 0}
        c_se = self.contrast_stderr()
        c40 = math.nan
        if c_se is not None and self.separation and math.isfinite(self.sep_40_lambda_d):
            c40 = float(np.interp(self.sep_40_lambda_d, self.separation[0], c_se))
        return {"wfe_nm_stderr": wfe_stderr_nm(wfe_m, self.seg_steps),
                "contrast_stderr": c_se, "contrast_40mas_stderr": c40,
                "segment_s": self.segment_s, "n_segments": self.n_segments}
