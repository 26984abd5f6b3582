"""Spec -> jobs: deterministic expansion, content keys and seeds.

- The grid is the Cartesian product of the axes in ``caosweep.params.AXES`` order (the last axis
  varies fastest); job ``index`` is the position in that product.
- Each job's configuration is the spec's base configuration with the job's parameters applied
  (validated like any configuration).  Its **key** is a hash of that resolved configuration
  (which includes duration, burn-in and seed) and of the package version, so the same job gives
  the same key in any run, and a changed job gets a new key.
- **Seeds** (``SeedSequence(root_seed, spawn_key=(0,))``): every job of a sweep shares one
  seed ("common random numbers"): jobs that differ in magnitude, split, gains or stages see the
  same turbulence realisation (for another r0, the same random phases scaled by r0^(-5/6)), so
  heatmaps and curves compare designs, not realisations.  A seed never depends on the worker or
  the order of execution; change ``sweep.seed`` for another realisation.
- **Gain factors** (``gain1_factor`` / ``gain2_factor``): the individual optimum of each stage
  is searched first, per flux point (magnitude, r0, beam): phase "search1" runs stage 1 alone
  over ``gain_search1`` and keeps the gain of lowest stage-1 WFE; phase "search2" runs the CAO
  with that stage-1 gain over ``gain_search2`` and keeps the gain of lowest final WFE (the
  paper's Sec. 3.1 individual optimisation).  The grid jobs then use ``factor x optimum``.
  Search jobs are jobs of the same sweep and are stored with ``kind`` = search1/search2.
- **Bounded search** (``sweep.gain_optimizer = "bounded"``, sweep.gainsearch): the same two
  phases, each a golden-section search (sweep.optimize) per flux point instead of a grid;
  with ``rate_search2`` the stage-2 search runs at each rate and the CAO grid jobs use the
  rate (and gain) of lowest WFE (job parameter ``rate2``).
- **Target error** (``sweep.target_rel_stderr``): grid jobs then run with a duration ladder
  (sweep.executor.run_adaptive_batch) and get their own key (:func:`adaptive_key`).
- **Error budget** (``sweep.outputs = ["budget"]``): after the grid, one budget job per flux
  point and section (:func:`budget_jobs`; ``kind`` = "budget"), with the gains of the best
  finished grid job there.  Its key (:func:`budget_key`) differs from that of the simulation
  of the same configuration.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from caosweep import __version__
from caosweep.config import ConfigError, SystemConfig, apply_overrides
from caosweep.engine import screens as _screens
from caosweep.keys import content_key
from caosweep.params import AXES, FLUX_POINT, JobParams, config_overrides, params_of_config
from caosweep.sweep.spec import SpecError, SweepSpec


@dataclass(frozen=True)
class Job:
    """One simulation of a sweep."""

    index: int
    kind: str                          # "grid", "search1", "search2", "joint" or "budget"
    params: JobParams                  # mag, r0, beam, split, gain1, gain2, stages, factors
    axis_index: dict                   # axis name -> index on the axis (grid jobs)
    seed: int
    config: SystemConfig = field(repr=False, compare=False)
    key: str = ""


def job_seed(root_seed: int, stream: int = 0) -> int:
    """Seed of the jobs of a sweep (common random numbers: one stream for every job)."""
    ss = np.random.SeedSequence(root_seed, spawn_key=(stream,))
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def job_key(cfg: SystemConfig) -> str:
    """Content key of a job: its resolved configuration, the package version and the
    turbulence screen model (``caosweep.engine.screens.SCREENS_VERSION``: a result of
    another screen model is never reused); not its kind: a grid job identical to a search
    job is the same simulation and runs once."""
    return content_key(f"{_code_version()}|{cfg.to_json()}", 20)


def _code_version() -> str:
    """The package version and the screen model, as the keys of jobs include them."""
    return f"{__version__}|screens{_screens.SCREENS_VERSION}"


def adaptive_key(cfg: SystemConfig, target_rel_stderr: float) -> str:
    """Content key of a grid job run to ``sweep.target_rel_stderr`` (its duration is that
    of ``cfg`` at most): distinct from the key of the plain job of the same configuration."""
    return content_key(f"{_code_version()}|{cfg.to_json()}|target_rel_stderr="
                       f"{target_rel_stderr!r}", 20)


def _beam_params(spec: SweepSpec, point: dict) -> dict:
    if "beam" in point:
        b = point["beam"]
        if b == "dichroic":
            return {"beam": "dichroic", "split": spec.base.beam.split}
        return {"beam": "grey", "split": float(b.split(":")[1])}
    if "split" in point:
        return {"beam": "grey", "split": point["split"]}
    return {"beam": spec.base.beam.mode, "split": spec.base.beam.split}


def make_job(spec: SweepSpec, index: int, kind: str, params: dict, axis_index: dict) -> Job:
    """Build one job: its configuration, seed and key.  A stage-1-alone job runs with the
    base stage-2 gain whatever the grid says (it is unused), so that it shares its key with
    the identical stage-1 search job."""
    seed = job_seed(spec.seed)
    if params["stages"] == 1:
        params = dict(params, gain2=spec.base.stage2.gain,
                      controller2=spec.base.stage2.controller)
    duration, burn_in = spec.duration_s, spec.burn_in_s
    if kind in ("search1", "search2") and spec.search_duration is not None:
        # shorter gain searches (sweep.search_duration_s; the fast path's default)
        duration = spec.search_duration
        burn_in = min(burn_in, duration / 2)
    o = dict(config_overrides(params), **{"run.duration_s": duration,
                                          "run.burn_in_s": burn_in, "run.seed": seed})
    if params.get("rate2") is not None:           # rate_search2 (sweep.gainsearch)
        o["stage2.rate_hz"] = params["rate2"]
    try:
        cfg = apply_overrides(spec.base, o)
    except ConfigError as exc:
        raise SpecError(f"{spec.path}: job {index} ({kind}): {exc}") from None
    key = job_key(cfg) if kind != "grid" or spec.target_rel_stderr is None \
        else adaptive_key(cfg, spec.target_rel_stderr)
    return Job(index=index, kind=kind, params=dict(params), axis_index=dict(axis_index),
               seed=seed, config=cfg, key=key)


def grid_points(spec: SweepSpec) -> list[tuple[dict, dict]]:
    """(values, indices) of every grid point, last axis fastest."""
    names = [a for a in AXES if a in spec.axes]
    out = []
    ranges = [range(len(spec.axes[a])) for a in names]
    for idx in itertools.product(*ranges):
        values = {a: spec.axes[a][i] for a, i in zip(names, idx)}
        out.append((values, dict(zip(names, idx))))
    return out


def _base_params(spec: SweepSpec, values: dict) -> JobParams:
    """The parameters of the grid point ``values``: its axis values, the base
    configuration's values for the others (beam and split: :func:`_beam_params`)."""
    p = params_of_config(spec.base)
    p.update({k: v for k, v in values.items() if k in p and k not in ("beam", "split")})
    p.update(gain1_factor=values.get("gain1_factor", float("nan")),
             gain2_factor=values.get("gain2_factor", float("nan")))
    p.update(_beam_params(spec, values))
    return p


