"""The analytic tier against the physical path (``make validate-analytic``; issue 18).

For each case of a grid (r0, I magnitude, beam, stage 1 alone or CAO, gains), runs
``caosweep.analytic.simulate`` and the physical ``caosweep.engine.loop.simulate`` on the
same configuration and prints analytic / physical for the WFE (after stage 1 and final),
for ``contrast_mean`` and for the annulus standard deviation ``contrast`` at 2, 3, 5, 8,
12 and 15 lambda/D, against the targets (WFE within 10 %, contrast_mean within a factor
1.5).  It also prints, at the same separations, the ratio of the *first-order* images
``|DFT(A 2 pi r / lambda)|^2`` (analytic: the pupil-convolved residual PSD; physical: the
mean over the science frames of the final residual's first-order image, recorded by an
observer), which separates the residual's PSD from the image formation.

Physical results are kept in a JSON file (``--store``, default
``results/analytic_vs_physical.json``; local, not in git) with the gains of each case, so a
re-run after a model change only recomputes the analytic side.  Gains "at their optima":
the individual optima of the analytic tier (the model of the first run) over the default
sweep's search lists (stage 1 over GAIN_SEARCH1 alone, stage 2 over GAIN_SEARCH2 with that
stage-1 gain); they are stored and reused (``--regain`` recomputes them, which changes the
physical runs' keys).

Run: ``python benchmarks/analytic_vs_physical.py [--grid full|reduced] [--duration S]``.
``full`` is the issue's grid (2 r0 x I 3/7/10 x grey 80/20 / dichroic x stage 1 / CAO,
24 physical runs; ``--duration 2``: about 2-4 CPU-hours on this machine); ``reduced`` is 6
grey cases.  ``--analytic-only`` prints the stored cases without running physics.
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
STORE_VERSION = 2

#: (r0 [m], I mag, beam, stages); the gains are the analytic optima (:func:`optimal_gains`)
REDUCED = [(0.157, 7.0, "grey", 1), (0.157, 7.0, "grey", 2), (0.10, 7.0, "grey", 1),
           (0.10, 7.0, "grey", 2), (0.157, 3.0, "grey", 2), (0.157, 10.0, "grey", 2)]
#: The gains searched (those of the default sweep, caosweep/data/default.toml).
GAIN_SEARCH1 = (0.1, 0.3, 0.5)
GAIN_SEARCH2 = (0.05, 0.2, 0.5)


#: The order in which the full grid is run (the most informative first: a loaded machine
#: may not finish it).
PRIORITY = [(0.157, 7.0, "grey", 1), (0.157, 7.0, "grey", 2), (0.10, 7.0, "grey", 1),
            (0.10, 7.0, "grey", 2), (0.157, 7.0, "dichroic", 1), (0.157, 7.0, "dichroic", 2),
            (0.157, 3.0, "grey", 2), (0.157, 10.0, "grey", 2), (0.157, 3.0, "grey", 1),
            (0.157, 10.0, "grey", 1), (0.10, 7.0, "dichroic", 1), (0.10, 7.0, "dichroic", 2)]


def full_grid():
    """The issue's grid (24 cases), in the order of PRIORITY, then the rest."""
    grid = [(r0, mag, beam, st) for beam, mag, r0, st in itertools.product(
        ("grey", "dichroic"), (7.0, 3.0, 10.0), (0.157, 0.10), (1, 2))]
    return PRIORITY + [c for c in grid if c not in PRIORITY]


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


class FirstOrderObserver:
    """Sum of the first-order images ``|DFT(A 2 pi r / lambda)|^2 / (sum A)^2`` of the
    final residual r (piston removed) at the science frames, on the science camera's crop
    (``science_residual`` hook of :func:`caosweep.engine.loop.simulate`)."""

    def __init__(self, cfg, geo):
        import numpy as np

        from caosweep.engine.calibration import calibrate
        self.np = np
        self.pupil = calibrate(cfg).pupil
        self.nf, self.h = geo.n_fft, geo.half_width_px
        self.k = 2 * np.pi / cfg.science.wavelength_m
        self.idx = np.arange(-self.h, self.h + 1) % self.nf
        self.sum = 0.0
        self.n = 0

    def science_residual(self, step, residual_m, turbulence_m):
        np = self.np
        n = self.pupil.n
        v = residual_m - residual_m.mean()
        m = np.zeros((self.nf, self.nf))
        sub = np.zeros((n, n))
        sub[self.pupil.mask] = v * self.k
        m[:n, :n] = sub
        f = np.fft.fft2(m)[np.ix_(self.idx, self.idx)]
        self.sum = self.sum + np.abs(f) ** 2 / float(self.pupil.n_valid) ** 2
        self.n += 1

    def image(self):
        return self.sum / max(self.n, 1)


