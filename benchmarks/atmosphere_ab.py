"""Interleaved A/B of the frozen-flow atmosphere kernels of two trees (docs/PERFORMANCE.md,
"The cubic B-spline atmosphere"): the ``optics/atmosphere.py`` of an old checkout (e.g. the
bilinear kernels before issue 16) loaded beside this tree's, on the same default 2048-px
screens (seed 1), 216^2 pupil, 9 layers; alternating blocks of 100 calls each, advancing
2.5e-4 s per call.  Prints the median of the paired block ratios new / old per call.

    git worktree add /tmp/old 1300393 && python benchmarks/atmosphere_ab.py /tmp/old 15
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    from caosweep.config import AtmosphereConfig
    from caosweep.optics import atmosphere as new
    from caosweep.optics.pupil import make_pupil

    argv = sys.argv[1:] if argv is None else argv
    old_tree, reps = Path(argv[0]), int(argv[1]) if len(argv) > 1 else 15
    spec = importlib.util.spec_from_file_location(
        "old_atmosphere", old_tree / "caosweep" / "optics" / "atmosphere.py")
    old = importlib.util.module_from_spec(spec)
    sys.modules["old_atmosphere"] = old
    spec.loader.exec_module(old)
    cfg = AtmosphereConfig()
    pup = make_pupil(8.0, 1.16, 216)
    a_new = new.make_atmosphere(cfg, 216, pup.pixel_m, np.random.default_rng(1))
    a_old = old.make_atmosphere(cfg, 216, pup.pixel_m, np.random.default_rng(1))
    runs = new.pupil_runs(pup.mask)
    out, phi = np.empty((216, 216)), np.empty(int(pup.mask.sum()))
    w_new, w_old = a_new.pupil_window(pup.mask), a_old.pupil_window(pup.mask)
    dt = 2.5e-4
    cases = {
        "opd_m (full window)": (lambda k: a_old.opd_m(k * dt, out=out),
                                lambda k: a_new.opd_m(k * dt, out=out)),
        "opd_pupil_m (stateless)": (lambda k: a_old.opd_pupil_m(k * dt, runs, out=phi),
                                    lambda k: a_new.opd_pupil_m(k * dt, runs, out=phi)),
        "PupilWindow.opd_m (loop)": (lambda k: w_old.opd_m(k * dt, out=phi),
                                     lambda k: w_new.opd_m(k * dt, out=phi)),
    }
    for fo, fn in cases.values():
        fo(0)
        fn(0)
    res = {k: ([], []) for k in cases}
    k0 = 0
    for _ in range(reps):
        for name, pair in cases.items():
            for which, f in enumerate(pair):
                t = time.perf_counter()
                for k in range(100):
                    f(k0 + k)
                res[name][which].append((time.perf_counter() - t) / 100 * 1e3)
            k0 += 100
    for name, (o, n) in res.items():
        r = np.array(n) / np.array(o)
        print(f"{name}: old {np.median(o):.3f} ms, new {np.median(n):.3f} ms, new / old "
              f"{np.median(r):.2f} (IQR {np.percentile(r, 25):.2f}-{np.percentile(r, 75):.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
