"""Run a sweep: phases of jobs in parallel (joblib), one crash-safe results file.

The parent process is the only writer.  A worker returns a plain record; the parent first
writes it as a part file (atomic), then appends it to the .h5 and flushes.  On start, parts
not yet in the .h5 are appended; a results file that cannot be opened, or whose tables are
inconsistent, is rebuilt from the parts.  A job that raises becomes a "failed" record and the
sweep goes on; a diverged loop is an "diverged" record.

One run at a time: :meth:`SweepRunner.run` holds the results file's lock (store.lock) from
start to end; a second run on the same file stops with :class:`store.lock.LockHeld` before
touching anything.  A full disk: before every write to the .h5 the runner checks that the
disk (and the file-size limit, ``ulimit -f``) leaves room for it (twice the largest growth of
the file seen so far, plus :data:`WRITE_MARGIN_BYTES`); if not, or if a write fails, the
sweep stops with :class:`SweepStopped` (one line) and the same command resumes it later.
The check matters: HDF5 does not survive a failed write (the file is left damaged, the
process may even crash), while a part file fails cleanly (store.parts: written atomically).

Jobs that share one turbulence (engine.loop.turbulence_group: same r0, seed, duration...)
are sent to a worker together, up to ``batch_size`` at a time (``--batch``), and run in lock
step with their optional outputs (engine.job.run_jobs over engine.loop.simulate_batch): the
atmosphere is computed once per step for the batch, and each job's numbers are exactly those
it gives alone, whatever its batch.  The workers only turn engine.job.JobOutputs into
records (:func:`_record`).

With gain factor axes, the gain searches come first (sweep.gainsearch: rounds of search
jobs through :meth:`SweepRunner._execute`, then /optima), then the grid at factor x optimum.

With ``sweep.target_rel_stderr`` the grid jobs run through :func:`run_adaptive_batch`:
each at ``duration_s / 4``, then twice as long, up to ``duration_s``, until the standard error
of its WFE is at most that fraction of it (column ``duration_used_s``; every run starts from
t = 0, so a job costs up to 1.75x its longest run).

The optional output "budget" (``sweep.outputs``) is a last phase: once the grid is done,
one error budget (engine.budget, six loops for both sections) per flux point and section,
with the gains of the best finished grid job there (sweep.expand.budget_jobs), each budget
job stored like any job (kind "budget", store.hdf5.record_from_budget; resumed the same way).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from caosweep.keys import cache_root
from caosweep.params import AXES, FLUX_POINT, JOB_PARAMETERS
from caosweep.store import hdf5
from caosweep.store.heatmaps import write_heatmaps
from caosweep.store.lock import ResultsLock
from caosweep.store.parts import list_parts, parts_dir, read_part, write_part
from caosweep.store.provenance import provenance, text_hash
from caosweep.store.space import fmt_bytes, headroom_bytes
from caosweep.sweep.backends import job_pool
from caosweep.sweep.expand import (
    Job,
    budget_jobs,
    grid_jobs,
    n_budget_jobs,
    n_grid_jobs,
    search1_jobs,
)
from caosweep.sweep.gainsearch import estimate_jobs, run_gain_searches
from caosweep.sweep.spec import SpecError, SweepSpec

#: Room kept free beyond the expected growth of the .h5 by one write [bytes].
WRITE_MARGIN_BYTES = 128 * 1024
#: Analytic jobs (tenths of a second each) go to a worker at least this many at a time:
#: one task and one HDF5 append per 16 jobs instead of per 4, and the jobs of a flux point
#: (consecutive in a gain search) mostly in one worker, which then computes their shared
#: stage-1 part once (caosweep.analytic.model); their numbers do not change.
ANALYTIC_BATCH_SIZE = 16
#: Within a phase /heatmaps is rewritten at most this often [s], and at the phase's end:
#: readers compute stale tables in memory (store.heatmaps), and for fast jobs (the analytic
#: tier's tenths of a second) rebuilding them after every record cost more than the jobs.
HEATMAPS_INTERVAL_S = 2.0


class SweepStopped(Exception):
    """The sweep stopped because its results cannot be written (full disk, file-size limit,
    read-only folder); what finished is kept and the same command resumes (one line)."""


JOB_COLUMNS = ("key", "index", "kind", "seed", *JOB_PARAMETERS)


def spec_fingerprint(spec: SweepSpec) -> str:
    """Hash of everything that decides the jobs and their numbers (not comments/layout)."""
    doc = {"system": spec.system, "axes": spec.axes, "duration_s": spec.duration_s,
           "burn_in_s": spec.burn_in_s, "seed": spec.seed, "outputs": list(spec.outputs),
           "gain_search1": list(spec.gain_search1), "gain_search2": list(spec.gain_search2),
           "fidelity": spec.fidelity, **spec.search_options()}
    if spec.search_duration_s is not None:       # only when set: other fingerprints stay
        doc["search_duration_s"] = spec.search_duration_s
    if spec.target_rel_stderr is not None:
        doc["target_rel_stderr"] = spec.target_rel_stderr
    return text_hash(json.dumps(doc, sort_keys=True, default=str))


def _set_worker_threads() -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                "NUMBA_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _record(key: str, out) -> dict:
    """The stored record of one finished job (an engine.job.JobOutputs): the loop's result
    with the optional outputs it carries."""
    rec = hdf5.record_from_result(key, out.result)
    if out.speckle is not None:
        for name in ("speckle_corr", "decorrelation_time_s", "speckle_lag_s"):
            rec[name] = out.speckle[name]
    if out.optical_gains is not None:
        rec["optical_gains"] = np.asarray(out.optical_gains.gains, float)
        rec["optical_gain_mean"] = float(out.optical_gains.mean)
    return rec


def _failed(key: str, exc: Exception) -> dict:
    tb = traceback.format_exc(limit=3).strip().splitlines()
    return hdf5.failed_record(key, f"{type(exc).__name__}: {exc} | {' / '.join(tb[-3:])}")


def run_job(cfg_json: str, key: str, cache_dir: str | None,
            outputs: tuple[str, ...] = ()) -> dict:
    """Worker entry point: run one job from its configuration JSON with its optional
    ``outputs`` (engine.job.run_job: "speckle", stored as /results/speckle_corr
    (3, n_lags), decorrelation_time_s (3,) and /results/speckle_lag_s; "optical_gains",
    CAO jobs only, /results/optical_gains (n_modes,) and the scalar optical_gain_mean);
    never raises."""
    _set_worker_threads()
    try:
        from caosweep.config import config_from_dict
        from caosweep.engine import job

        cfg = config_from_dict(json.loads(cfg_json))
        return dict(_record(key, job.run_job(cfg, outputs, cache_dir)),
                    duration_used_s=cfg.run.duration_s)
    except Exception as exc:                          # recorded, the sweep goes on
        return _failed(key, exc)


def run_batch(cfg_jsons: tuple[str, ...], keys: tuple[str, ...], cache_dir: str | None,
              outputs: tuple[str, ...] = ()) -> list[dict]:
    """Worker entry point for jobs that share one turbulence (engine.loop.turbulence_group):
    run them in lock step (engine.job.run_jobs; each job's numbers are those it gives
    alone) and return their records; never raises.  If the batch fails as a whole, each job
    is run alone, so one bad job fails alone."""
    if len(cfg_jsons) == 1:
        return [run_job(cfg_jsons[0], keys[0], cache_dir, outputs)]
    _set_worker_threads()
    try:
        from caosweep.config import config_from_dict
        from caosweep.engine import job

        cfgs = [config_from_dict(json.loads(c)) for c in cfg_jsons]
        return [dict(_record(k, out), duration_used_s=c.run.duration_s)
                for k, out, c in zip(keys, job.run_jobs(cfgs, outputs, cache_dir), cfgs)]
    except Exception:
        return [run_job(c, k, cache_dir, outputs) for c, k in zip(cfg_jsons, keys)]


def duration_ladder(duration_s: float, burn_in_s: float) -> tuple[float, ...]:
    """The durations [s] a job run to ``sweep.target_rel_stderr`` tries, shortest first:
    ``duration_s / 4``, ``/ 2``, ``duration_s``, without those too short for two error
    segments after the burn-in (engine.stats.MIN_SEGMENT_S: their error would be NaN)."""
    from caosweep.engine.stats import MIN_SEGMENT_S

    steps = [duration_s / 4, duration_s / 2]
    return tuple(round(d, 9) for d in steps if d - burn_in_s >= 2 * MIN_SEGMENT_S) \
        + (duration_s,)


def meets_target(rec: dict, target_rel_stderr: float) -> bool:
    """True if the record's ``wfe_nm_stderr / wfe_nm`` is finite and at most the target."""
    w, se = float(rec.get("wfe_nm", math.nan)), float(rec.get("wfe_nm_stderr", math.nan))
    return math.isfinite(w) and math.isfinite(se) and w > 0 and se / w <= target_rel_stderr


