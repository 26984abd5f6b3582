"""Does a shorter gain search pick the same gain?  (The fast path's ``[sweep] search_duration_s``,
docs/FASTPATH.md.)  Printed, never asserted; minutes to tens of minutes.

For flux points of the paper's split-ratio sweep (grey 50/50, r0 = 0.157 m), the stage-1 gain
search of sweeps/paper-split-ratio.toml (stage 1 alone over its ``gain_search1``) is run at
the search duration and at the full 10 s, with the sweep's seed; one batch per flux point
(the jobs share the turbulence, as in a sweep).  Prints the WFE against gain for both, the
gain each picks, and the full-duration WFE at the short search's pick against the best one.
``--cao`` adds the stage-2 search (CAO over ``gain_search2`` at the stage-1 optimum, fast
fidelity) for the middle magnitude.

Run: ``python benchmarks/search_duration.py [--quick] [--cao]``.
"""

from __future__ import annotations

import os
import sys
from concurrent.futures import ProcessPoolExecutor

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

SPEC = "sweeps/paper-split-ratio.toml"


def wfe_curve(mag: float, gains: list[float], stages: int, gain1: float, duration_s: float,
              burn_in_s: float, seed: int, fidelity: str) -> list[float]:
    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.loop import simulate_batch

    cfgs = [apply_overrides(SystemConfig(), {
        "star.mag_I": mag, "atmosphere.r0_m": 0.157, "beam.mode": "grey", "beam.split": 0.5,
        "run.stages": stages, "stage1.gain": g if stages == 1 else gain1,
        "stage2.gain": g if stages == 2 else 0.5, "run.duration_s": duration_s,
        "run.burn_in_s": burn_in_s, "run.seed": seed, "run.fidelity": fidelity})
        for g in gains]
    return [r.wfe_nm if r.status == "ok" else float("inf")
            for r in simulate_batch(cfgs)]


def main() -> None:
    from caosweep.sweep.expand import job_seed
    from caosweep.sweep.spec import DEFAULT_SEARCH_DURATION_S, load_spec

    quick = "--quick" in sys.argv
    spec = load_spec(SPEC)
    seed = job_seed(spec.seed)
    short = DEFAULT_SEARCH_DURATION_S["fast"]
    full = spec.duration_s
    burn = spec.burn_in_s
    if quick:
        short, full, burn = 0.2, 0.6, 0.1
    mags = [5.0, 8.0, 10.0]
    g1 = list(spec.gain_search1)
    print(f"stage-1 gain search, grey 50/50, r0 = 0.157 m: {short:g} s against {full:g} s")
    runs = [(m, g1, 1, 0.0, d, min(burn, d / 2), seed, "physical")
            for m in mags for d in (short, full)]
    with ProcessPoolExecutor(2) as pool:
        curves = list(pool.map(wfe_curve, *zip(*runs)))
    opt1 = {}
    for i, m in enumerate(mags):
        c_short, c_full = curves[2 * i], curves[2 * i + 1]
        _report(f"I = {m:g}", "g1", g1, c_short, c_full)
        opt1[m] = g1[c_full.index(min(c_full))]
    if "--cao" in sys.argv:
        m = mags[1]
        g2 = list(spec.gain_search2)
        print(f"stage-2 gain search (fast fidelity), I = {m:g}, g1 = {opt1[m]:g}")
        runs = [(m, g2, 2, opt1[m], d, min(burn, d / 2), seed, "fast") for d in (short, full)]
        with ProcessPoolExecutor(2) as pool:
            c_short, c_full = list(pool.map(wfe_curve, *zip(*runs)))
        _report(f"I = {m:g}", "g2", g2, c_short, c_full)


def _report(label, name, gains, c_short, c_full) -> None:
    pick_short = c_short.index(min(c_short))
    pick_full = c_full.index(min(c_full))
    print(f"  {label}: " + "  ".join(f"{name}={g:g}: {s:6.1f}/{f:6.1f}"
                                     for g, s, f in zip(gains, c_short, c_full)) + " nm")
    loss = c_full[pick_short] / c_full[pick_full] - 1
    print(f"    short search picks {name} = {gains[pick_short]:g}, full search "
          f"{gains[pick_full]:g}: full-duration WFE {loss * 100:+.1f} % at the short pick")


if __name__ == "__main__":
    main()
