"""The two-stage multi-rate closed loop: one job from a configuration to a JobResult.

Timing (the paper's Sec. 3; docs/ARCHITECTURE.md "Loop timing"): the simulation step is the
stage-2 frame T2 = 1/F2.  At step k the turbulence OPD is ``phi_k = atmosphere(k T2)``.

- Stage-1 residual ``r1_k = phi_k + DM1_k`` (the residual convention is turbulence + DM).
- Stage 1 runs frames of n = F2/F1 steps: frame j covers steps n j ... n j + n - 1.  At the
  end of frame j the SH measures the mean of the n residuals ``r1`` of that frame (what a
  detector integrating over T1 sees, for a wavefront sampled at F2), the reconstructor gives
  modal coefficients and the integrator updates; the new command is applied from frame j + d1
  on (d1 = 2: two-frame delay), held constant within frames.
- Stage 2 (if active) sees only ``r1``: ``r2_k = r1_k + DM2_k``; it measures ``r2_k`` at every
  step (pyramid integrating over T2) and applies its command from step k + d2 on.  Stage 1
  never sees DM2.
- ``stages = 1`` skips stage 2 (stage 1 alone); a 1 kHz stage 2 is ``stage2.rate_hz = 1000``
  (n = 1, the turbulence then also advances at 1 kHz).

After the burn-in, the WFE (piston-removed RMS over the pupil) is averaged in variance, and at
every ``science.psf_every_steps`` steps the coronagraphic and plain PSFs of the final residual
are accumulated into long exposures (default every 5 steps = 800 Hz: co-prime with n = 4, so
the frames fall on each sub-step of a stage-1 frame in turn; a multiple of n would always
take the same sub-step, a stroboscopic bias: ``SystemConfig.science_cadence_bias``).

``run.anti_aliasing`` (error-budget switch, docs/physics/budget.md): each WFS measures its
input low-passed to its DM's band, ``|fx|, |fy| < 1 / (2 pitch)``
(:class:`caosweep.optics.spatial_filter.PhaseLowPass`); stage 1 filters the frame mean of
``r1``, stage 2 ``r2`` at every step.

Batches (:func:`simulate_batch`): jobs that see the same turbulence step for step (same
atmosphere, telescope, seed, duration, burn-in and rates: :func:`turbulence_group`) and differ
in magnitude, split, gains, stages or fidelity run in lock step in one process; the
atmosphere is evaluated once per step for all of them and each calibration is loaded once
(read-only, shared).  Everything else is per job and computed exactly as for a job alone,
so a job's numbers do not depend on its batch (tested bit for bit).

``run.fidelity = "fast"`` (docs/FASTPATH.md) changes three things for that job: the pyramid
sees the residual sampled on a pupil ``fast.pyramid_binning`` times coarser (its own calibration,
:func:`caosweep.engine.calibration.calibrate_coarse_stage2`), the PSFs are taken every
``fast.psf_every_steps`` steps, and bright detector pixels get Gaussian photon noise.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict

import numpy as np

from caosweep.config import SystemConfig
from caosweep.control.integrator import DelayedIntegrator
from caosweep.engine.calibration import (
    Calibration,
    calibrate,
    calibrate_coarse_stage2,
    calibration_key,
    coarse_stage2_key,
)
from caosweep.engine.result import JobResult
from caosweep.engine.screens import cached_atmosphere
from caosweep.engine.stats import SegmentedExposure
from caosweep.keys import cache_root, content_key
from caosweep.optics.atmosphere import pupil_runs
from caosweep.optics.kernels import MatVec32, add_std, add_std_accumulate, pupil_std
from caosweep.optics.photometry import photons_per_subap_frame
from caosweep.optics.pupil import make_pupil, sampling_operator
from caosweep.optics.science import (
    ANNULI_LAMBDA_D,
    annulus_mask,
    contrast_curve,
    make_science_camera,
)
from caosweep.optics.spatial_filter import make_phase_lowpass


def screens_cache_dir(cache_dir):
    """Folder of cached phase screens: ``<calibration cache>/screens``, or None when
    ``$CAOSWEEP_SCREEN_CACHE`` is "0" (always regenerate)."""
    if os.environ.get("CAOSWEEP_SCREEN_CACHE", "1") == "0":
        return None
    return cache_root(cache_dir) / "screens"


#: Minimum number of stage-1 frames before the divergence tests apply.
DIVERGENCE_MIN_FRAMES = 20
#: Window [stage-1 frames] of the "no correction" test.
DIVERGENCE_WINDOW_FRAMES = 20
#: A residual above this multiple of the turbulence RMS is a numerical blow-up.
DIVERGENCE_BLOWUP = 3.0


def job_seeds(seed: int) -> tuple[np.random.SeedSequence, np.random.Generator,
                                  np.random.Generator]:
    """Independent streams for the turbulence (a SeedSequence: the screens may come from the
    cache), the stage-1 noise and the stage-2 noise, spawned from one ``SeedSequence(seed)``
    so a job gives the same numbers in any process."""
    ss = np.random.SeedSequence(seed)
    a, b, c = ss.spawn(3)
    return a, np.random.default_rng(b), np.random.default_rng(c)


def turbulence_group(cfg: SystemConfig) -> str:
    """Key of the turbulence a job sees: jobs with equal keys see the same OPD step for step
    (atmosphere, telescope sampling, seed, duration, burn-in, rates) and may share a batch."""
    doc = {"atmosphere": asdict(cfg.atmosphere), "telescope": asdict(cfg.telescope),
           "seed": cfg.run.seed, "duration_s": cfg.run.duration_s,
           "burn_in_s": cfg.run.burn_in_s, "rate1_hz": cfg.stage1.rate_hz,
           "rate2_hz": cfg.stage2.rate_hz}
    return content_key(doc, 16)


def simulate(cfg: SystemConfig, calibration: Calibration | None = None,
             cache_dir=None, progress: Callable[[float], None] | None = None,
             turbulence: bool = True, disturbance: Callable[[float], np.ndarray] | None = None,
             observer=None, keep_step_series: bool = False,
             optical_gains: np.ndarray | None = None) -> JobResult:
    """Run one closed-loop job for ``cfg`` and return its :class:`JobResult`.

    ``turbulence=False`` runs the loop on a flat wavefront (null tests); ``disturbance``
    replaces the atmosphere by a function of time returning an (n, n) OPD map [m] (step
    tests).  ``observer`` (optional) may define ``stage1_residual(step, opd_m)`` (the
    stage-1 residual over the pupil pixels, every step after the burn-in),
    ``stage2_residual(step, opd_m)`` (the stage-2 residual the pyramid measures, likewise) and
    ``science_frame(step, psf, coro)`` (every short-exposure science image after the
    burn-in) and ``science_residual(step, residual_m, turbulence_m)`` (the final residual
    and the turbulence over the pupil pixels at each of those frames, before the images);
    it must not modify its arguments.  ``keep_step_series`` stores the per-step
    WFE in ``result.wfe_step_series_nm``.  With ``stage2.optical_gain_compensation`` the
    stage-2 reconstructor is ``diag(1 / OG) R`` (Deo et al. 2018), with ``optical_gains``
    (n_modes,) if given, else estimated for ``cfg`` by
    :func:`caosweep.engine.optical_gains.estimate_optical_gains`; the result records which.
    Exceptions inside the loop are not caught here: the sweep layer records them.
    """
    return simulate_batch([cfg], calibrations=[calibration], cache_dir=cache_dir,
                          progress=progress, turbulence=turbulence, disturbance=disturbance,
                          observers=[observer], keep_step_series=keep_step_series,
                          optical_gains=[optical_gains])[0]


def simulate_batch(cfgs: list[SystemConfig], calibrations: list | None = None,
                   cache_dir=None, progress: Callable[[float], None] | None = None,
                   turbulence: bool = True,
                   disturbance: Callable[[float], np.ndarray] | None = None,
                   observers: list | None = None, keep_step_series: bool = False,
                   optical_gains: list | None = None) -> list[JobResult]:
    """Run jobs that share one turbulence (:func:`turbulence_group`) in lock step.

    The atmosphere is evaluated once per step and each calibration loaded once (shared,
    read-only); every job keeps its own noise streams, controllers, divergence test and
    long exposures, computed exactly as in
    :func:`simulate` (which is a batch of one), so the numbers of a job do not depend on its
    batch.  ``calibrations``, ``observers`` and ``optical_gains`` are per job (None entries
    allowed).  ``loop_wall_s`` and ``wall_s`` of each result are its share of the batch's
    (the batch's time divided by the number of jobs).  Raises ValueError if the jobs do not
    share a turbulence."""
    t_start = time.perf_counter()
    n_jobs = len(cfgs)
    if n_jobs == 0:
        return []
    groups = {turbulence_group(c) for c in cfgs}
    if len(groups) != 1:
        raise ValueError("simulate_batch: the jobs must share one turbulence "
                         "(atmosphere, telescope, seed, duration, burn-in and rates)")
    calibrations = list(calibrations or [None] * n_jobs)
    observers = list(observers or [None] * n_jobs)
    optical_gains = list(optical_gains or [None] * n_jobs)
    cfg0 = cfgs[0]
    run = cfg0.run
    n_sub = cfg0.rate_ratio
    dt = cfg0.step_s
    n_steps = int(round(run.duration_s / dt))
    n_steps -= n_steps % n_sub                        # whole stage-1 frames
    burn_steps = int(round(run.burn_in_s / dt))

    shared: dict = {}          # calibrations loaded once per batch, by cache key
    members = [_Job(c, cal, cache_dir, obs, og, n_steps, burn_steps, turbulence,
                    keep_step_series, shared)
               for c, cal, obs, og in zip(cfgs, calibrations, observers, optical_gains)]
    pupil = members[0].cal.pupil
    mask = pupil.mask
    rng_atm = job_seeds(run.seed)[0]
    atm = cached_atmosphere(cfg0.atmosphere, pupil.n, pupil.pixel_m, rng_atm,
                            screens_cache_dir(cache_dir)) \
        if (turbulence and disturbance is None) else None
    runs = pupil_runs(mask)
    phi_buf = np.empty(pupil.n_valid)
    wfe_turb = np.zeros(n_steps)
    t_loop = time.perf_counter()
    active = list(members)
    for k in range(n_steps):
        if atm is not None:
            phi = atm.opd_pupil_m(k * dt, runs, out=phi_buf)
        elif disturbance is not None:
            phi = np.asarray(disturbance(k * dt))[mask]
        else:
            phi = np.zeros(pupil.n_valid)
        wfe_turb[k] = pupil_std(phi)
        active = [m for m in active if m.step(k, phi, wfe_turb)]
        if not active:
            break
        if progress is not None and k % (50 * n_sub) == n_sub - 1:
            progress(k / n_steps)
    loop_wall = (time.perf_counter() - t_loop) / n_jobs
    if progress is not None:
        progress(1.0)
    wall = (time.perf_counter() - t_start) / n_jobs
    return [m.result(wfe_turb, loop_wall, wall) for m in members]


class _Job:
    """The state of one job of a batch: controllers, DM shapes, noise streams, long
    exposures and WFE series; :meth:`step` advances it by one stage-2 step."""

    def __init__(self, cfg: SystemConfig, calibration: Calibration | None, cache_dir,
                 observer, optical_gains, n_steps: int, burn_steps: int, turbulence: bool,
                 keep_step_series: bool, shared: dict | None = None):
        # ``shared``: calibrations already loaded by the batch, by cache key (read-only
        # objects: the jobs of a batch may share them)
        shared = {} if shared is None else shared
        t0 = time.perf_counter()
        if calibration is None:
            key = calibration_key(cfg)
            if key not in shared:
                shared[key] = calibrate(cfg, cache_dir=cache_dir)
            calibration = shared[key]
            self.t_cal = time.perf_counter() - t0
        else:
            self.t_cal = 0.0
        cal = self.cal = calibration
        self.cfg = cfg
        run = cfg.run
        self.n_sub = cfg.rate_ratio
        self.dt = cfg.step_s
        self.n_steps = n_steps
        self.burn_steps = burn_steps
        self.turbulence = turbulence
        self.keep_step_series = keep_step_series
        self.two = run.stages == 2
        self.fast = run.fidelity == "fast"
        pupil = cal.pupil
        self.mask = pupil.mask
        self.observer = observer
        self.want_r1 = observer is not None and hasattr(observer, "stage1_residual")
        self.want_r2 = observer is not None and hasattr(observer, "stage2_residual")
        self.want_frames = observer is not None and hasattr(observer, "science_frame")
        self.want_residual = observer is not None and hasattr(observer, "science_residual")
        _, rng_n1, rng_n2 = job_seeds(run.seed)
        self.ph1 = photons_per_subap_frame(cfg, 1)
        self.ph2 = photons_per_subap_frame(cfg, 2)
        self.rng1 = rng_n1 if run.noise else None
        self.rng2 = rng_n2 if run.noise else None
        self.ron1 = cfg.stage1.ron_e if run.noise else 0.0
        self.ron2 = cfg.stage2.ron_e if run.noise else 0.0
        s1 = cal.stage1
        self.s1 = s1
        self.s2 = cal.stage2
        self.dm2_mirror = cal.stage2.dm      # DM2 on the full pupil (both paths)
        if self.two and self.fast:
            ckey = "coarse-" + coarse_stage2_key(cfg)
            if ckey not in shared:
                coarse = make_pupil(pupil.diameter_m, pupil.obstruction_m,
                                    pupil.n // cfg.fast.pyramid_binning)
                shared[ckey] = (calibrate_coarse_stage2(cfg, cache_dir=cache_dir),
                                coarse.mask, sampling_operator(pupil, coarse))
            self.s2, self.mask_c, self.sample_op = shared[ckey]
            self.opd_c = np.zeros(self.mask_c.shape)
            if self.dm2_mirror.n_valid != self.s2.dm.n_valid:
                raise RuntimeError("fast path: the binned-pupil DM2 has a different set of "
                                   "valid actuators")
        self.ctl1 = DelayedIntegrator(s1.basis.n_modes, cfg.stage1.gain,
                                      cfg.stage1.delay_frames)
        self.ctl2 = DelayedIntegrator(self.s2.basis.n_modes, cfg.stage2.gain,
                                      cfg.stage2.delay_frames)
        self.R2 = self.s2.reconstructor
        self.R2mv = None
        self.og_used = None
        if self.two and cfg.stage2.optical_gain_compensation:
            from caosweep.engine.optical_gains import (
                compensated_reconstructor,
                estimate_optical_gains,
            )
            self.og_used = np.asarray(optical_gains, dtype=np.float64) \
                if optical_gains is not None \
                else estimate_optical_gains(cfg, calibration=cal).gains
            self.R2 = compensated_reconstructor(self.s2.reconstructor, self.og_used)
            self.R2mv = MatVec32(self.R2)
        # run.anti_aliasing: each WFS sees its input low-passed to its DM's band
        # (optics.spatial_filter.PhaseLowPass; the error budget's aliasing switch)
        self.lowpass1 = self.lowpass2 = None
        if run.anti_aliasing:
            d_m = cfg.telescope.diameter_m
            self.lowpass1, self.lowpass2 = (
                make_phase_lowpass(self.mask, pupil.pixel_m,
                                   d_m / (cfg.stage(i).n_act - 1)) for i in (1, 2))
        self.dm1 = np.zeros(pupil.n_valid)
        self.dm2 = np.zeros(pupil.n_valid)
        self.acc1 = np.zeros(pupil.n_valid)
        self.opd_map = np.zeros(self.mask.shape)
        self.cam = make_science_camera(pupil, cfg.science.wavelength_m,
                                       cfg.science.sampling_px_per_lambda_d,
                                       cfg.science.field_lambda_d)
        self.psf_every = cfg.fast.psf_every_steps if self.fast else cfg.science.psf_every_steps
        self.gauss_e = cfg.fast.gaussian_photon_noise_above_e if self.fast else 0.0
        self.psf_sum = None
        self.coro_sum = None
        self.segments = SegmentedExposure.for_job(cfg, self.cam, burn_steps, n_steps)
        self.n_psf = 0
        self.wfe_1 = np.zeros(n_steps)
        self.wfe_2 = np.full(n_steps, np.nan)
        self.status, self.message, self.diverged_at = "ok", "", None
        self.turb_var_sum = 0.0
        self.done = n_steps

    def _stage2_signal(self, r2: np.ndarray) -> np.ndarray:
        """Stage-2 modal measurement of the residual ``r2`` (pupil pixels)."""
        s2 = self.s2
        if self.lowpass2 is not None:
            r2 = self.lowpass2.filter_pupil(r2)
        if not self.fast:
            self.opd_map[self.mask] = r2
            sig = s2.wfs.measure(self.opd_map, self.ph2, self.rng2, self.ron2, self.gauss_e)
            return s2.reconstruct(sig) if self.R2mv is None else self.R2mv(sig)
        # fast path: the residual sampled on the pupil binned by b (optics.pupil)
        self.opd_c[self.mask_c] = self.sample_op @ r2
        return s2.reconstruct(s2.wfs.measure(self.opd_c, self.ph2, self.rng2, self.ron2,
                                             self.gauss_e))

    def step(self, k: int, phi: np.ndarray, wfe_turb: np.ndarray) -> bool:
        """Advance by step ``k`` with the turbulence ``phi`` (pupil pixels); False once the
        job has stopped (diverged)."""
        n_sub = self.n_sub
        r1 = np.empty(phi.size)
        self.wfe_1[k] = add_std_accumulate(phi, self.dm1, r1, self.acc1)
        if self.want_r1 and k >= self.burn_steps:
            self.observer.stage1_residual(k, r1)
        final = r1
        if self.two:
            r2 = np.empty(r1.size)
            self.wfe_2[k] = add_std(r1, self.dm2, r2)
            if self.want_r2 and k >= self.burn_steps:
                self.observer.stage2_residual(k, r2)
            final = r2
            u2 = self.ctl2.step(self._stage2_signal(r2))
            self.dm2 = self.dm2_mirror.surface_m(self.s2.commands(u2))
        if k % n_sub == n_sub - 1:                   # end of a stage-1 frame
            r1_mean = self.acc1 / n_sub
            self.opd_map[self.mask] = r1_mean if self.lowpass1 is None \
                else self.lowpass1.filter_pupil(r1_mean)
            m1 = self.s1.reconstruct(self.s1.wfs.measure(self.opd_map, self.ph1,
                                                         self.rng1, self.ron1, self.gauss_e))
            u1 = self.ctl1.step(m1)
            self.dm1 = self.s1.dm.surface_m(self.s1.commands(u1))
            self.acc1[:] = 0.0
            if not self._check_divergence(k, wfe_turb):
                return False
        if k >= self.burn_steps and (k + 1) % self.psf_every == 0:
            if self.want_residual:
                self.observer.science_residual(k, final, phi)
            self.opd_map[self.mask] = final
            psf, coro = self.cam.images(self.opd_map)
            if self.want_frames:
                self.observer.science_frame(k, psf, coro)
            if self.psf_sum is None:
                self.psf_sum, self.coro_sum = psf.copy(), coro.copy()
            else:
                self.psf_sum += psf
                self.coro_sum += coro
            self.segments.add(k, psf, coro)
            self.n_psf += 1
        return True

    def _check_divergence(self, k: int, wfe_turb: np.ndarray) -> bool:
        """The divergence tests at the end of a stage-1 frame (see DIVERGENCE_* and docs):
        not finite, far above the turbulence, or no correction over the last window of
        frames (an unstable integrator saturates the WFS and limit-cycles at about the
        turbulence level instead of growing).  False (and the status set) if diverged."""
        n_sub, two = self.n_sub, self.two
        wfe_1, wfe_2 = self.wfe_1, self.wfe_2
        frame = k // n_sub
        self.turb_var_sum += wfe_turb[k] ** 2
        worst = max(wfe_1[k], wfe_2[k] if two else 0.0)
        reason = ""
        if not np.isfinite(worst):
            reason = "residual is not finite"
        elif frame >= DIVERGENCE_MIN_FRAMES and self.turbulence:
            turb_rms = np.sqrt(self.turb_var_sum / (frame + 1))
            w0 = k + 1 - DIVERGENCE_WINDOW_FRAMES * n_sub
            win_res = max(np.sqrt(np.mean(wfe_1[w0:k + 1] ** 2)),
                          np.sqrt(np.mean(wfe_2[w0:k + 1] ** 2)) if two else 0.0)
            win_turb = np.sqrt(np.mean(wfe_turb[w0:k + 1] ** 2))
            factor = self.cfg.run.divergence_factor
            if worst > DIVERGENCE_BLOWUP * turb_rms:
                reason = (f"residual {worst * 1e9:.0f} nm RMS exceeded {DIVERGENCE_BLOWUP:g} x "
                          f"the turbulence")
            elif win_res > factor * win_turb:
                reason = (f"no correction: residual {win_res * 1e9:.0f} nm RMS over the last "
                          f"{DIVERGENCE_WINDOW_FRAMES} stage-1 frames >= "
                          f"{factor:g} x the turbulence "
                          f"({win_turb * 1e9:.0f} nm)")
        if reason:
            self.status = "diverged"
            self.diverged_at = (k + 1) * self.dt
            self.message = f"{reason} at t = {self.diverged_at:.4f} s"
            self.done = k + 1
            return False
        return True

    def result(self, wfe_turb_all: np.ndarray, loop_wall: float, wall: float) -> JobResult:
        cfg, run, n_sub, two = self.cfg, self.cfg.run, self.n_sub, self.two
        done = self.done
        wfe_turb, wfe_1, wfe_2 = wfe_turb_all, self.wfe_1, self.wfe_2
        sl = slice(min(self.burn_steps, max(done - 1, 0)), done)

        def rms_nm(series):
            v = series[sl]
            return float(np.sqrt(np.mean(v ** 2)) * 1e9) if v.size else float("nan")

        wfe_t, wfe_s1 = rms_nm(wfe_turb), rms_nm(wfe_1)
        wfe_s2 = rms_nm(wfe_2) if two else float("nan")
        cam = self.cam
        sep, contrast, contrast_mean = np.zeros(0), None, None
        psf_long = coro_long = None
        c40 = float("nan")
        annuli = {}
        if self.n_psf and self.status == "ok":
            psf_long = self.psf_sum / self.n_psf
            coro_long = self.coro_sum / self.n_psf
            sep, contrast, contrast_mean = contrast_curve(
                coro_long, psf_long.max(), cam.radius_lambda_d,
                width_lambda_d=cfg.science.annulus_width_lambda_d,
                r_max_lambda_d=cfg.science.field_lambda_d)
            sep_40 = cfg.science.contrast_separation_mas / cam.lambda_over_d_mas
            c40 = float(np.interp(sep_40, sep, contrast))
            for name, (a, b) in ANNULI_LAMBDA_D.items():
                m = annulus_mask(cam.radius_lambda_d, a, b)
                annuli[name] = float(coro_long[m].mean() / psf_long.max())
        frames_done = done // n_sub
        series = np.column_stack([wfe_turb[:done], wfe_1[:done], wfe_2[:done]])
        return JobResult(
            status=self.status, message=self.message, diverged_at_s=self.diverged_at,
            stages=run.stages, seed=run.seed,
            wfe_turbulence_nm=wfe_t, wfe_stage1_nm=wfe_s1, wfe_stage2_nm=wfe_s2,
            wfe_nm=wfe_s2 if two else wfe_s1,
            stage1_photons_per_subap_frame=self.ph1, stage2_photons_per_subap_frame=self.ph2,
            gain1=cfg.stage1.gain, gain2=cfg.stage2.gain,
            separation_lambda_d=np.asarray(sep), contrast=contrast,
            contrast_mean=contrast_mean, contrast_40mas=c40, annulus_mean_contrast=annuli,
            psf=psf_long, coronagraphic_psf=coro_long, strehl=float(psf_long.max())
            if psf_long is not None else float("nan"),
            lambda_over_d_mas=cam.lambda_over_d_mas, n_psf=self.n_psf,
            stage1_frames=frames_done,
            wfe_series_nm=series[:frames_done * n_sub].reshape(frames_done, n_sub, 3)
            .mean(axis=1) * 1e9 if frames_done else np.zeros((0, 3)),
            wfe_step_series_nm=series * 1e9 if self.keep_step_series else None,
            optical_gain_compensation=self.og_used is not None,
            stage2_optical_gains=self.og_used,
            calibration_key=self.cal.key, calibration_wall_s=self.t_cal,
            loop_wall_s=loop_wall, wall_s=wall,
            **self.segments.errors((wfe_2 if two else wfe_1)[sl], self.status == "ok"))