def run_adaptive_batch(cfg_jsons: tuple[str, ...], keys: tuple[str, ...],
                       cache_dir: str | None, outputs: tuple[str, ...] = (),
                       target_rel_stderr: float = 0.02) -> list[dict]:
    """Worker entry point of grid jobs with ``sweep.target_rel_stderr``: each job runs at
    the durations of :func:`duration_ladder` (its configuration's duration the last), from
    the start each time (same seed and screens: a longer run begins with the shorter one's
    turbulence), until its WFE error meets the target; a diverged or failed run is final.
    The jobs still short of it rerun together (one turbulence per duration: lock step).
    The record is the last run's, with ``duration_used_s`` and ``wall_s`` the wall time of
    all the runs; never raises."""
    from caosweep.config import apply_overrides, config_from_dict

    cfgs = [config_from_dict(json.loads(c)) for c in cfg_jsons]
    ladder = duration_ladder(cfgs[0].run.duration_s, cfgs[0].run.burn_in_s)
    recs: list[dict | None] = [None] * len(cfgs)
    wall = [0.0] * len(cfgs)
    pending = list(range(len(cfgs)))
    for k, d in enumerate(ladder):
        try:
            sub = [apply_overrides(cfgs[i], {"run.duration_s": d}).to_json() for i in pending]
        except Exception as exc:                  # recorded, the sweep goes on
            return [_failed(key, exc) for key in keys]
        got = run_batch(tuple(sub), tuple(keys[i] for i in pending), cache_dir, outputs)
        nxt = []
        for i, rec in zip(pending, got):
            w = float(rec.get("wall_s", math.nan))
            wall[i] += w if math.isfinite(w) else 0.0
            rec["duration_used_s"] = d if rec["status"] != "failed" else math.nan
            rec["wall_s"] = wall[i]
            recs[i] = rec
            if k + 1 < len(ladder) and rec["status"] == "ok" \
                    and not meets_target(rec, target_rel_stderr):
                nxt.append(i)
        pending = nxt
        if not pending:
            break
    return recs


