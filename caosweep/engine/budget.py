"""Error budget: the residual of stage 1 alone and of the CAO split into its physical terms
(docs/physics/budget.md).

For one configuration, three loops run on the same turbulence (one batch:
:func:`caosweep.engine.loop.simulate_batch`) for each of stage 1 alone and the CAO:

====================  ==========================  =======================================
run                   switches                    residual at a science frame
====================  ==========================  =======================================
``total``             as configured               ``r_T`` (noise on, no anti-aliasing)
``no_noise``          ``run.noise = false``       ``r_N``
``no_noise_no_alias`` ``run.noise = false``,      ``r_A``
                      ``run.anti_aliasing = true``
====================  ==========================  =======================================

and, with no loop, the best fit of the turbulence ``phi`` by the DM(s) (least squares over
the pupil pixels: DM1 for stage 1, DM1 and DM2 together for the CAO), residual
``r_F = phi - P phi``.  The terms are residual phases of their own, which add up to the
total exactly (a telescoping sum):

* fitting   ``r_F``                 (what no DM of this pitch can correct),
* servo-lag ``r_A - r_F``           (the loop's in-band error without noise or aliasing:
  temporal lag, plus uncontrolled modes and reconstruction error, all in the DM band),
* aliasing  ``r_N - r_A``           (the difference made by a perfect anti-aliasing filter),
* noise     ``r_T - r_N``           (the difference made by photon + read-out noise),

``r_T = r_F + (r_A - r_F) + (r_N - r_A) + (r_T - r_N)``.  Each term's WFE is the RMS of its
phase over the science frames; its contrast the annular mean of the long-exposure
perfect-coronagraph image of its phase, normalised by the peak of the total's long-exposure
PSF (mean intensities of uncorrelated residuals add); its speckle decorrelation times those
of the short exposures of its phase (:class:`caosweep.engine.speckle.SpeckleObserver`).
``quadrature_sum`` is ``sqrt(sum of the four WFE^2)`` and the sum of the four contrasts:
beside the total, it measures the cross-correlation of the terms.  ``wfe_difference_nm``
is the usual "difference made in quadrature" of the loops' WFE (e.g. aliasing
``sqrt(WFE_N^2 - WFE_A^2)``); it equals ``wfe_nm`` when the term is uncorrelated with
the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from caosweep.config import SystemConfig, apply_overrides
from caosweep.engine.speckle import DEFAULT_MAX_LAG_S, SpeckleObserver
from caosweep.optics.kernels import pupil_std
from caosweep.optics.science import ANNULI_LAMBDA_D, annulus_mask, contrast_curve

#: The budget's terms, in the order they are stacked.
TERMS = ("fitting", "servo_lag", "aliasing", "noise")
#: The loops run per number of stages: name -> overrides.
RUNS = {"total": {"run.anti_aliasing": False},
        "no_noise": {"run.noise": False, "run.anti_aliasing": False},
        "no_noise_no_alias": {"run.noise": False, "run.anti_aliasing": True}}
#: Output sections by number of stages.
SECTIONS = {1: "stage1", 2: "cao"}


@dataclass
class TermResult:
    """One term of the budget (module docstring).

    wfe_nm : RMS of the term's phase [nm].
    wfe_difference_nm : the loops' WFE difference in quadrature [nm] (NaN for the sum).
    contrast : (n_sep,) annular-mean raw contrast of the term's long exposure.
    annulus_contrast : A1/A2/A3 mean contrast.
    decorrelation_time_s : A1/A2/A3 first 1/e crossing of the term's speckle [s] (NaN for
        the quadrature sum, or if the curve stays above 1/e).
    """

    wfe_nm: float
    wfe_difference_nm: float
    contrast: np.ndarray
    annulus_contrast: dict[str, float]
    decorrelation_time_s: dict[str, float]

    def summary(self) -> dict:
        def f(x):
            return None if not math.isfinite(x) else float(x)

        return {"wfe_nm": f(self.wfe_nm), "wfe_difference_nm": f(self.wfe_difference_nm),
                "contrast": [f(v) for v in self.contrast],
                "annulus_contrast": {k: f(v) for k, v in self.annulus_contrast.items()},
                "decorrelation_time_s": {k: f(v) for k, v in
                                         self.decorrelation_time_s.items()}}


@dataclass
class Budget:
    """The budget of one configuration: ``sections[name][term]`` with name in
    ``stage1``/``cao`` and term in ``total``, :data:`TERMS`, ``quadrature_sum``."""

    separation_lambda_d: np.ndarray
    sections: dict[str, dict[str, TermResult]]
    frame_interval_s: float
    n_frames: int
    runs_wfe_nm: dict[str, dict[str, float]] = field(default_factory=dict)

    def summary(self) -> dict:
        out = {"separation_lambda_d": [float(v) for v in self.separation_lambda_d],
               "frame_interval_s": self.frame_interval_s, "n_frames": self.n_frames,
               "runs_wfe_nm": self.runs_wfe_nm}
        for name, terms in self.sections.items():
            out[name] = {t: r.summary() for t, r in terms.items()}
        return out


class DMFit:
    """Least-squares projector of a pupil OPD on the span of one or more DMs (the
    fitting-error projector: ``P phi = H (H^T H)^+ H^T phi``, ``H`` the influence
    functions side by side)."""

    def __init__(self, dms, rcond: float = 1e-6):
        self.H = sp.hstack([dm.influence for dm in dms]).tocsr()
        gram = (self.H.T @ self.H).toarray()
        self.gram_pinv = np.linalg.pinv(gram, rcond=rcond, hermitian=True)

    def residual(self, opd_m: np.ndarray) -> np.ndarray:
        """``opd - P opd`` (pupil pixels)."""
        return opd_m - self.H @ (self.gram_pinv @ (self.H.T @ opd_m))


class _Term:
    """Long exposure, WFE and speckle streams of one term's phase."""

    def __init__(self, cam, frame_interval_s: float, max_lag_s: float):
        self.cam = cam
        self.coro_sum = None
        self.psf_sum = None
        self.var_sum = 0.0
        self.n = 0
        self.speckle = SpeckleObserver(cam.radius_lambda_d, frame_interval_s, max_lag_s)

    def push(self, step: int, opd_map: np.ndarray, values: np.ndarray) -> None:
        psf, coro = self.cam.images(opd_map)
        if self.coro_sum is None:
            self.coro_sum, self.psf_sum = coro.copy(), psf.copy()
        else:
            self.coro_sum += coro
            self.psf_sum += psf
        self.var_sum += pupil_std(values) ** 2
        self.n += 1
        self.speckle.science_frame(step, psf, coro)


