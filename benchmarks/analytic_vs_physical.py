"""The analytic tier against the physical path (``make validate-analytic``; issue 18).

For each case of a grid (r0, I magnitude, beam, stage 1 alone or CAO, gains), runs
``caosweep.analytic.simulate`` and the physical ``caosweep.engine.loop.simulate`` on the
same configuration and prints analytic / physical for the WFE (after stage 1 and final)
and for ``contrast_mean`` at 2, 3, 5, 8, 12 and 15 lambda/D, against the targets (WFE
within 10 %, contrast_mean within a factor 1.5).  Physical results are kept in a JSON
file (``--store``) so that a re-run only computes the missing cases.

Run: ``python benchmarks/analytic_vs_physical.py [--grid full|reduced] [--duration S]``.
The issue's full grid (2 r0 x 3 magnitudes x grey/dichroic x stage 1 / CAO, >= 2 s runs)
takes hours on two cores; ``reduced`` (the default) is 6 grey cases at 0.4 s.  Gains: the
individual optima of the analytic tier over the default sweep's search lists (both paths
then run at the same gains).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

SEPARATIONS = (2.0, 3.0, 5.0, 8.0, 12.0, 15.0)
WFE_TARGET = 0.10
CONTRAST_TARGET = 1.5

#: (r0 [m], I mag, beam, stages); the gains are the analytic optima (:func:`optimal_gains`)
REDUCED = [(0.157, 7.0, "grey", 1), (0.157, 7.0, "grey", 2), (0.10, 7.0, "grey", 1),
           (0.10, 7.0, "grey", 2), (0.157, 3.0, "grey", 2), (0.157, 10.0, "grey", 2)]
#: The gains searched (those of the default sweep, caosweep/data/default.toml).
GAIN_SEARCH1 = (0.1, 0.3, 0.5)
GAIN_SEARCH2 = (0.05, 0.2, 0.5)


def full_grid():
    return list(itertools.product((0.10, 0.157), (3.0, 7.0, 10.0), ("grey", "dichroic"),
                                  (1, 2)))


def optimal_gains(case, duration_s, burn_in_s, seed) -> tuple[float, float]:
    """The paper's individual optima, found with the analytic tier: stage 1's gain
    minimises the WFE of stage 1 alone over GAIN_SEARCH1, stage 2's that of the CAO over
    GAIN_SEARCH2 with that stage-1 gain."""
    from caosweep.analytic import simulate as analytic

    def wfe(g1, g2, stages):
        r = analytic(case_config((*case[:3], stages, g1, g2), duration_s, burn_in_s, seed))
        return r.wfe_nm if r.status == "ok" else math.inf
    g1 = min(GAIN_SEARCH1, key=lambda g: wfe(g, 0.5, 1))
    g2 = min(GAIN_SEARCH2, key=lambda g: wfe(g1, g, 2))
    return g1, g2


def case_config(case, duration_s: float, burn_in_s: float, seed: int):
    from caosweep.config import SystemConfig, apply_overrides

    r0, mag, beam, stages, g1, g2 = case
    o = {"atmosphere.r0_m": r0, "star.mag_I": mag, "beam.mode": beam, "run.stages": stages,
         "stage1.gain": g1, "stage2.gain": g2, "run.duration_s": duration_s,
         "run.burn_in_s": burn_in_s, "run.seed": seed}
    if beam == "grey":
        o["beam.split"] = 0.8
    return apply_overrides(SystemConfig(), o)


def case_name(case) -> str:
    r0, mag, beam, stages, g1, g2 = case
    return f"r0={r0:g} I={mag:g} {beam} {'CAO' if stages == 2 else 'stage1'} g={g1:g}/{g2:g}"


def _at(summary: dict, sep: float) -> float:
    s, c = summary["separation_lambda_d"], summary["contrast_mean"]
    if not s:
        return math.nan
    import numpy as np
    return float(np.interp(sep, s, c))


def _ratio(a, b) -> float:
    return a / b if b and b == b and a == a else math.nan


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", choices=("reduced", "full"), default="reduced")
    ap.add_argument("--duration", type=float, default=0.4)
    ap.add_argument("--burn-in", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cases", type=int, nargs="*", help="indices into the grid")
    ap.add_argument("--store", default="results/analytic_vs_physical.json")
    args = ap.parse_args(argv)
    from caosweep.analytic import simulate as analytic
    from caosweep.engine.loop import simulate as physical

    grid = REDUCED if args.grid == "reduced" else full_grid()
    if args.cases:
        grid = [grid[i] for i in args.cases]
    store = Path(args.store)
    done = json.loads(store.read_text()) if store.exists() else {}
    print(f"# analytic / physical, physical runs of {args.duration:g} s "
          f"(burn-in {args.burn_in:g} s, seed {args.seed}); targets: WFE within "
          f"{100 * WFE_TARGET:.0f} %, contrast_mean within x{CONTRAST_TARGET:g}")
    head = "case | WFE1 a/p | WFE a/p | " + " | ".join(f"C{s:g}" for s in SEPARATIONS)
    print(head)
    n_out = 0
    for base in grid:
        case = (*base, *optimal_gains(base, args.duration, args.burn_in, args.seed))
        cfg = case_config(case, args.duration, args.burn_in, args.seed)
        key = json.dumps([case, args.duration, args.burn_in, args.seed])
        t0 = time.perf_counter()
        a = analytic(cfg).summary()
        ta = time.perf_counter() - t0
        if key not in done:
            t0 = time.perf_counter()
            done[key] = physical(cfg).summary()
            done[key]["bench_wall_s"] = time.perf_counter() - t0
            store.parent.mkdir(parents=True, exist_ok=True)
            store.write_text(json.dumps(done))
        p = done[key]
        if a["status"] != "ok" or p["status"] != "ok":
            n_out += 1
            print(f"{case_name(case)} | analytic {a['status']} ({a['message']}), physical "
                  f"{p['status']}: WFE1 {p['wfe_stage1_nm']}, WFE {p['wfe_nm']} nm *")
            continue
        r1 = _ratio(a["wfe_stage1_nm"], p["wfe_stage1_nm"])
        rw = _ratio(a["wfe_nm"], p["wfe_nm"])
        rc = [_ratio(_at(a, s), _at(p, s)) for s in SEPARATIONS]
        bad = abs(rw - 1) > WFE_TARGET or any(not (1 / CONTRAST_TARGET <= r <= CONTRAST_TARGET)
                                              for r in rc)
        n_out += bad
        print(f"{case_name(case)} | {a['wfe_stage1_nm']:.0f}/{p['wfe_stage1_nm']:.0f} "
              f"({r1:.2f}) | {a['wfe_nm']:.0f}/{p['wfe_nm']:.0f} ({rw:.2f}) | "
              + " | ".join(f"{r:.2f}" for r in rc) + (" *" if bad else "")
              + f"   [analytic {ta:.2f} s, physical {p.get('bench_wall_s', math.nan):.0f} s]")
        print("    contrast_mean a: " + " ".join(f"{_at(a, s):.2e}" for s in SEPARATIONS)
              + "   p: " + " ".join(f"{_at(p, s):.2e}" for s in SEPARATIONS), flush=True)
    print(f"# {n_out} of {len(grid)} cases outside the targets (*)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