def flux_point(params: dict) -> tuple:
    """The parameters an individual gain optimum depends on."""
    return tuple(params[p] for p in FLUX_POINT)


def search_points(spec: SweepSpec) -> list[tuple[tuple, dict]]:
    """Distinct flux points (with their job parameters) needing an individual-optimum
    search, in grid order."""
    seen = {}
    for values, _ in grid_points(spec):
        p = _base_params(spec, values)
        fp = flux_point(p)
        if fp not in seen:
            seen[fp] = p
    return list(seen.items())


def search1_jobs(spec: SweepSpec, start: int) -> list[Job]:
    """Stage-1-alone gain search jobs (phase 1); empty unless gain1_factor is an axis."""
    if "gain1_factor" not in spec.axes:
        return []
    jobs = []
    for _, p in search_points(spec):
        for g in spec.gain_search1:
            q = dict(p, gain1=g, stages=1, gain1_factor=float("nan"),
                     gain2_factor=float("nan"), controller2=spec.base.stage2.controller)
            jobs.append(make_job(spec, start + len(jobs), "search1", q, {}))
    return jobs


def search2_jobs(spec: SweepSpec, start: int, opt1: dict[tuple, float]) -> list[Job]:
    """CAO stage-2 gain search jobs (phase 2) given the stage-1 optima ``opt1``."""
    if "gain2_factor" not in spec.axes:
        return []
    jobs = []
    for fp, p in search_points(spec):
        g1 = opt1.get(fp, p["gain1"])
        for g in spec.gain_search2:
            q = dict(p, gain1=g1, gain2=g, stages=2, gain1_factor=float("nan"),
                     gain2_factor=float("nan"), controller2=spec.base.stage2.controller)
            jobs.append(make_job(spec, start + len(jobs), "search2", q, {}))
    return jobs