class _Collector:
    """Gathers, for one number of stages, the final residuals of the three loops at each
    science frame (in the batch they arrive in order for the same step) and pushes the
    term phases."""

    def __init__(self, fit: DMFit, cam, mask, frame_interval_s: float, max_lag_s: float):
        self.fit = fit
        self.mask = mask
        self.map = np.zeros(mask.shape)
        self.terms = {t: _Term(cam, frame_interval_s, max_lag_s) for t in ("total", *TERMS)}
        self.pending: dict[str, np.ndarray] = {}
        self.step = None

    def observer(self, run: str):
        collector = self

        class _Obs:
            def science_residual(self, step, residual_m, turbulence_m):
                collector.add(run, step, residual_m, turbulence_m)
        return _Obs()

    def add(self, run: str, step: int, residual_m: np.ndarray, turbulence_m: np.ndarray):
        if self.step != step:
            self.pending, self.step = {}, step
        self.pending[run] = residual_m.copy()
        if len(self.pending) < len(RUNS):
            return
        p = self.pending
        r_f = self.fit.residual(turbulence_m)
        phases = {"total": p["total"], "fitting": r_f,
                  "servo_lag": p["no_noise_no_alias"] - r_f,
                  "aliasing": p["no_noise"] - p["no_noise_no_alias"],
                  "noise": p["total"] - p["no_noise"]}
        for name, v in phases.items():
            self.map[self.mask] = v
            self.terms[name].push(step, self.map, v)


def budget_configs(cfg: SystemConfig, stages=(1, 2)) -> dict[tuple[int, str], SystemConfig]:
    """The loops of the budget of ``cfg``: (stages, run name) -> configuration."""
    return {(s, name): apply_overrides(cfg, dict(o, **{"run.stages": s}))
            for s in stages for name, o in RUNS.items()}