def first_order_analytic(w_full, geo, wavelength_m, df):
    """The analytic first-order image: the pupil-convolved PSD, ``psf.images`` of the PSD
    scaled into the linear regime, divided back."""
    import numpy as np

    from caosweep.analytic import psf as psfm
    k2 = (2 * np.pi / wavelength_m) ** 2
    scale = 1e-6 / max(float(np.sum(w_full)) * df ** 2 * k2, 1e-30)
    _, coro, _ = psfm.images(w_full * scale, df, wavelength_m, geo)
    return coro / scale


def _curve(img, peak, geo, sci):
    import numpy as np

    from caosweep.optics.science import contrast_curve
    sep, std, mean = contrast_curve(np.asarray(img), peak, geo.radius_lambda_d,
                                    width_lambda_d=sci.annulus_width_lambda_d,
                                    r_max_lambda_d=sci.field_lambda_d)
    return ([float(np.interp(s, sep, mean)) for s in SEPARATIONS],
            [float(np.interp(s, sep, std)) for s in SEPARATIONS])


def _at(summary: dict, sep: float, name: str = "contrast_mean") -> float:
    s, c = summary["separation_lambda_d"], summary[name]
    if not s or not c:
        return math.nan
    import numpy as np
    return float(np.interp(sep, s, c))


def _ratio(a, b) -> float:
    return a / b if b and b == b and a == a else math.nan


def run_physical(cfg, geo) -> dict:
    """The physical job's summary, its mean coronagraphic image (crop, units of the
    diffraction-limited peak), its Strehl and the mean first-order residual image."""
    from caosweep.engine.loop import simulate as physical
    obs = FirstOrderObserver(cfg, geo)
    t0 = time.perf_counter()
    r = physical(cfg, observer=obs)
    out = r.summary()
    out["bench_wall_s"] = time.perf_counter() - t0
    if r.coronagraphic_psf is not None:
        out["coro"] = r.coronagraphic_psf.tolist()
        out["psf_peak"] = float(r.psf.max())
        out["first_order"] = obs.image().tolist()
    return out


def load_store(path: Path) -> dict:
    if path.exists():
        d = json.loads(path.read_text())
        if d.get("version") == STORE_VERSION:
            return d
    return {"version": STORE_VERSION, "gains": {}, "runs": {}}


def save_store(path: Path, store: dict) -> None:
    """Write ``store`` merged over what the file holds now (another process may have added
    runs since it was read)."""
    disk = load_store(path)
    for k in ("gains", "runs"):
        store[k] = {**disk[k], **store[k]}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(store))
    tmp.replace(path)


