"""Interleaved A/B timing of this tree against a git revision, in one process
(``python benchmarks/ab.py REV [--quick]``).  Printed, never asserted.

On a shared machine wall times move by 20-100 % from minute to minute, so absolute numbers
from different runs cannot be compared; a ratio measured in one process, alternating the
two versions call by call and taking the minimum of many repeats of each, can.  The old
version is the package of ``REV`` (``git archive``) imported under the name
``caosweep_ab_old``; both versions calibrate from the same cache directory.

``--cpu``: the loops' CPU time instead of their wall time (:func:`loops`).

``python benchmarks/ab.py --fast-vs-physical [--cpu] [--quick]``: no revision; this tree's
CAO loop on the physical and on the fast path, interleaved in one process (issue 21: the
fast path at least 2x the physical one per CAO job), :func:`fidelities`.

Reports, old and new: the hot kernels (pyramid images, detector noise of a SH frame, SH
spots, science PSF) and the loops (stage 1 alone with 4 kHz turbulence, the CAO) in ms per
stage-1 frame, the ratio new / old, and whether the loop's results are identical (they
should be, unless a change is meant to alter numbers).
"""

from __future__ import annotations

import io
import os
import pathlib
import re
import subprocess
import sys
import tarfile
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

OLD = "caosweep_ab_old"