def grid_jobs(spec: SweepSpec, opt1: dict | None = None, opt2: dict | None = None,
              rate2: dict | None = None) -> list[Job]:
    """The grid jobs (phase 3).  With gain factors, ``opt1`` / ``opt2`` give the optimum
    gain per flux point; the jobs' gains are factor x optimum (rounded to 1e-6).  ``rate2``
    (rate_search2): the chosen stage-2 rate per flux point, used by the CAO jobs."""
    jobs = []
    for i, (values, idx) in enumerate(grid_points(spec)):
        p = _base_params(spec, values)
        fp = flux_point(p)
        # a flux point whose every search job diverged or failed falls back to the lowest
        # searched gain (the most robust choice); the optimum table (/optima) shows NaN there
        if "gain1_factor" in values:
            if opt1 is None:
                raise KeyError("stage-1 optima not known yet")
            p["gain1"] = round(values["gain1_factor"] * opt1.get(fp, min(spec.gain_search1)), 6)
        if "gain2_factor" in values:
            if opt2 is None:
                raise KeyError("stage-2 optima not known yet")
            p["gain2"] = round(values["gain2_factor"] * opt2.get(fp, min(spec.gain_search2)), 6)
        if rate2 and p["stages"] == 2 and fp in rate2:
            p["rate2"] = rate2[fp]
        jobs.append(make_job(spec, i, "grid", p, idx))
    return jobs


def n_grid_jobs(spec: SweepSpec) -> int:
    n = 1
    for v in spec.axes.values():
        n *= len(v)
    return n


def budget_key(cfg: SystemConfig) -> str:
    """Content key of the error-budget job of ``cfg``: like :func:`job_key`, but distinct
    from the key of the simulation of the same configuration."""
    return content_key(f"budget|{_code_version()}|{cfg.to_json()}", 20)


def budget_jobs(spec: SweepSpec, grid: list[Job], wfe_nm: dict[str, float],
                start: int) -> list[Job]:
    """The error-budget jobs of ``sweep.outputs = ["budget"]`` (empty without it).

    Per flux point (magnitude, r0, beam, split; in grid order), at most two jobs: the CAO
    budget (stages 2) with the configuration of the finished CAO grid job of lowest
    ``wfe_nm`` there, and the stage-1 budget (stages 1) with that of the stage-1-alone grid
    job of lowest ``wfe_nm``, or, without one, the stage 1 of that best CAO job (the same
    loop: stage 1 does not see stage 2).  ``wfe_nm``: key -> final WFE of the finished ok
    grid jobs (others absent or NaN).  Deterministic: a resumed sweep finds the same jobs.
    """
    if "budget" not in spec.outputs:
        return []
    best: dict[tuple, tuple[float, Job]] = {}
    for j in grid:
        w = wfe_nm.get(j.key, math.nan)
        if not math.isfinite(w):
            continue
        k = (flux_point(j.params), int(j.params["stages"]))
        if k not in best or w < best[k][0]:
            best[k] = (w, j)
    jobs = []
    for fp in dict.fromkeys(flux_point(j.params) for j in grid):
        for stages in (1, 2):
            src = best.get((fp, stages)) or (best.get((fp, 2)) if stages == 1 else None)
            if src is None:
                continue
            j = make_job(spec, start + len(jobs), "budget", dict(src[1].params, stages=stages),
                         {})
            jobs.append(replace(j, key=budget_key(j.config)))
    return jobs


def n_budget_jobs(spec: SweepSpec) -> int:
    """How many budget jobs the whole grid gives at most (for the progress estimate)."""
    if "budget" not in spec.outputs:
        return 0
    stages = spec.axes.get("stages", [spec.base.run.stages])
    return len(search_points(spec)) * (2 if 2 in stages else 1)
