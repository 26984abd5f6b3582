"""Sweep throughput (``make bench``): jobs per hour on this machine for the physical and the
fast path on the paper's split-ratio sweep (sweeps/paper-split-ratio.toml, 10 s jobs), and
the scaling with the number of workers.  Printed, never asserted.

Method: the sweep's job mix is read from its spec (stage-1-alone search jobs, CAO search and
grid jobs; a fast sweep runs its searches for ``[sweep] search_duration_s``, 2 s).  For each
path and job kind, ``W`` worker processes (W = 1, 2) each run one batch of ``B`` jobs that share a
turbulence (as the executor batches them; they differ in magnitude) for a short simulated time,
concurrently; the loop cost is linear in the simulated time, so the per-job wall time of a 10 s
job is the measured cost per simulated second times 10 s plus the per-job set-up (calibration
from the cache, screens from the screen cache). Jobs per hour with W workers = 3600 W / (mean
wall time of a job of the mix).

Run: ``python benchmarks/throughput.py [--quick]``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

SPEC = "sweeps/paper-split-ratio.toml"
JOB_S = 10.0                               # the paper's run length


def job_mix(spec_path: str = SPEC) -> dict:
    """{(phase, stages): number of jobs} the spec runs (its gain searches included)."""
    from caosweep.sweep.expand import flux_point, n_grid_jobs, search1_jobs
    from caosweep.sweep.spec import load_spec

    spec = load_spec(spec_path)
    s1 = search1_jobs(spec, n_grid_jobs(spec))
    points = len({flux_point(j.params) for j in s1})
    n_s2 = len(spec.gain_search2) * points if "gain2_factor" in spec.axes else 0
    stages = spec.base.run.stages if "stages" not in spec.axes else 2
    return {("search", 1): len(s1), ("search", 2): n_s2, ("grid", stages): n_grid_jobs(spec)}


def batch_cost(fidelity: str, stages: int, batch: int, duration_s: float, cache: str) -> dict:
    """Per-job loop wall time per simulated second of a batch of ``batch`` jobs (one
    process), and the per-job set-up time."""
    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.loop import simulate_batch

    mags = [5.0, 7.0, 8.0, 9.0, 10.0, 6.0, 3.0, 7.5][:batch]
    cfgs = [apply_overrides(SystemConfig(), {"run.stages": stages, "run.fidelity": fidelity,
                                             "run.duration_s": duration_s,
                                             "run.burn_in_s": 0.0, "star.mag_I": m,
                                             "beam.split": 0.5})
            for m in mags]
    warm = [apply_overrides(c, {"run.duration_s": 0.004}) for c in cfgs[:1]]
    simulate_batch(warm, cache_dir=cache)                       # jit, caches
    t0 = time.perf_counter()
    res = simulate_batch(cfgs, cache_dir=cache)
    wall = time.perf_counter() - t0
    loop = sum(r.loop_wall_s for r in res)
    return {"loop_s_per_sim_s": loop / batch / duration_s,
            "setup_s": max(wall - loop, 0.0) / batch, "wall_s": wall}


def _run_workers(n_workers: int, args: tuple) -> list[dict]:
    code = ("import json,sys; sys.path.insert(0, 'benchmarks'); import throughput as t; "
            f"print(json.dumps(t.batch_cost(*{args!r})))")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
             for _ in range(n_workers)]
    out = []
    for p in procs:
        stdout, _ = p.communicate()
        if p.returncode:
            raise RuntimeError(f"benchmark worker failed ({p.returncode})")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def main() -> None:
    from caosweep.sweep.spec import DEFAULT_SEARCH_DURATION_S

    quick = "--quick" in sys.argv
    dur = 0.05 if quick else 0.2
    batch = 2 if quick else 4
    mix = job_mix()
    n_total = sum(mix.values())
    search_s = {"physical": JOB_S, "fast": min(JOB_S, DEFAULT_SEARCH_DURATION_S["fast"])}
    print(f"sweep throughput on {SPEC}: " + ", ".join(
        f"{n} {phase} jobs {'stage 1 alone' if st == 1 else 'CAO'}"
        for (phase, st), n in mix.items()) + f"; {JOB_S:g} s jobs (fast: searches "
        f"{search_s['fast']:g} s); batches of {batch} jobs sharing a turbulence, measured "
        f"over {dur:g} s and scaled")
    with tempfile.TemporaryDirectory() as cache:
        # calibrate once (physical and fast) so workers only load the caches
        _run_workers(1, ("fast", 2, 1, 0.004, cache))
        table = {}
        for fidelity in ("physical", "fast"):
            for workers in (1, 2):
                cost, setup = {}, {}
                for stages in (1, 2):
                    res = _run_workers(workers, (fidelity, stages, batch, dur, cache))
                    cost[stages] = sum(r["loop_s_per_sim_s"] for r in res) / workers
                    setup[stages] = sum(r["setup_s"] for r in res) / workers
                total = sum(n * (cost[st] * (search_s[fidelity] if phase == "search" else JOB_S)
                                 + setup[st])
                            for (phase, st), n in mix.items())
                jph = 3600.0 * workers * n_total / total
                table[(fidelity, workers)] = jph
                print(f"  {fidelity:8s} {workers} worker{'s' if workers > 1 else ' '}: "
                      f"{cost[1]:5.1f} s (stage 1 alone) / {cost[2]:5.1f} s (CAO) per "
                      f"simulated s -> {jph:6.1f} jobs/hour, the sweep in "
                      f"{n_total / jph:5.1f} h")
        for fidelity in ("physical", "fast"):
            print(f"  scaling {fidelity}: 2 workers / 1 worker = "
                  f"x{table[(fidelity, 2)] / table[(fidelity, 1)]:.2f}")
        print(f"  fast / physical on 2 workers: x{table[('fast', 2)] / table[('physical', 2)]:.2f}")


if __name__ == "__main__":
    main()
