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

Where it is (docs/ARCHITECTURE.md "One job, as data"): this module is the public entry
(:func:`simulate`, :func:`simulate_batch`) and supplies the optical-gain estimate of a
compensated job whose gains are not given; the lock-step loop and the composition of a job
are :mod:`caosweep.engine.lockstep`, the stages (measure -> reconstruct -> control -> DM)
:mod:`caosweep.engine.stage`, the long exposures :mod:`caosweep.engine.long_exposure`, the
divergence test :mod:`caosweep.engine.divergence` and the result's assembly
:func:`caosweep.engine.result.job_result`.  Import order: loop -> optical_gains -> lockstep
(no cycle: the optical-gain runs use the lock-step loop directly).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict

import numpy as np

from caosweep.config import SystemConfig
from caosweep.engine.calibration import Calibration
from caosweep.engine.lockstep import job_seeds, run_lockstep, screens_cache_dir  # noqa: F401
from caosweep.engine.optical_gains import estimate_optical_gains
from caosweep.engine.result import JobResult
from caosweep.keys import content_key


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
    if cfgs and len({turbulence_group(c) for c in cfgs}) != 1:
        raise ValueError("simulate_batch: the jobs must share one turbulence "
                         "(atmosphere, telescope, seed, duration, burn-in and rates)")
    return run_lockstep(cfgs, calibrations=calibrations, cache_dir=cache_dir,
                        progress=progress, turbulence=turbulence, disturbance=disturbance,
                        observers=observers, keep_step_series=keep_step_series,
                        optical_gains=optical_gains, estimate_gains=_estimate_gains(cache_dir))


def _estimate_gains(cache_dir):
    """The gains of a compensated job whose gains are not given: estimated at its operating
    point with its calibration (:func:`caosweep.engine.optical_gains.estimate_optical_gains`)."""
    def estimate(cfg: SystemConfig, calibration: Calibration) -> np.ndarray:
        return estimate_optical_gains(cfg, calibration=calibration, cache_dir=cache_dir).gains

    return estimate