def run_budget(cfg: SystemConfig, cache_dir=None, max_lag_s: float | None = None,
               progress=None, stages=(1, 2)) -> Budget:
    """The error budget of ``cfg`` for stage 1 alone and for the CAO (module docstring);
    ``stages``: which of the two (1, 2) to compute.

    ``max_lag_s``: largest lag of the speckle curves (default ``min(0.5 s, half the
    analysed time)``).  Raises RuntimeError if a loop diverges."""
    from caosweep.engine.calibration import calibrate
    from caosweep.engine.loop import simulate_batch

    cfgs = budget_configs(cfg, stages)
    cal = calibrate(cfg, cache_dir=cache_dir)
    pupil = cal.pupil
    every = cfg.fast.psf_every_steps if cfg.run.fidelity == "fast" \
        else cfg.science.psf_every_steps
    interval = every * cfg.step_s
    analysed = cfg.run.duration_s - cfg.run.burn_in_s
    if max_lag_s is None:
        max_lag_s = min(DEFAULT_MAX_LAG_S, 0.5 * analysed)
    from caosweep.optics.science import make_science_camera

    sci = cfg.science
    cam = make_science_camera(pupil, sci.wavelength_m, sci.sampling_px_per_lambda_d,
                              sci.field_lambda_d)
    collectors = {s: _Collector(DMFit([cal.stage1.dm] if s == 1
                                      else [cal.stage1.dm, cal.stage2.dm]),
                                cam, pupil.mask, interval, max_lag_s) for s in stages}
    keys = list(cfgs)
    results = simulate_batch([cfgs[k] for k in keys], calibrations=[cal] * len(keys),
                             cache_dir=cache_dir, progress=progress,
                             observers=[collectors[s].observer(name) for s, name in keys])
    res = dict(zip(keys, results))
    for k, r in res.items():
        if r.status != "ok":
            raise RuntimeError(f"budget run {SECTIONS[k[0]]}/{k[1]}: {r.status} ({r.message})")
    sections, runs_wfe = {}, {}
    sep = np.zeros(0)
    n_frames = 0
    for s, col in collectors.items():
        w = {name: res[(s, name)].wfe_nm for name in RUNS}
        runs_wfe[SECTIONS[s]] = w
        peak = col.terms["total"].psf_sum.max() / col.terms["total"].n
        diff = {"total": w["total"],
                "servo_lag": math.nan,      # filled below (needs the fitting term)
                "aliasing": _quad_diff(w["no_noise"], w["no_noise_no_alias"]),
                "noise": _quad_diff(w["total"], w["no_noise"])}
        terms = {}
        for name, t in col.terms.items():
            n_frames = t.n
            coro = t.coro_sum / t.n
            sep, _, mean = contrast_curve(coro, peak, cam.radius_lambda_d,
                                          width_lambda_d=sci.annulus_width_lambda_d,
                                          r_max_lambda_d=sci.field_lambda_d)
            annuli = {a: float(coro[annulus_mask(cam.radius_lambda_d, *ab)].mean() / peak)
                      for a, ab in ANNULI_LAMBDA_D.items()}
            curves = t.speckle.result()
            wfe = math.sqrt(t.var_sum / t.n) * 1e9
            terms[name] = TermResult(wfe_nm=wfe, wfe_difference_nm=diff.get(name, wfe),
                                     contrast=mean, annulus_contrast=annuli,
                                     decorrelation_time_s=dict(curves.decorrelation_time_s))
        terms["servo_lag"].wfe_difference_nm = _quad_diff(w["no_noise_no_alias"],
                                                          terms["fitting"].wfe_nm)
        terms["quadrature_sum"] = TermResult(
            wfe_nm=math.sqrt(sum(terms[t].wfe_nm ** 2 for t in TERMS)),
            wfe_difference_nm=math.nan,
            contrast=sum(terms[t].contrast for t in TERMS),
            annulus_contrast={a: sum(terms[t].annulus_contrast[a] for t in TERMS)
                              for a in ANNULI_LAMBDA_D},
            decorrelation_time_s={a: math.nan for a in ANNULI_LAMBDA_D})
        sections[SECTIONS[s]] = terms
    return Budget(separation_lambda_d=np.asarray(sep), sections=sections,
                  frame_interval_s=interval, n_frames=n_frames, runs_wfe_nm=runs_wfe)


def _quad_diff(a: float, b: float) -> float:
    """``sign(a^2 - b^2) sqrt(|a^2 - b^2|)``: a difference in quadrature, negative when
    switching the ingredient off made things worse (noise of the estimate)."""
    d = a * a - b * b
    return math.copysign(math.sqrt(abs(d)), d)