def main(argv=None) -> int:  # noqa: C901
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", choices=("reduced", "full"), default="reduced")
    ap.add_argument("--duration", type=float, default=0.4)
    ap.add_argument("--burn-in", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cases", type=int, nargs="*", help="indices into the grid")
    ap.add_argument("--store", default="results/analytic_vs_physical.json")
    ap.add_argument("--regain", action="store_true", help="recompute the stored gains")
    ap.add_argument("--analytic-only", action="store_true",
                    help="only the cases whose physical run is stored")
    ap.add_argument("--markdown", action="store_true",
                    help="also print a markdown row per case (docs/ANALYTIC.md's table)")
    args = ap.parse_args(argv)
    from caosweep.analytic import simulate as analytic
    from caosweep.analytic.model import residual
    from caosweep.analytic.setup import geometry

    grid = REDUCED if args.grid == "reduced" else full_grid()
    if args.cases:
        grid = [grid[i] for i in args.cases]
    path = Path(args.store)
    store = load_store(path)
    print(f"# analytic / physical, physical runs of {args.duration:g} s "
          f"(burn-in {args.burn_in:g} s, seed {args.seed}); targets: WFE within "
          f"{100 * WFE_TARGET:.0f} %, contrast_mean within x{CONTRAST_TARGET:g}")
    print("case | WFE1 a/p | WFE a/p | contrast_mean a/p at " +
          " ".join(f"{s:g}" for s in SEPARATIONS) + " lambda/D", flush=True)
    n_out = n_done = 0
    rows = []
    for base in grid:
        gkey = json.dumps([base, args.duration, args.burn_in, args.seed])
        if args.regain or gkey not in store["gains"]:
            if args.analytic_only:      # writes nothing: a running grid may own the file
                continue
            store["gains"][gkey] = list(optimal_gains(base, args.duration, args.burn_in,
                                                      args.seed))
            save_store(path, store)
        case = (*base, *store["gains"][gkey])
        cfg = case_config(case, args.duration, args.burn_in, args.seed)
        key = json.dumps([case, args.duration, args.burn_in, args.seed])
        geo = geometry(cfg)
        t0 = time.perf_counter()
        ar = analytic(cfg, geo=geo)
        a = ar.summary()
        ta = time.perf_counter() - t0
        if key not in store["runs"]:
            if args.analytic_only:
                continue
            store["runs"][key] = run_physical(cfg, geo)
            save_store(path, store)
        n_done += 1
        p = store["runs"][key]
        if a["status"] != "ok" or p["status"] != "ok":
            n_out += 1
            print(f"{case_name(case)} | analytic {a['status']} ({a['message']}), physical "
                  f"{p['status']}: WFE1 {p['wfe_stage1_nm']}, WFE {p['wfe_nm']} nm *")
            continue
        r1 = _ratio(a["wfe_stage1_nm"], p["wfe_stage1_nm"])
        rw = _ratio(a["wfe_nm"], p["wfe_nm"])
        rc = [_ratio(_at(a, s), _at(p, s)) for s in SEPARATIONS]
        rs = [_ratio(_at(a, s, "contrast"), _at(p, s, "contrast")) for s in SEPARATIONS]
        bad = abs(rw - 1) > WFE_TARGET or any(not (1 / CONTRAST_TARGET <= r <= CONTRAST_TARGET)
                                              for r in rc)
        n_out += bad
        st = "CAO" if case[3] == 2 else "stage 1"
        beam = "80/20" if case[2] == "grey" else "dichroic"
        rows.append(f"| r0 {case[0]:g}, I {case[1]:g}, {beam}, {st}, g {case[4]:g}"
                    + (f" / {case[5]:g}" if case[3] == 2 else "") + (" *" if bad else "")
                    + f" | {a['wfe_stage1_nm']:.0f} / {p['wfe_stage1_nm']:.0f} | "
                    + f"{a['wfe_nm']:.0f} / {p['wfe_nm']:.0f} ({rw:.2f}) | "
                    + " | ".join(f"**{r:.2f}**" if not (1 / CONTRAST_TARGET <= r
                                                         <= CONTRAST_TARGET) else f"{r:.2f}"
                                 for r in rc)
                    + " | " + " ".join(f"{r:.2f}" for r in rs) + " |")
        print(f"{case_name(case)} | {a['wfe_stage1_nm']:.0f}/{p['wfe_stage1_nm']:.0f} "
              f"({r1:.2f}) | {a['wfe_nm']:.0f}/{p['wfe_nm']:.0f} ({rw:.2f}) | "
              + " ".join(f"{r:.2f}" for r in rc) + (" *" if bad else "")
              + f"   [analytic {ta:.2f} s, physical {p.get('bench_wall_s', math.nan):.0f} s]")
        print("    contrast_mean a: " + " ".join(f"{_at(a, s):.2e}" for s in SEPARATIONS)
              + "   p: " + " ".join(f"{_at(p, s):.2e}" for s in SEPARATIONS))
        print("    contrast (annulus std) a/p: " + " ".join(f"{r:.2f}" for r in rs)
              + f"; Strehl a/p {a['strehl']:.3f}/{p['strehl']:.3f}")
        if "first_order" in p:
            sci = cfg.science
            res = residual(cfg, geo)
            fa = first_order_analytic(res.w_final, geo, sci.wavelength_m, res.df_cpm)
            ma, _ = _curve(fa, 1.0, geo, sci)
            mp, _ = _curve(p["first_order"], 1.0, geo, sci)
            # the azimuthal structure of the physical mean image alone (no speckle noise)
            _, sp = _curve(p["coro"], p["psf_peak"], geo, sci)
            _, sa = _curve(ar.coronagraphic_psf, float(ar.psf.max()), geo, sci)
            print("    first-order image a/p: " + " ".join(f"{x / y:.2f}" for x, y in
                                                          zip(ma, mp))
                  + "; azimuthal std of the mean image a/p: "
                  + " ".join(f"{x / y:.2f}" for x, y in zip(sa, sp)), flush=True)
    print(f"# {n_out} of {n_done} cases outside the targets (*)")
    if args.markdown:
        print("| case | WFE stage 1 a / p [nm] | WFE final a / p [nm] | "
              + " | ".join(f"C({s:g})" for s in SEPARATIONS) + " | std a/p at "
              + ", ".join(f"{s:g}" for s in SEPARATIONS) + " |")
        print("|---" * (4 + len(SEPARATIONS)) + "|")
        print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