def run_budget_job(cfg_json: str, key: str, cache_dir: str | None) -> dict:
    """Worker entry point of a budget job: the error budget (engine.job.run_job with
    ``budget``) of the section ``run.stages`` of its configuration selects (1: stage 1
    alone, 2: CAO), as a store record (store.hdf5.record_from_budget); never raises."""
    _set_worker_threads()
    try:
        from caosweep.config import config_from_dict
        from caosweep.engine import job
        from caosweep.engine.budget import SECTIONS

        cfg = config_from_dict(json.loads(cfg_json))
        out = job.run_job(cfg, cache_dir=cache_dir, budget=True)
        return hdf5.record_from_budget(key, out.budget.summary(), SECTIONS[cfg.run.stages],
                                       out.budget_wall_s)
    except Exception as exc:                          # recorded, the sweep goes on
        return _failed(key, exc)


def run_budget_batch(cfg_jsons: tuple[str, ...], keys: tuple[str, ...],
                     cache_dir: str | None, outputs: tuple[str, ...] = ()) -> list[dict]:
    """Worker entry point of budget jobs (run one by one: each budget is a batch of its
    own loops); ``outputs`` is unused."""
    return [run_budget_job(c, k, cache_dir) for c, k in zip(cfg_jsons, keys)]


def record_nbytes(rec: dict) -> int:
    """Bytes of a record's numbers: about what appending it adds to the .h5 at most."""
    return sum(np.asarray(v).nbytes for v in rec.values()
               if v is not None and not isinstance(v, str))