def import_revision(rev: str, into: str):
    """Import the ``caosweep`` package of git revision ``rev`` as :data:`OLD`."""
    import importlib

    data = subprocess.run(["git", "archive", rev, "caosweep"], capture_output=True,
                          check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    root = pathlib.Path(into, "caosweep")
    for f in root.rglob("*.py"):
        f.write_text(re.sub(r"\bcaosweep\b(?=[.\s])", OLD, f.read_text()))
    root.rename(pathlib.Path(into, OLD))
    sys.path.insert(0, into)
    return importlib.import_module(OLD)


def _min_time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def interleaved(fns: dict, repeat: int, between=None) -> dict:
    """Minimum wall time [s] of each callable, calling them in turn ``repeat`` times;
    ``between()`` (untimed), if given, runs before each call."""
    for fn in fns.values():
        fn()
    best = {k: float("inf") for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            if between is not None:
                between()
            best[k] = min(best[k], _min_time(fn))
    return best


#: Bytes read between two calls of a "cold" case: more than the L2 and the L3 share
#: this VM sees, as the loop's other kernels do between two atmosphere steps.
EVICT_BYTES = 32 << 20


def loop_like_kernels(repeat: int) -> list[tuple[str, float, float]]:
    """The atmosphere and the DM surfaces as the loop calls them: the time advancing by
    one 4 kHz step per call, the caches evicted (:data:`EVICT_BYTES` read) before each
    call.  The new tree's atmosphere is its loop's (``pupil_window``) when it has one."""
    import importlib

    import numpy as np

    junk = np.ones(EVICT_BYTES // 8)
    rows = []
    objs = {}
    for tag, pkg in (("old", OLD), ("new", "caosweep")):
        config = importlib.import_module(f"{pkg}.config")
        atmo = importlib.import_module(f"{pkg}.optics.atmosphere")
        pupil = importlib.import_module(f"{pkg}.optics.pupil")
        dmmod = importlib.import_module(f"{pkg}.optics.dm")
        p = pupil.make_pupil(8.0, 1.16, 216)
        atm = atmo.make_atmosphere(config.SystemConfig().atmosphere, 216, p.pixel_m,
                                   np.random.default_rng(1))
        runs = atmo.pupil_runs(p.mask)
        win = atm.pupil_window(p.mask) if hasattr(atm, "pupil_window") else None
        objs[tag] = (atm, runs, win, dmmod.make_dm(p, 37), dmmod.make_dm(p, 19))
    step = {"old": 0, "new": 0}

    def atm_call(tag):
        atm, runs, win, _, _ = objs[tag]
        step[tag] += 1
        t = step[tag] * 2.5e-4
        return win.opd_m(t) if win is not None else atm.opd_pupil_m(t, runs)

    rng = np.random.default_rng(0)
    c1 = rng.normal(size=objs["new"][3].n_valid) * 1e-8
    c2 = rng.normal(size=objs["new"][4].n_valid) * 1e-8
    cases = {
        "atmosphere, advancing, evicted": {t: (lambda t=t: atm_call(t)) for t in objs},
        "DM1 surface 37x37, evicted": {t: (lambda o=o: o[3].surface_m(c1))
                                        for t, o in objs.items()},
        "DM2 surface 19x19, evicted": {t: (lambda o=o: o[4].surface_m(c2))
                                        for t, o in objs.items()},
    }
    for name, fns in cases.items():
        b = interleaved(fns, repeat, between=junk.sum)
        rows.append((name, 1e3 * b["old"], 1e3 * b["new"]))
    # the same results (the atmosphere at the same step, the surfaces)
    step["old"], step["new"] = 1000, 1000
    same = (np.array_equal(atm_call("old"), atm_call("new"))
            and np.array_equal(objs["old"][3].surface_m(c1), objs["new"][3].surface_m(c1))
            and np.array_equal(objs["old"][4].surface_m(c2), objs["new"][4].surface_m(c2)))
    rows.append(("(atmosphere and DM results identical: " + ("yes)" if same else "NO)"),
                 float("nan"), float("nan")))
    return rows


def kernels(old, repeat: int) -> list[tuple[str, float, float]]:
    import importlib

    import numpy as np

    rows = []
    rng = np.random.default_rng(0)
    mods = {}
    for tag, pkg in (("old", OLD), ("new", "caosweep")):
        mods[tag] = {m: importlib.import_module(f"{pkg}.optics.{m}")
                     for m in ("pupil", "pyramid", "detector", "shack_hartmann", "science")}
    p = mods["new"]["pupil"].make_pupil(8.0, 1.16, 216)
    opd = rng.normal(size=(216, 216)) * 30e-9
    objs = {t: (m["pyramid"].make_pyramid(p, 18, 790e-9),
                m["shack_hartmann"].make_shack_hartmann(p, 36, 790e-9),
                m["science"].make_science_camera(p, 760e-9, 2.0, 20.0)) for t, m in mods.items()}
    lam = 265.0 * objs["new"][1].spots(opd)
    def wfs_input(wfs):
        """The OPD as this revision's WFS takes it: pupil-pixel vector (optics.wfs) or map
        (revisions before the WavefrontSensor interface)."""
        mask = getattr(wfs, "pupil_mask", None)
        return opd if mask is None else opd[mask]

    cases = {
        "pyramid images": {t: (lambda o=o: o[0].images(opd)) for t, o in objs.items()},
        "detector noise, SH frame mag 5": {
            t: (lambda m=m: m["detector"].add_detector_noise(lam, 0.5, rng))
            for t, m in mods.items()},
        "detector noise, SH frame mag 9": {
            t: (lambda m=m: m["detector"].add_detector_noise(lam / 40, 0.5, rng))
            for t, m in mods.items()},
        "SH spots": {t: (lambda o=o: o[1].spots(opd)) for t, o in objs.items()},
        "SH measure, mag 5 (noise, centroid)": {
            t: (lambda o=o: o[1].measure(wfs_input(o[1]), 265.0, rng, 0.5))
            for t, o in objs.items()},
        "pyramid measure (noise, slopes)": {
            t: (lambda o=o: o[0].measure(wfs_input(o[0]), 500.0, rng, 0.5))
            for t, o in objs.items()},
        "science PSF + coronagraph": {t: (lambda o=o: o[2].images(opd))
                                      for t, o in objs.items()},
    }
    for name, fns in cases.items():
        b = interleaved(fns, repeat)
        rows.append((name, 1e3 * b["old"], 1e3 * b["new"]))
    return rows


def _run(job: tuple, cache: str):
    sim, cfg, cal = job
    return sim(cfg, cal, cache_dir=cache)


def loops(old, duration_s: float, repeat: int, cache: str, cpu: bool = False) -> list[tuple]:
    """The loops of both versions at mag 5 in ms per stage-1 frame (best of ``repeat``,
    interleaved).  ``cpu``: the loop's CPU time (``time.process_time``, substituted for
    the lock-step module's clock) instead of its wall time: on a loaded machine it leaves
    out the time the scheduler gives other processes, not the cache misses they cause."""
    import importlib
    import types

    rows = []
    if cpu:
        for pkg in (OLD, "caosweep"):
            mod = importlib.import_module(f"{pkg}.engine.lockstep")
            mod.time = types.SimpleNamespace(perf_counter=time.process_time)
    for label, over in (("stage 1, 4 kHz turbulence", {"run.stages": 1}),
                        ("CAO (2 stages)", {"run.stages": 2})):
        runs = {}
        for tag, pkg in (("old", OLD), ("new", "caosweep")):
            config = importlib.import_module(f"{pkg}.config")
            calib = importlib.import_module(f"{pkg}.engine.calibration")
            loop = importlib.import_module(f"{pkg}.engine.loop")
            cfg = config.apply_overrides(config.SystemConfig(), dict(over, **{
                "run.duration_s": duration_s, "run.burn_in_s": 0.0, "star.mag_I": 5.0}))
            cal = calib.calibrate(cfg, cache_dir=cache)
            runs[tag] = (loop.simulate, cfg, cal)
        results = {tag: _run(runs[tag], cache) for tag in ("old", "new")}    # warm-up
        best = {"old": float("inf"), "new": float("inf")}
        for _ in range(repeat):
            for tag in ("old", "new"):
                r = results[tag] = _run(runs[tag], cache)
                best[tag] = min(best[tag], r.loop_wall_s / r.stage1_frames)
        same = results["old"].wfe_nm == results["new"].wfe_nm
        rows.append((label, 1e3 * best["old"], 1e3 * best["new"],
                     results["old"].wfe_nm, results["new"].wfe_nm, same))
    return rows


def fidelities(duration_s: float, repeat: int, cache: str, cpu: bool = False) -> tuple:
    """This tree's CAO loop (mag 5, default configuration) on the physical and the fast
    path, interleaved run by run: (best ms per stage-1 frame of each, their WFE [nm])."""
    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine import lockstep
    from caosweep.engine.calibration import calibrate
    from caosweep.engine.loop import simulate

    if cpu:
        import types
        lockstep.time = types.SimpleNamespace(perf_counter=time.process_time)
    runs = {}
    for fid in ("physical", "fast"):
        cfg = apply_overrides(SystemConfig(), {"run.stages": 2, "run.fidelity": fid,
                                               "run.duration_s": duration_s,
                                               "run.burn_in_s": 0.0, "star.mag_I": 5.0})
        runs[fid] = (simulate, cfg, calibrate(cfg, cache_dir=cache))
    res = {fid: _run(runs[fid], cache) for fid in runs}             # warm-up
    best = {fid: float("inf") for fid in runs}
    for _ in range(repeat):
        for fid in runs:
            r = res[fid] = _run(runs[fid], cache)
            best[fid] = min(best[fid], r.loop_wall_s / r.stage1_frames)
    return ({f: 1e3 * b for f, b in best.items()}, {f: r.wfe_nm for f, r in res.items()})


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    if "--fast-vs-physical" in sys.argv:
        cache = os.environ.get("CAOSWEEP_AB_CACHE")
        quick = "--quick" in sys.argv
        with tempfile.TemporaryDirectory() as tmp:
            best, wfe = fidelities(0.03 if quick else 0.08, 2 if quick else 4,
                                   cache or os.path.join(tmp, "cache"), "--cpu" in sys.argv)
        print(f"CAO loop, {'CPU' if '--cpu' in sys.argv else 'wall'} ms per stage-1 frame "
              f"(mag 5, interleaved, best of runs): physical {best['physical']:.2f}, fast "
              f"{best['fast']:.2f}, physical / fast x{best['physical'] / best['fast']:.2f}"
              f" (WFE {wfe['physical']:.1f} / {wfe['fast']:.1f} nm)")
        return
    if not args:
        sys.exit("usage: python benchmarks/ab.py REV [--quick] [--kernels-only] [--cpu]\n"
                 "       python benchmarks/ab.py --fast-vs-physical [--quick] [--cpu]")
    quick = "--quick" in sys.argv
    with tempfile.TemporaryDirectory() as tmp:
        old = import_revision(args[0], tmp)
        print(f"A/B against {args[0]} (interleaved, min of repeats, one process)")
        print("kernels [ms per call]: old, new, new/old")
        for name, t_old, t_new in kernels(old, 10 if quick else 40) + loop_like_kernels(
                30 if quick else 100):
            if t_old != t_old:                        # a note row
                print(f"  {name}")
                continue
            print(f"  {name:32s} {t_old:7.3f} {t_new:7.3f}  x{t_new / t_old:.2f}")
        if "--kernels-only" in sys.argv:
            return
        cache = os.environ.get("CAOSWEEP_AB_CACHE", os.path.join(tmp, "cache"))
        cpu = "--cpu" in sys.argv
        print(f"loops [{'CPU' if cpu else 'wall'} ms per stage-1 frame, mag 5]: old, new, "
              "new/old, WFE old/new [nm]")
        for label, t_old, t_new, w_old, w_new, same in loops(
                old, 0.03 if quick else 0.08, 2 if quick else 4, cache, cpu):
            print(f"  {label:28s} {t_old:7.2f} {t_new:7.2f}  x{t_new / t_old:.2f}  "
                  f"{w_old:.3f} / {w_new:.3f} ({'identical' if same else 'DIFFERENT'})")


if __name__ == "__main__":
    main()
