"""The lock-step loop of a batch and the composition of one job (docs/ARCHITECTURE.md "One
job, as data"; the timing is in :mod:`caosweep.engine.loop`).

:func:`run_lockstep` evaluates the shared turbulence once per step and hands it to every
job of the batch; a :class:`JobLoop` is one job: its two :mod:`~caosweep.engine.stage`
objects, its :class:`~caosweep.engine.long_exposure.ScienceAccumulator`, its
:class:`~caosweep.engine.divergence.DivergenceMonitor` and its WFE series, assembled into a
:class:`~caosweep.engine.result.JobResult` at the end.  The optical gains of a compensated
stage 2 are given, or computed by the ``estimate_gains`` callable (the public
:func:`caosweep.engine.loop.simulate_batch` passes the optical-gain estimate, which itself
runs this loop: this module imports neither).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from caosweep.config import SystemConfig
from caosweep.engine.calibration import (
    Calibration,
    calibrate,
    calibrate_coarse_stage2,
    calibration_key,
    coarse_stage2_key,
)
from caosweep.engine.divergence import DivergenceMonitor
from caosweep.engine.long_exposure import ScienceAccumulator
from caosweep.engine.result import JobResult, WfeSeries, job_result
from caosweep.engine.screens import cached_atmosphere
from caosweep.engine.stage import make_stage1, make_stage2
from caosweep.engine.stats import SegmentedExposure
from caosweep.keys import cache_root
from caosweep.optics.kernels import pupil_std
from caosweep.optics.pupil import make_pupil, sampling_operator
from caosweep.optics.science import make_science_camera

#: ``estimate_gains(cfg, calibration) -> (n_modes,)`` optical gains of a compensated job.
GainEstimator = Callable[[SystemConfig, Calibration], np.ndarray]


def job_seeds(seed: int) -> tuple[np.random.SeedSequence, np.random.Generator,
                                  np.random.Generator]:
    """Independent streams for the turbulence (a SeedSequence: the screens may come from the
    cache), the stage-1 noise and the stage-2 noise, spawned from one ``SeedSequence(seed)``
    so a job gives the same numbers in any process."""
    ss = np.random.SeedSequence(seed)
    a, b, c = ss.spawn(3)
    return a, np.random.default_rng(b), np.random.default_rng(c)


def screens_cache_dir(cache_dir):
    """Folder of cached phase screens: ``<calibration cache>/screens``, or None when
    ``$CAOSWEEP_SCREEN_CACHE`` is "0" (always regenerate)."""
    if os.environ.get("CAOSWEEP_SCREEN_CACHE", "1") == "0":
        return None
    return cache_root(cache_dir) / "screens"


def _hook(observer, name: str):
    return getattr(observer, name, None) if observer is not None else None


class JobLoop:
    """One job of a batch: :meth:`step` advances it by one stage-2 step, :meth:`result`
    assembles its :class:`JobResult`.  Built by :func:`build_job`."""

    def __init__(self, cfg: SystemConfig, stage1, stage2, science: ScienceAccumulator,
                 monitor: DivergenceMonitor, series: WfeSeries, burn_steps: int,
                 observer=None, result_fields: dict | None = None):
        self.cfg = cfg
        self.stage1, self.stage2 = stage1, stage2          # stage2 None: stage 1 alone
        self.science = science
        self.monitor = monitor
        self.series = series
        self.burn_steps = burn_steps
        self._on_r1 = _hook(observer, "stage1_residual")
        self._on_r2 = _hook(observer, "stage2_residual")
        # keyword arguments of result.job_result fixed at the start (keep_step_series,
        # optical_gains, calibration_key, calibration_wall_s)
        self.result_fields = dict(result_fields or {})

    def step(self, k: int, phi: np.ndarray, wfe_turb: np.ndarray) -> bool:
        """Advance by step ``k`` with the turbulence ``phi`` (pupil pixels [m]); False once
        the job has stopped (diverged)."""
        s = self.series
        r1 = np.empty(phi.size)
        s.stage1[k] = self.stage1.residual(phi, r1)
        after_burn = k >= self.burn_steps
        if self._on_r1 is not None and after_burn:
            self._on_r1(k, r1)
        final = r1
        if self.stage2 is not None:
            r2 = np.empty(r1.size)
            s.stage2[k] = self.stage2.residual(r1, r2)
            if self._on_r2 is not None and after_burn:
                self._on_r2(k, r2)
            final = r2
            self.stage2.end_step(k, r2)
        if self.stage1.end_step(k, r1):                  # end of a stage-1 frame
            if not self.monitor.check(k, wfe_turb, s.stage1,
                                      s.stage2 if self.stage2 is not None else None):
                s.done = self.monitor.steps_done
                return False
        self.science.step(k, final, phi)
        return True

    def result(self, wfe_turb: np.ndarray, loop_wall: float, wall: float) -> JobResult:
        """The job's :class:`JobResult` (``wfe_turb``: the batch's turbulence series [m];
        walls: this job's share of the batch's [s])."""
        return job_result(self.cfg, self.series, wfe_turb, self.burn_steps, self.monitor,
                          self.science, loop_wall_s=loop_wall, wall_s=wall,
                          **self.result_fields)


def _calibrations(cfg: SystemConfig, calibration: Calibration | None, cache_dir,
                  shared: dict):
    """(calibration, fast-path coarse stage 2 and sampling operator or None, wall [s] of
    loading/building the calibration; 0 if given).  ``shared``: the batch's calibrations
    by cache key (read-only objects, shared by its jobs)."""
    t0 = time.perf_counter()
    t_cal = 0.0
    if calibration is None:
        key = calibration_key(cfg)
        if key not in shared:
            shared[key] = calibrate(cfg, cache_dir=cache_dir)
        calibration = shared[key]
        t_cal = time.perf_counter() - t0
    coarse = None
    if cfg.run.stages == 2 and cfg.run.fidelity == "fast":
        ckey = "coarse-" + coarse_stage2_key(cfg)
        if ckey not in shared:
            pupil = calibration.pupil
            binned = make_pupil(pupil.diameter_m, pupil.obstruction_m,
                                pupil.n // cfg.fast.pyramid_binning)
            shared[ckey] = (calibrate_coarse_stage2(cfg, cache_dir=cache_dir),
                            sampling_operator(pupil, binned))
        coarse = shared[ckey]
    return calibration, coarse, t_cal


def build_job(cfg: SystemConfig, calibration: Calibration | None, cache_dir, observer,
              optical_gains, estimate_gains: GainEstimator | None, n_steps: int,
              burn_steps: int, turbulence: bool, keep_step_series: bool,
              shared: dict) -> JobLoop:
    """The :class:`JobLoop` of ``cfg`` in a batch of ``n_steps`` steps (see
    :func:`run_lockstep` for the arguments)."""
    cal, coarse, t_cal = _calibrations(cfg, calibration, cache_dir, shared)
    run = cfg.run
    two = run.stages == 2
    _, rng1, rng2 = job_seeds(run.seed)
    og = None
    if two and cfg.stage2.optical_gain_compensation:
        if optical_gains is None and estimate_gains is None:
            raise ValueError("stage2.optical_gain_compensation: the optical gains are "
                             "needed (given, or an estimator)")
        og = np.asarray(optical_gains, dtype=np.float64) if optical_gains is not None \
            else estimate_gains(cfg, cal)
    stage2 = make_stage2(cfg, cal, rng2, coarse, og) if two else None
    sci = cfg.science
    camera = make_science_camera(cal.pupil, sci.wavelength_m, sci.sampling_px_per_lambda_d,
                                 sci.field_lambda_d)
    every = cfg.fast.psf_every_steps if run.fidelity == "fast" else sci.psf_every_steps
    return JobLoop(cfg, make_stage1(cfg, cal, rng1), stage2,
                   ScienceAccumulator(camera, every, burn_steps, observer,
                                      SegmentedExposure.for_job(cfg, camera, burn_steps,
                                                                n_steps)),
                   DivergenceMonitor(cfg.rate_ratio, cfg.step_s, run.divergence_factor,
                                     turbulence),
                   WfeSeries.empty(n_steps), burn_steps, observer,
                   result_fields={"keep_step_series": keep_step_series,
                                  "optical_gains": og, "calibration_key": cal.key,
                                  "calibration_wall_s": t_cal})


def run_lockstep(cfgs: list[SystemConfig], calibrations: list | None = None,
                 cache_dir=None, progress: Callable[[float], None] | None = None,
                 turbulence: bool = True,
                 disturbance: Callable[[float], np.ndarray] | None = None,
                 observers: list | None = None, keep_step_series: bool = False,
                 optical_gains: list | None = None,
                 estimate_gains: GainEstimator | None = None) -> list[JobResult]:
    """Run jobs that share one turbulence in lock step (the arguments and the timing are
    those of :func:`caosweep.engine.loop.simulate_batch`; the jobs' turbulence groups are
    not checked here).  A compensated stage 2 without gains in ``optical_gains`` takes
    ``estimate_gains(cfg, calibration)``; without an estimator that is a ValueError."""
    t_start = time.perf_counter()
    n_jobs = len(cfgs)
    if n_jobs == 0:
        return []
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
    members = [build_job(c, cal, cache_dir, obs, og, estimate_gains, n_steps, burn_steps,
                         turbulence, keep_step_series, shared)
               for c, cal, obs, og in zip(cfgs, calibrations, observers, optical_gains)]
    pupil = members[0].science.camera.pupil
    mask = pupil.mask
    rng_atm = job_seeds(run.seed)[0]
    atm = cached_atmosphere(cfg0.atmosphere, pupil.n, pupil.pixel_m, rng_atm,
                            screens_cache_dir(cache_dir)) \
        if (turbulence and disturbance is None) else None
    window = atm.pupil_window(mask) if atm is not None else None
    phi_buf = np.empty(pupil.n_valid)
    wfe_turb = np.zeros(n_steps)
    t_loop = time.perf_counter()
    active = list(members)
    for k in range(n_steps):
        if atm is not None:
            phi = window.opd_m(k * dt, out=phi_buf)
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