def make_batches(jobs: list[Job], batch_size: int, n_workers: int) -> list[list[Job]]:
    """Group jobs that share a turbulence into batches of at most ``batch_size`` (smaller
    when there are too few jobs to keep ``n_workers`` busy), in the jobs' order."""
    from caosweep.engine.loop import turbulence_group

    size = max(1, min(int(batch_size), math.ceil(len(jobs) / max(1, n_workers))))
    groups: dict[str, list[Job]] = {}
    for j in jobs:
        groups.setdefault(turbulence_group(j.config), []).append(j)
    out = []
    for g in groups.values():
        out.extend(g[i:i + size] for i in range(0, len(g), size))
    return out


@dataclass
class SweepProgress:
    total: int
    done: int = 0
    failed: int = 0             # jobs that raised (status "failed")
    diverged: int = 0           # loops that diverged (status "diverged")
    skipped: int = 0
    t0: float = field(default_factory=time.perf_counter)

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t0


def grid_axes(spec: SweepSpec) -> dict[str, list]:
    return {k: list(v) for k, v in spec.axes.items()}


def jobs_table(jobs: list[Job]) -> dict[str, list]:
    cols = {c: [] for c in JOB_COLUMNS}
    for j in jobs:
        row = dict(j.params, key=j.key, index=j.index, kind=j.kind, seed=j.seed)
        for c in JOB_COLUMNS:
            cols[c].append(row[c])
    for ax in AXES:
        cols[f"i_{ax}"] = [j.axis_index.get(ax, -1) for j in jobs]
    if any(j.params.get("rate2") is not None for j in jobs):     # rate_search2 only
        cols["rate2"] = [float(j.config.stage2.rate_hz) for j in jobs]
    return cols


