"""One job with its optional outputs, above the loop: what the sweep's workers run.

:func:`run_jobs` runs jobs that share one turbulence (a batch, engine.loop.turbulence_group)
and returns one :class:`JobOutputs` each; :func:`run_job` is a batch of one.  ``outputs``
(the sweep's ``sweep.outputs``) may ask for

- "speckle": the streaming speckle autocorrelation of the coronagraphic frames
  (:func:`caosweep.engine.speckle.make_speckle_observer`, an observer of the loop), as
  :func:`caosweep.engine.speckle.speckle_arrays`;
- "optical_gains": the stage-2 pyramid optical gains at the job's operating point
  (:func:`caosweep.engine.optical_gains.estimate_optical_gains`; CAO jobs only).

Both only for a job whose loop ended "ok".  A budget job (``budget=True``; the sweep's
"budget" phase) is the error budget of the section ``run.stages`` selects
(:func:`caosweep.engine.budget.run_budget`) instead of one loop.

Exceptions are not caught here: the sweep records them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from caosweep.config import SystemConfig
from caosweep.engine.result import JobResult


@dataclass
class JobOutputs:
    """What one job produced: the loop's ``result`` (None for a budget job), the
    ``speckle`` arrays and the ``optical_gains`` (an engine.optical_gains.OpticalGains)
    when asked for and the loop ended "ok", the ``budget`` (engine.budget.Budget) of a
    budget job and its wall time ``budget_wall_s`` [s]."""

    result: JobResult | None = None
    speckle: dict[str, np.ndarray] | None = None
    optical_gains: object | None = None
    budget: object | None = None
    budget_wall_s: float = 0.0


def _observer(cfg: SystemConfig, outputs: tuple[str, ...]):
    if "speckle" not in outputs:
        return None
    from caosweep.engine.speckle import make_speckle_observer

    return make_speckle_observer(cfg)


def _results(cfgs: list[SystemConfig], observers: list, cache_dir) -> list[JobResult]:
    """The :class:`JobResult` of each job of a batch, by fidelity (``run.fidelity``).

    This is the one dispatch on the fidelity: "physical" and "fast" are both the closed
    loop, run in lock step (:func:`caosweep.engine.loop.simulate_batch`, looked up on its
    module at each call); "analytic" jobs are the Fourier-domain model
    (:func:`caosweep.analytic.simulate`, issue 18: no time series, so no observer), one by
    one.  Results come back in the batch's order."""
    results: list[JobResult | None] = [None] * len(cfgs)
    loop_jobs = [i for i, c in enumerate(cfgs) if c.run.fidelity != "analytic"]
    for i, c in enumerate(cfgs):
        if c.run.fidelity == "analytic":
            from caosweep.analytic import simulate as analytic_simulate

            results[i] = analytic_simulate(c, cache_dir=cache_dir)
    if loop_jobs:
        from caosweep.engine import loop  # not imported by workers of analytic jobs

        batch = loop.simulate_batch([cfgs[i] for i in loop_jobs], cache_dir=cache_dir,
                                    observers=[observers[i] for i in loop_jobs])
        for i, r in zip(loop_jobs, batch):
            results[i] = r
    return results


def _with_outputs(cfg: SystemConfig, result: JobResult, observer, outputs: tuple[str, ...],
                  cache_dir) -> JobOutputs:
    out = JobOutputs(result=result)
    if result.status != "ok":
        return out
    if observer is not None:
        from caosweep.engine.speckle import speckle_arrays

        out.speckle = speckle_arrays(observer.result())
    if "optical_gains" in outputs and cfg.run.stages == 2:
        from caosweep.engine.optical_gains import estimate_optical_gains

        out.optical_gains = estimate_optical_gains(cfg, cache_dir=cache_dir)
    return out


def run_jobs(cfgs: list[SystemConfig], outputs: tuple[str, ...] = (), cache_dir=None
             ) -> list[JobOutputs]:
    """Run jobs that share one turbulence and their optional ``outputs`` (module
    docstring); one :class:`JobOutputs` per job, in order."""
    for c in cfgs:       # sweep.spec.check_outputs refuses these first, with the file's name
        if c.run.fidelity == "analytic" and {"speckle", "optical_gains"} & set(outputs):
            raise ValueError(f"outputs {sorted(outputs)}: speckle and optical_gains are not "
                             "available for analytic jobs (docs/ANALYTIC.md)")
    observers = [_observer(c, outputs) for c in cfgs]
    results = _results(list(cfgs), observers, cache_dir)
    return [_with_outputs(c, r, o, outputs, cache_dir)
            for c, r, o in zip(cfgs, results, observers)]


def run_job(cfg: SystemConfig, outputs: tuple[str, ...] = (), cache_dir=None,
            budget: bool = False) -> JobOutputs:
    """One job (:func:`run_jobs` of one), or with ``budget`` the error budget of the section
    ``cfg.run.stages`` selects (1: stage 1 alone, 2: the CAO)."""
    if budget:
        from caosweep.engine.budget import run_budget

        if cfg.run.fidelity == "analytic":
            raise ValueError("budget: the error budget of an analytic job is "
                             "caosweep.analytic.model.error_budget, not the physical one")

        t0 = time.perf_counter()
        b = run_budget(cfg, cache_dir=cache_dir, stages=(cfg.run.stages,))
        return JobOutputs(budget=b, budget_wall_s=time.perf_counter() - t0)
    return run_jobs([cfg], outputs, cache_dir)[0]