class SweepRunner:
    """Runs one spec into one results file (see module docstring)."""

    def __init__(self, spec: SweepSpec, out: Path, n_jobs: int = 2, backend: str = "loky",
                 select: str | None = None, cache_dir: str | None = None,
                 on_event: Callable[[str, dict], None] | None = None,
                 force_new: bool = False, scheduler: str | None = None,
                 batch_size: int = 4):
        self.spec = spec
        self.out = Path(out)
        self.parts = parts_dir(self.out)
        self.n_jobs = max(1, int(n_jobs))
        self.backend = backend
        self.scheduler = scheduler              # dask only: a running scheduler's address
        self.batch_size = max(1, int(batch_size))   # jobs sharing a turbulence per task
        self.select = select
        self.cache_dir = cache_dir
        self.on_event = on_event or (lambda kind, info: None)
        self.force_new = force_new
        self.fingerprint = spec_fingerprint(spec)
        self._calibrated: set[str] = set()      # calibrations announced/built this run
        self._max_growth = 0                    # largest growth of the .h5 by one write

    # ---- file management -----------------------------------------------------------
    def _attrs(self) -> dict:
        a = provenance(self.spec.text, self.spec.seed, self.spec.name)
        a["spec_fingerprint"] = self.fingerprint
        a["spec_path"] = self.spec.path
        a["axes"] = json.dumps(list(self.spec.axes))
        a["fidelity"] = self.spec.fidelity
        a["base_config_json"] = self.spec.base.to_json()
        return a

    def check_compatible(self) -> None:
        """Refuse to mix results of a different spec in an existing file."""
        if not self.out.exists() or self.force_new:
            return
        try:
            fp = hdf5.read_attrs(self.out).get("spec_fingerprint")
        except Exception:
            return                                    # unreadable: rebuilt from parts
        if fp != self.fingerprint:
            raise SpecError(f"{self.out}: holds results of a different spec (axes, system, "
                            f"duration, seed or fidelity changed); use --out to write elsewhere or "
                            f"--force-new to start over (the old file is kept as a backup)")

    def _backup_old(self) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%S")
        if self.out.exists():
            self.out.rename(self.out.with_name(f"{self.out.name}.bak-{stamp}"))
        if self.parts.exists():
            self.parts.rename(self.parts.with_name(f"{self.parts.name}.bak-{stamp}"))

    def _create(self, jobs: list[Job], path: Path | None = None) -> None:
        hdf5.create_file(path or self.out, self._attrs(), grid_axes(self.spec), jobs_table(jobs))

    # Every write to the .h5 happens inside `_writing()`: a marker file exists for exactly as
    # long as the file may be half-written.  HDF5 is not crash-safe, so a marker found at start
    # (a kill during a write) means the .h5 is rebuilt from the part files.
    @property
    def _marker(self) -> Path:
        return hdf5.writing_marker(self.out)

    def _stopped(self, why: str) -> SweepStopped:
        return SweepStopped(f"{self.out}: cannot write: {why}; the sweep stopped and keeps the "
                            f"jobs finished so far: make room and run the same command again "
                            f"to resume")

    @contextlib.contextmanager
    def _writing(self, need_bytes: int = 0):
        """A write to the .h5 that may grow it by about ``need_bytes`` (see module
        docstring: refused beforehand if there is no room for it)."""
        need = max(int(need_bytes), 2 * self._max_growth) + WRITE_MARGIN_BYTES
        room, limit = headroom_bytes(self.out)
        if room < need:
            raise self._stopped(f"{limit} leaves {fmt_bytes(room)}, the next write needs "
                                f"about {fmt_bytes(need)}")
        size0 = self.out.stat().st_size if self.out.exists() else 0
        try:
            self._marker.parent.mkdir(parents=True, exist_ok=True)
            with open(self._marker, "w") as fh:
                fh.flush()
                os.fsync(fh.fileno())
            yield
        except OSError as exc:
            why = exc.strerror or str(exc).splitlines()[0]
            if self._marker.exists():
                why += "; the results file is rebuilt from its parts on resume"
            raise self._stopped(why) from None
        if self.out.exists():
            self._max_growth = max(self._max_growth, self.out.stat().st_size - size0)
        self._marker.unlink()

    def _write_part(self, rec: dict) -> None:
        try:
            write_part(self.parts, rec)
        except OSError as exc:          # atomic: nothing half-written is left behind
            raise self._stopped(f"part file: {exc.strerror or exc}") from None

    def _rewrite_jobs(self, jobs: list[Job]) -> None:
        with self._writing():
            hdf5.rewrite_jobs(self.out, jobs_table(jobs))

    def prepare(self, known_jobs: list[Job]) -> set[str]:
        """Create, repair or reuse the results file; return the keys already finished."""
        if self.force_new:
            self._backup_old()
        parts = list_parts(self.parts)
        interrupted = self._marker.exists()
        if self.out.exists() and (interrupted or not hdf5.results_file_ok(self.out)):
            self.on_event("rebuild", {"path": str(self.out), "parts": len(parts)})
            broken = self.out.with_name(self.out.name + f".corrupt-{time.strftime('%H%M%S')}")
            self.out.rename(broken)
        if interrupted:
            self._marker.unlink()
        if not self.out.exists():
            with self._writing():
                self._create(known_jobs)
        else:
            self._rewrite_jobs(known_jobs)
        have = hdf5.finished_keys(self.out)
        missing = [read_part(p) for k, p in parts.items() if k not in have]
        if missing:
            with self._writing(sum(record_nbytes(r) for r in missing)):
                hdf5.append_records(self.out, missing)
            have |= {r["key"] for r in missing}
        return have

    # ---- execution -------------------------------------------------------------------
    def _precalibrate(self, jobs: list[Job]) -> None:
        """Build each distinct calibration once in the parent, before any worker starts
        (workers then load it from the cache): both stages, and the coarse stage 2 of
        fast-path CAO jobs.  Announced once per calibration and run, whatever the phases."""
        root = cache_root(self.cache_dir)
        for j in jobs:
            if j.config.run.fidelity == "analytic":     # its own per-geometry set-up
                from caosweep.analytic.setup import geometry

                with contextlib.suppress(Exception):    # else the jobs fail one by one
                    geometry(j.config, cache_dir=self.cache_dir)
                continue
            from caosweep.engine.calibration import (  # not imported for analytic sweeps
                cache_files,
                calibrate,
                calibrate_coarse_stage2,
                calibration_key,
            )

            for k, name in cache_files(j.config).items():
                if k in self._calibrated:
                    continue
                self._calibrated.add(k)
                self.on_event("calibrate", {"key": k, "cached": (root / name).exists()})
                try:
                    if k == calibration_key(j.config):
                        calibrate(j.config, cache_dir=self.cache_dir)
                    else:
                        calibrate_coarse_stage2(j.config, cache_dir=self.cache_dir)
                except Exception:   # the jobs will fail one by one with the message
                    pass

    def _execute(self, jobs: list[Job], finished: set[str], prog: SweepProgress,
                 worker: Callable = run_batch, batch_size: int | None = None,
                 adaptive: bool = False) -> None:
        """Run the unfinished ``jobs``; ``adaptive`` (the grid jobs): with
        ``sweep.target_rel_stderr`` each runs to that error (:func:`run_adaptive_batch`)."""
        with self._writing(self._max_growth):
            write_heatmaps(self.out)          # resume / end of a phase: /heatmaps current
        # jobs sharing a key are one simulation (e.g. stage 1 alone across a gain2 axis)
        todo = list({j.key: j for j in reversed(jobs) if j.key not in finished}.values())[::-1]
        prog.skipped += len(jobs) - len(todo)
        prog.done += len(jobs) - len(todo)
        if not todo:
            return
        self._precalibrate(todo)
        size = batch_size or self.batch_size
        if all(j.config.run.fidelity == "analytic" for j in todo):
            size = max(size, ANALYTIC_BATCH_SIZE)
        batches = make_batches(todo, size, self.n_jobs)
        args = [(tuple(j.config.to_json() for j in b), tuple(j.key for j in b),
                 self.cache_dir, tuple(self.spec.outputs)) for b in batches]
        if adaptive and self.spec.target_rel_stderr is not None and worker is run_batch:
            worker = run_adaptive_batch
            args = [(*a, self.spec.target_rel_stderr) for a in args]
        last = time.perf_counter()
        for recs in self._pool.imap_unordered(worker, args):   # a task's records, as it ends
            for rec in recs:
                self._write_part(rec)
            with self._writing(sum(record_nbytes(r) for r in recs)):
                hdf5.append_records(self.out, recs)
                if time.perf_counter() - last >= HEATMAPS_INTERVAL_S:
                    write_heatmaps(self.out)
                    last = time.perf_counter()
            for rec in recs:
                finished.add(rec["key"])
                prog.done += 1
                prog.failed += rec["status"] == "failed"
                prog.diverged += rec["status"] == "diverged"
                self.on_event("job", {"record": rec, "progress": prog})
        with self._writing(self._max_growth):
            write_heatmaps(self.out)          # the phase's end: /heatmaps current

    def planned_jobs(self) -> list[Job]:
        """Jobs known without running anything (for --dry-run and the first /jobs table)."""
        # the stage-1 grid search is known in advance (the first round of sweep.gainsearch
        # asks exactly these jobs); a bounded search asks its jobs as it goes
        jobs = search1_jobs(self.spec, n_grid_jobs(self.spec)) \
            if self.spec.gain_optimizer == "grid" else []
        if not self.spec.uses_factors:
            jobs = grid_jobs(self.spec) + jobs
        return self._filter(jobs)

    def _filter(self, jobs: list[Job]) -> list[Job]:
        if not self.select:
            return jobs
        import pandas as pd

        df = pd.DataFrame([dict(j.params, kind=j.kind, index=j.index) for j in jobs])
        try:
            keep = set(df.query(self.select)["index"])
        except Exception as exc:
            raise SpecError(f"--select {self.select!r}: invalid expression over columns "
                            f"{', '.join(df.columns)}: {exc}") from None
        return [j for j in jobs if j.index in keep or j.kind != "grid"]

    def run(self) -> SweepProgress:
        """Run the sweep holding the results file's lock (store.lock).

        Raises
        ------
        caosweep.store.lock.LockHeld
            If another run holds the results file (nothing is changed).
        SweepStopped
            If the results cannot be written (finished jobs are kept; rerun to resume).
        """
        lock = ResultsLock(self.out)
        try:
            note = lock.acquire()
        except OSError as exc:
            raise self._stopped(f"lock file {lock.path}: {exc.strerror or exc}") from None
        try:
            if note:
                self.on_event("note", {"message": note})
            # one pool (one dask cluster or connection) for all phases (sweep/backends.py)
            with job_pool(self.backend, self.n_jobs, self.scheduler,
                          self.cache_dir) as self._pool:
                return self._run_phases()
        finally:
            lock.release()

    def _run_phases(self) -> SweepProgress:
        # one BLAS / numba thread per worker: set before the workers start (they inherit it)
        _set_worker_threads()
        spec = self.spec
        self.check_compatible()
        n_grid = n_grid_jobs(spec)
        known = self.planned_jobs()
        finished = self.prepare(known)
        prog = SweepProgress(total=len(known) + n_budget_jobs(spec))
        if not spec.uses_factors:
            self._execute(known, finished, prog, adaptive=True)
            self._run_budget([j for j in known if j.kind == "grid"], known, finished, prog)
            return prog
        # gain searches (sweep.gainsearch), then the grid at factor x optimum
        prog.total = estimate_jobs(spec) + n_grid + n_budget_jobs(spec)
        found = run_gain_searches(self, spec, n_grid, finished, prog)
        with self._writing():
            hdf5.write_optima(self.out, found.optima, found.evaluations)
        grid = self._filter(grid_jobs(spec, found.opt1, found.opt2, found.rate2))
        self._rewrite_jobs(grid + found.jobs)
        self._execute(grid, finished, prog, adaptive=True)
        self._run_budget(grid, grid + found.jobs, finished, prog)
        return prog

    def _run_budget(self, grid: list[Job], others: list[Job], finished: set[str],
                    prog: SweepProgress) -> None:
        """The budget phase (module docstring); ``others``: every other job of the sweep
        (the /jobs table is rewritten with them and the budget jobs)."""
        if "budget" not in self.spec.outputs:
            return
        t = hdf5.read_table(self.out)
        ok = t[(t["status"] == "ok") & (t["kind"] == "grid")]
        wfe = dict(zip(ok["key"], ok["wfe_nm"].astype(float)))
        start = max((j.index for j in others), default=-1) + 1
        jobs = budget_jobs(self.spec, grid, wfe, start)
        if not jobs:
            return
        self._rewrite_jobs(others + jobs)
        self._execute(jobs, finished, prog, worker=run_budget_batch, batch_size=1)

    def _write_optima(self, opt1: dict, opt2: dict) -> None:
        pts = sorted(set(opt1) | set(opt2), key=str)
        with self._writing():
            hdf5.write_optima(self.out, {
                **{name: [p[i] for p in pts] for i, name in enumerate(FLUX_POINT)},
                "gain1_opt": [opt1.get(p, np.nan) for p in pts],
                "gain2_opt": [opt2.get(p, np.nan) for p in pts]})
