"""cao-sweep benchmarks (``make bench``): timings and ratios, printed, never asserted.

Measures, at the default sampling (216 px pupil, 36x36 SH, 18x18 pyramid):
- each hot kernel against its numpy reference (speed-up ratio) and against a measured limit
  of this machine (:func:`limits`): the kernel's floor is its operation count at the rate
  the machine reaches on the operation that bounds it (float32 / float64 GEMM flops for the
  pyramid products, the SH MFT, the DM stencil and the atmosphere interpolation; complex64
  FFT flops ``5 N log2 N`` per transform for the PSF; for the detector noise, which must
  draw a uniform and a normal per pixel, the cheaper of numpy's bulk draws and the
  detector's vectorised lanes (caosweep.optics.lanes) per value; streaming
  read bandwidth for the float32 mat-vecs); "of limit" = floor / measured time,
- the same for the loops: the floor of a stage-1 frame is the sum of its kernel calls'
  floors, its reference the sum of the same calls' numpy references
  (:func:`frame_reference_ms`),
- the atmosphere as the loop calls it (the time advancing, the caches evicted before each
  call: :func:`_best_evicted`), through the loop's ``PupilWindow`` and the stateless call,
- wall ms per simulated stage-1 frame of three loops: stage 1 alone single-rate, like
  for like with an OOPAO-style loop (``stages = 1``, ``stage2.rate_hz = 1000``: one
  turbulence step per SH frame; issue 3's target is 10x faster than the ~60 ms per frame
  of OOPAO-style numpy code, i.e. <= 6 ms), stage 1 alone with the paper's 4 kHz
  turbulence (4 atmosphere steps per SH frame), and the CAO (4 turbulence steps +
  4 pyramid frames + 1 SH frame + PSFs at 1 kHz),
- calibration time cold (empty cache) and cached,
- the analytic tier: its per-geometry set-up and the time per configuration (issue 18),
- peak resident memory of each measurement (run in its own process).

Run: ``python benchmarks/run.py [--quick]``.  Threads are pinned to one (BLAS, numba).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def _best(fn, repeat=20):
    """Best (minimum) wall time of ``repeat`` calls after one warm-up: on a shared machine
    the minimum moves far less with the load than the median."""
    return _min_time(fn, repeat)


def _min_time(fn, repeat=20):
    fn()
    return min(_timed(fn) for _ in range(repeat))


def _timed(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _best_evicted(fn, repeat=100, evict_bytes=32 << 20):
    """Best wall time of ``repeat`` calls of ``fn``, each after reading ``evict_bytes``
    (more than the L2 and this VM's share of the L3): a kernel as the loop calls it, its
    data evicted by the loop's other kernels since its last call."""
    import numpy as np

    junk = np.ones(evict_bytes // 8)
    fn()
    best = float("inf")
    for _ in range(repeat):
        junk.sum()
        best = min(best, _timed(fn))
    return best


def limits() -> dict:
    """Measured throughput of this machine's bounding operations (best of repeats, one
    thread): GEMM [flop/s] in float32 and float64 (432^3, the pyramid's size), batched
    complex64 FFTs of 432 points [flop/s, 5 N log2 N per transform], numpy's bulk uniform
    and standard-normal draws [s per value], and the streaming read of a 6.4 MB float32
    array (the reconstructor's size) [bytes/s]."""
    import math

    import numpy as np
    import scipy.fft

    rng = np.random.default_rng(0)
    out = {}
    for dt, key in ((np.float32, "sgemm_flops"), (np.float64, "dgemm_flops")):
        a = rng.standard_normal((432, 432)).astype(dt)
        c = np.empty_like(a)
        out[key] = 2 * 432 ** 3 / _min_time(lambda a=a, c=c: np.matmul(a, a, out=c))
    # float32 GEMM at the shape of the pyramid's largest product (checkerboard block
    # stack 216 x 108 times the row-transformed field 108 x 864): OpenBLAS's rate depends
    # on the shape (on the AVX2 machine 35 GFlop/s here against 12 at 432^3)
    a = rng.standard_normal((216, 108)).astype(np.float32)
    b = rng.standard_normal((108, 864)).astype(np.float32)
    c = np.empty((216, 864), np.float32)
    out["sgemm_pyramid_flops"] = 2 * 216 * 108 * 864 / _min_time(
        lambda: np.matmul(a, b, out=c))
    x = (rng.standard_normal((216, 432)) + 1j * rng.standard_normal((216, 432))).astype(
        np.complex64)
    out["fft_c64_flops"] = 216 * 5 * 432 * math.log2(432) / _min_time(
        lambda: scipy.fft.fft(x, axis=1, workers=1))
    n = 200_000
    out["uniform_s"] = _min_time(lambda: rng.random(n)) / n
    out["normal_s"] = _min_time(lambda: rng.standard_normal(n)) / n
    # the same from the detector's vectorised lanes (caosweep.optics.lanes): a uniform
    # (one lane value) and a Box-Muller normal (half a pair of lane values, log, sqrt,
    # sine or cosine); the noise floor takes the cheaper of the two ways per value
    from caosweep.optics.lanes import add_box_muller, fill_unit_doubles, lane_state

    st = lane_state(rng)
    d = np.empty(n)
    z = np.zeros(n)
    out["lanes_uniform_s"] = _min_time(lambda: fill_unit_doubles(st, d)) / n
    out["lanes_normal_s"] = (_min_time(lambda: (fill_unit_doubles(st, d),
                                                add_box_muller(d, 1.0, z))) / n)
    big = rng.standard_normal(800 * 1992).astype(np.float32)
    out["read_bytes_per_s"] = big.nbytes / _min_time(lambda: np.dot(big, big))
    return out


def _dm_flops(dm) -> float:
    """2 flops per actuator and stencil pixel (the shared-stencil DM surface)."""
    st = dm._stencils
    return 2.0 * dm.n_valid * (st.stencils[0].size if st is not None else 0)


def floors(lim: dict, sh, pyr, cam, dms, n_layers: int, n_pupil_px: int, n_sh_px: int,
           n_recon: tuple) -> dict:
    """Floor [s] of each kernel at the measured limits (module docstring)."""
    import math

    import numpy as np

    n = pyr.n_pupil
    ne, no = (n + 1) // 2, n // 2
    # pyramid: the four half-length float32 GEMMs of the checkerboard path, else the two
    # dense ones (24 n^3 flops), at the float32
    # GEMM rate of the pyramid's product shape
    # (the Karatsuba split is applied to the two second products only: 3/4 of their
    # flops, 121 -> 101 MFlop per image at 216 px; docs/PERFORMANCE.md)
    first = 2 * (2 * n * ne * 2 * no + 2 * n * no * 2 * ne)
    second = 2 * (2 * no * ne * 4 * n + 2 * ne * no * 4 * n)
    if getattr(pyr, "karatsuba", False):
        second *= 0.75
    pyr_flops = first + second if pyr.checkerboard else 24 * n ** 3
    q, m = sh._mft.shape                     # nodes x pupil samples per lenslet axis
    # SH MFT, complex float64, folded (a quarter of the dense W E W^T multiply-adds)
    sh_flops = sh.n_valid * 8 * (q * m * m + q * q * m) / 4
    nf, h = cam.n_fft, 2 * cam.half_width_px + 1
    psf_flops = (n + h) * 5 * nf * math.log2(nf)
    per_px = (min(lim["uniform_s"], lim.get("lanes_uniform_s", np.inf))
              + min(lim["normal_s"], lim.get("lanes_normal_s", np.inf)))
    noise_s = lambda px: px * per_px   # noqa: E731
    return {
        # separable cubic B-spline: 4 multiply-adds along x (each x-interpolated row reused
        # by the 4 output rows it feeds) + 4 along y per layer and output pixel
        "atmosphere": 2 * 8 * n_layers * n * n / lim["dgemm_flops"],
        "atmosphere_pupil": 2 * 8 * n_layers * n_pupil_px / lim["dgemm_flops"],
        "sh_spots": sh_flops / lim["dgemm_flops"],
        "detector_noise": noise_s(n_sh_px),
        "pyramid_noise": noise_s(4 * pyr.n_subap ** 2),
        "dm_surface": _dm_flops(dms[0]) / lim["dgemm_flops"],
        "dm2_surface": _dm_flops(dms[1]) / lim["dgemm_flops"],
        "reconstructor": 4 * n_recon[0] * n_recon[1] / lim["read_bytes_per_s"],
        "pyramid_images": pyr_flops / lim.get("sgemm_pyramid_flops", lim["sgemm_flops"]),
        "science_images": psf_flops / lim["fft_c64_flops"],
    }


def kernels() -> dict:
    """Best ms per call of each kernel and of its numpy reference, the machine's limits
    and each kernel's floor at them (:func:`limits`, :func:`floors`)."""
    import numpy as np

    from caosweep.config import SystemConfig
    from caosweep.optics.atmosphere import make_atmosphere, pupil_runs
    from caosweep.optics.detector import add_detector_noise, add_detector_noise_reference
    from caosweep.optics.dm import make_dm
    from caosweep.optics.kernels import MatVec32
    from caosweep.optics.pupil import make_pupil
    from caosweep.optics.pyramid import make_pyramid
    from caosweep.optics.science import make_science_camera
    from caosweep.optics.shack_hartmann import make_shack_hartmann

    cfg = SystemConfig()
    p = make_pupil(8.0, 1.16, 216)
    rng = np.random.default_rng(0)
    atm = make_atmosphere(cfg.atmosphere, 216, p.pixel_m, rng)
    opd = atm.opd_m(0.0) * 0.05
    out = {}
    buf = np.empty((216, 216))
    out["atmosphere_numba_ms"] = 1e3 * _best(lambda: atm.opd_m(0.001, out=buf))
    out["atmosphere_numpy_ms"] = 1e3 * _best(lambda: atm.opd_m_reference(0.001), 5)
    sh = make_shack_hartmann(p, 36, 790e-9)
    out["sh_spots_ms"] = 1e3 * _best(lambda: sh.spots(opd))
    out["sh_spots_numpy_ms"] = 1e3 * _best(lambda: sh.spots_reference(opd), 5)
    opd_px = opd[p.mask]                        # the WFS interface: pupil pixels
    out["sh_measure_noisy_ms"] = 1e3 * _best(lambda: sh.measure(opd_px, 1000.0, rng, 0.5))
    lam = 265.0 * sh.spots(opd)                 # a mag-5 stage-1 SH frame [e-]
    out["detector_noise_ms"] = 1e3 * _best(lambda: add_detector_noise(lam, 0.5, rng))
    out["detector_noise_numpy_ms"] = 1e3 * _best(
        lambda: add_detector_noise_reference(lam, 0.5, rng))
    dm = make_dm(p, 37)
    cmd = rng.normal(size=dm.n_valid) * 1e-8
    out["dm_surface_ms"] = 1e3 * _best(lambda: dm.surface_m(cmd))
    out["dm_surface_numpy_ms"] = 1e3 * _best(lambda: dm.influence @ cmd)
    dm2 = make_dm(p, 19)
    cmd2 = rng.normal(size=dm2.n_valid) * 1e-8
    out["dm2_surface_ms"] = 1e3 * _best(lambda: dm2.surface_m(cmd2))
    out["dm2_surface_numpy_ms"] = 1e3 * _best(lambda: dm2.influence @ cmd2)
    recon = rng.normal(size=(800, 2 * sh.n_valid))
    rec32 = MatVec32(recon)
    slopes = rng.normal(size=2 * sh.n_valid)
    out["reconstructor_ms"] = 1e3 * _best(lambda: rec32(slopes))
    out["reconstructor_numpy_ms"] = 1e3 * _best(lambda: recon @ slopes)
    runs = pupil_runs(p.mask)
    phi = np.empty(p.n_valid)
    out["atmosphere_pupil_ms"] = 1e3 * _best(lambda: atm.opd_pupil_m(0.001, runs, out=phi))
    out["atmosphere_pupil_numpy_ms"] = out["atmosphere_numpy_ms"]
    # as the loop calls it: the time advancing by one 4 kHz step per call, the caches
    # evicted in between; the stateless call against the loop's PupilWindow
    win = atm.pupil_window(p.mask)
    step = [0]

    def advancing(call):
        def fn():
            step[0] += 1
            call(step[0] * 2.5e-4)
        return fn

    out["atmosphere_evicted_stateless_ms"] = 1e3 * _best_evicted(
        advancing(lambda t: atm.opd_pupil_m(t, runs, out=phi)))
    out["atmosphere_evicted_window_ms"] = 1e3 * _best_evicted(
        advancing(lambda t: win.opd_m(t, out=phi)))
    pyr = make_pyramid(p, 18, 790e-9)
    out["pyramid_images_ms"] = 1e3 * _best(lambda: pyr.images(opd))
    out["pyramid_path"] = ("checkerboard, Karatsuba" if getattr(pyr, "karatsuba", False)
                           else "checkerboard" if pyr.checkerboard else "dense")
    out["pyramid_images_numpy_fft_ms"] = 1e3 * _best(lambda: pyr.images_reference(opd), 3)
    out["pyramid_measure_noisy_ms"] = 1e3 * _best(lambda: pyr.measure(opd_px, 500.0, rng,
                                                                      0.5))
    cam = make_science_camera(p, 760e-9, 2.0, 20.0)
    out["science_images_ms"] = 1e3 * _best(lambda: cam.images(opd))
    out["science_images_numpy_ms"] = 1e3 * _best(lambda: cam.reference_images(opd), 5)
    for name in KERNELS:
        out[f"{name}_speedup"] = out[_ref_key(out, name)] / out[_fast_key(out, name)]
    lim = limits()
    fl = floors(lim, sh, pyr, cam, (dm, dm2), len(cfg.atmosphere.altitude_m), p.n_valid,
                lam.size, recon.shape)
    out["limits"] = lim
    out["floors_ms"] = {k: 1e3 * v for k, v in fl.items()}
    out["pyramid_noise_ms"] = 1e3 * _best(
        lambda: add_detector_noise(500.0 * pyr.flat_images, 0.5, rng))
    out["pyramid_noise_numpy_ms"] = 1e3 * _best(
        lambda: add_detector_noise_reference(500.0 * pyr.flat_images, 0.5, rng))
    out["detector_noise_numpy_stream_ms"] = 1e3 * _best(
        lambda: add_detector_noise(lam, 0.5, rng, numpy_stream=True))
    return out


def frame_reference_ms(k: dict, label: str) -> float:
    """One stage-1 frame of the loop ``label`` [ms] made of the kernels' numpy references
    (the same calls as :func:`frame_floor_ms`; the atmosphere's reference is the numpy
    216x216 window, the noise numpy's ``poisson`` + ``normal``; no Python loop overhead):
    the loop's "reference" in ``make bench``'s ratio column."""
    steps = 1 if label == "single-rate stage 1" else 4
    ms = (steps * k["atmosphere_numpy_ms"] + k["sh_spots_numpy_ms"]
          + k["detector_noise_numpy_ms"] + k["dm_surface_numpy_ms"]
          + 2 * k["reconstructor_numpy_ms"] + steps / 5 * k["science_images_numpy_ms"])
    if label == "CAO (2 stages)":
        ms += 4 * (k["pyramid_images_numpy_fft_ms"] + k["pyramid_noise_numpy_ms"]
                   + k["dm2_surface_numpy_ms"] + 2 * k["reconstructor_numpy_ms"] / 4)
    return ms


def frame_floor_ms(k: dict, label: str) -> float:
    """Floor of one stage-1 frame of the loop ``label`` [ms]: the sum of its kernel calls'
    floors (default cadences: 4 turbulence steps per SH frame, a PSF every 5 steps; the
    single-rate loop one step per frame and a PSF every 5 frames)."""
    f = k["floors_ms"]
    steps = 1 if label == "single-rate stage 1" else 4
    ms = (steps * f["atmosphere_pupil"] + f["sh_spots"] + f["detector_noise"]
          + f["dm_surface"] + 2 * f["reconstructor"] + steps / 5 * f["science_images"])
    if label == "CAO (2 stages)":
        ms += 4 * (f["pyramid_images"] + f["pyramid_noise"] + f["dm2_surface"]
                   + 2 * f["reconstructor"] / 4)
    return ms


#: Kernels timed against a numpy reference, in the order printed.
KERNELS = ("atmosphere", "atmosphere_pupil", "sh_spots", "detector_noise", "dm_surface",
           "dm2_surface", "reconstructor", "pyramid_images", "science_images")


def _fast_key(d: dict, name: str) -> str:
    return f"{name}_numba_ms" if f"{name}_numba_ms" in d else f"{name}_ms"


def _ref_key(d: dict, name: str) -> str:
    return [k for k in d if k.startswith(name + "_numpy")][0]


#: The loops timed by :func:`loop`: label -> configuration overrides.
LOOPS = {
    "single-rate stage 1": {"run.stages": 1, "stage2.rate_hz": 1000.0},
    "stage 1, 4 kHz turbulence": {"run.stages": 1},
    "CAO (2 stages)": {"run.stages": 2},
}
#: ms per frame of OOPAO-style numpy code at the same sampling (issue 3).
OOPAO_MS_PER_FRAME = 60.0


def loop(label: str, duration_s: float, cache: str, repeat: int = 3) -> dict:
    """The loop ``LOOPS[label]`` at mag 5: best of ``repeat`` runs (after a jit warm-up)."""
    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.calibration import calibrate
    from caosweep.engine.loop import simulate

    cfg = apply_overrides(SystemConfig(), dict(LOOPS[label], **{
        "run.duration_s": duration_s, "run.burn_in_s": 0.0, "star.mag_I": 5.0}))
    cal = calibrate(cfg, cache_dir=cache)
    simulate(apply_overrides(cfg, {"run.duration_s": 0.004}), cal, cache_dir=cache)  # jit
    r = min((simulate(cfg, cal, cache_dir=cache) for _ in range(repeat)),
            key=lambda res: res.loop_wall_s)
    return {"loop": label, "simulated_s": duration_s, "loop_wall_s": r.loop_wall_s,
            "ms_per_stage1_frame": 1e3 * r.loop_wall_s / r.stage1_frames,
            "projected_wall_per_simulated_s": r.loop_wall_s / duration_s,
            "job_wall_s": r.wall_s, "wfe_nm": r.wfe_nm}


def analytic(cache: str, repeat: int = 5) -> dict:
    """The analytic tier (caosweep.analytic, issue 18) at mag 7, grey 80/20: the one-off
    per-geometry set-up (cold) and the median CPU and wall time per configuration after it,
    stage 1 alone and the CAO, each configuration a new one (magnitudes 7.0, 7.1, ...: the
    tier keeps a configuration's stage-1 part), and a CAO job of a stage-2 gain search
    (the stage-1 part shared; CPU time: the per-core cost, less sensitive to the load)."""
    from caosweep.analytic import simulate
    from caosweep.analytic.setup import geometry
    from caosweep.config import SystemConfig, apply_overrides

    cfg = apply_overrides(SystemConfig(), {"star.mag_I": 7.0})
    t0 = time.perf_counter()
    geometry(cfg, cache_dir=cache)
    out = {"analytic_setup_cold_s": time.perf_counter() - t0}
    simulate(apply_overrides(cfg, {"star.mag_I": 6.0}), cache_dir=cache)      # warm-up
    runs = {f"stages{st}": [apply_overrides(cfg, {"run.stages": st,
                                                  "star.mag_I": 7.0 + 0.1 * i})
                            for i in range(repeat)] for st in (1, 2)}
    runs["search2"] = [apply_overrides(cfg, {"stage2.gain": 0.1 + 0.1 * i})
                       for i in range(repeat)]
    simulate(apply_overrides(cfg, {"stage2.gain": 0.05}), cache_dir=cache)   # its stage 1
    for name, cfgs in runs.items():
        cpu, wall = [], []
        for c in cfgs:
            t0, w0 = time.process_time(), time.perf_counter()
            simulate(c, cache_dir=cache)
            cpu.append(time.process_time() - t0)
            wall.append(time.perf_counter() - w0)
        out[f"analytic_{name}_cpu_s"] = sorted(cpu)[repeat // 2]
        out[f"analytic_{name}_wall_s"] = sorted(wall)[repeat // 2]
    return out


def paper_sweep_jobs() -> dict:
    """Jobs of every sweeps/paper-*.toml under ``--fidelity analytic`` (without its
    ``outputs``, which the tier refuses): stage-1-alone and CAO jobs, gain searches
    included (the executor's count: search1, search2 per flux point, the grid)."""
    from dataclasses import replace
    from pathlib import Path

    from caosweep.sweep.expand import flux_point, n_grid_jobs, search1_jobs
    from caosweep.sweep.spec import load_spec, with_fidelity

    out = {}
    for path in sorted(Path("sweeps").glob("paper-*.toml")):
        spec = with_fidelity(replace(load_spec(path), outputs=()), "analytic")
        n_grid = n_grid_jobs(spec)
        s1 = search1_jobs(spec, n_grid)
        n_s2 = (len(spec.gain_search2) * len({flux_point(j.params) for j in s1})
                if "gain2_factor" in spec.axes else 0)
        stages = spec.axes.get("stages", [spec.base.run.stages])
        n_grid_cao = n_grid * sum(1 for v in stages if int(v) == 2) // len(stages)
        out[path.stem] = {"stage1": len(s1) + n_grid - n_grid_cao, "cao_search": n_s2,
                          "cao_grid": n_grid_cao}
    return out


def cpu_with_workers_s() -> float:
    """CPU seconds [user + system] of this process and of its child processes: those
    reaped (``RUSAGE_CHILDREN``) and those alive (the loky workers, via psutil if
    installed): on a shared machine the work done, whatever the load."""
    me, ch = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
        resource.RUSAGE_CHILDREN)
    total = me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime
    try:
        import psutil
    except ImportError:
        return total
    for p in psutil.Process().children(recursive=True):
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except psutil.Error:
            pass
    return total


def paper_sweeps(cache: str, n_jobs: int = 2) -> dict:
    """Every sweeps/paper-*.toml run for real under ``--fidelity analytic`` (without its
    ``outputs``, which the tier refuses) on ``n_jobs`` loky workers into a temporary
    folder, after the per-geometry set-ups (built first, timed apart: the issue's target
    is "after a one-off set-up per geometry"): wall time of each spec's
    ``SweepRunner.run`` (gain searches, grid, HDF5 writes, worker start), its CPU time
    (parent and workers, :func:`cpu_with_workers_s`), its jobs, and the load average
    before and after (the machine may be shared)."""
    from dataclasses import replace
    from pathlib import Path

    from caosweep.analytic.setup import geometry
    from caosweep.sweep.executor import SweepRunner
    from caosweep.sweep.expand import grid_jobs, search1_jobs
    from caosweep.sweep.spec import load_spec, with_fidelity

    specs = {p.stem: with_fidelity(replace(load_spec(p), outputs=()), "analytic")
             for p in sorted(Path("sweeps").glob("paper-*.toml"))}
    t0 = time.perf_counter()
    for spec in specs.values():
        jobs = search1_jobs(spec, 0) if spec.uses_factors else grid_jobs(spec)
        for j in jobs:
            geometry(j.config, cache_dir=cache)
    out = {"setup_s": time.perf_counter() - t0, "load_before": os.getloadavg()[0],
           "specs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name, spec in specs.items():
            t0, c0 = time.perf_counter(), cpu_with_workers_s()
            prog = SweepRunner(spec, Path(tmp) / f"{name}.h5", n_jobs=n_jobs,
                               cache_dir=cache).run()
            out["specs"][name] = {"wall_s": time.perf_counter() - t0,
                                  "cpu_s": cpu_with_workers_s() - c0, "jobs": prog.done,
                                  "diverged": prog.diverged, "failed": prog.failed}
    out["load_after"] = os.getloadavg()[0]
    return out


def calibration(cache: str) -> dict:
    from caosweep.config import SystemConfig
    from caosweep.engine.calibration import calibrate

    t0 = time.perf_counter()
    calibrate(SystemConfig(), cache_dir=cache)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    calibrate(SystemConfig(), cache_dir=cache)
    return {"calibration_cold_s": cold, "calibration_cached_s": time.perf_counter() - t0}


def _child(what: str, *args) -> dict:
    """Run one measurement in a fresh process; add its peak memory."""
    code = ("import json,sys,resource; sys.path.insert(0, 'benchmarks'); import run as b; "
            f"r = b.{what}(*{args!r}); "
            "r['peak_rss_mb'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024; "
            "print(json.dumps(r))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    quick = "--quick" in sys.argv
    dur = 0.05 if quick else 0.25
    print("cao-sweep benchmarks (1 thread; best of repeats; machine load affects them; "
          "benchmarks/ab.py REV compares with a revision in one process)")
    with tempfile.TemporaryDirectory() as cache:
        cal = _child("calibration", cache)
        print(f"calibration: cold {cal['calibration_cold_s']:.1f} s, cached "
              f"{cal['calibration_cached_s']:.2f} s, peak {cal['peak_rss_mb']:.0f} MB")
        k = _child("kernels")
        lim = k["limits"]
        print(f"limits: sgemm {lim['sgemm_flops'] / 1e9:.0f} GFlop/s (432^3; "
              f"{lim['sgemm_pyramid_flops'] / 1e9:.0f} at the pyramid's 216x108x864), dgemm "
              f"{lim['dgemm_flops'] / 1e9:.0f} GFlop/s, complex64 FFT "
              f"{lim['fft_c64_flops'] / 1e9:.1f} GFlop/s, uniform "
              f"{lim['uniform_s'] * 1e9:.1f} ns, normal {lim['normal_s'] * 1e9:.1f} ns "
              f"(lanes {lim['lanes_uniform_s'] * 1e9:.1f} / {lim['lanes_normal_s'] * 1e9:.1f}"
              f" ns), "
              f"read {lim['read_bytes_per_s'] / 1e9:.0f} GB/s")
        print("kernels [ms per call], speed-up over the numpy reference, fraction of the "
              "floor at the limits:")
        for name in KERNELS:
            fast, ref = k[_fast_key(k, name)], k[_ref_key(k, name)]
            print(f"  {name:16s} {fast:7.2f} ms  (numpy reference {ref:7.2f} ms, "
                  f"x{k[name + '_speedup']:.1f}; floor {k['floors_ms'][name]:.3f} ms, "
                  f"{k['floors_ms'][name] / fast:4.0%} of limit)")
        print(f"  atmosphere in the loop (time advancing, caches evicted before each call): "
              f"PupilWindow {k['atmosphere_evicted_window_ms']:.2f} ms, stateless "
              f"opd_pupil_m {k['atmosphere_evicted_stateless_ms']:.2f} ms")
        print(f"  pyramid_noise    {k['pyramid_noise_ms']:7.3f} ms  (numpy reference "
              f"{k['pyramid_noise_numpy_ms']:7.3f} ms, "
              f"x{k['pyramid_noise_numpy_ms'] / k['pyramid_noise_ms']:.1f}; floor "
              f"{k['floors_ms']['pyramid_noise']:.3f} ms, "
              f"{k['floors_ms']['pyramid_noise'] / k['pyramid_noise_ms']:4.0%} of limit)")
        print(f"  detector_noise with numpy's stream (numpy_stream=True): "
              f"{k['detector_noise_numpy_stream_ms']:.2f} ms")
        print(f"  sh_measure (photon + read noise)      {k['sh_measure_noisy_ms']:7.2f} ms")
        print(f"  pyramid_measure (photon + read noise) {k['pyramid_measure_noisy_ms']:7.2f} ms"
              f" (products: {k['pyramid_path']})")
        print("loops [wall ms per simulated stage-1 frame, best of 3], against the same "
              "frame made of the numpy reference kernels and the floor at the limits:")
        for label in LOOPS:
            r = _child("loop", label, dur, cache)
            ms = r["ms_per_stage1_frame"]
            extra = (f"  -> x{OOPAO_MS_PER_FRAME / ms:.1f} vs OOPAO-style numpy "
                     f"({OOPAO_MS_PER_FRAME:g} ms; issue 3 target x10: "
                     f"{'met' if ms <= OOPAO_MS_PER_FRAME / 10 else 'NOT met'})"
                     if label == "single-rate stage 1" else "")
            floor = frame_floor_ms(k, label)
            ref = frame_reference_ms(k, label)
            print(f"  {label:26s} {ms:6.2f} ms  (numpy reference kernels {ref:6.2f} ms, "
                  f"x{ref / ms:.1f}; floor {floor:.2f} ms, {floor / ms:4.0%} of limit), "
                  f"{r['projected_wall_per_simulated_s']:5.1f} s per simulated second, "
                  f"peak {r['peak_rss_mb']:.0f} MB{extra}")
        a = _child("analytic", cache)
        print(f"analytic tier: set-up {a['analytic_setup_cold_s']:.1f} s once per geometry; "
              f"per configuration stage 1 alone {a['analytic_stages1_cpu_s']:.2f} s CPU "
              f"({a['analytic_stages1_wall_s']:.2f} s wall), CAO "
              f"{a['analytic_stages2_cpu_s']:.2f} s CPU ({a['analytic_stages2_wall_s']:.2f} s "
              f"wall), CAO of a stage-2 gain search {a['analytic_search2_cpu_s']:.2f} s CPU, "
              f"peak {a['peak_rss_mb']:.0f} MB (issue 18 target < 1 s)")
        jobs = paper_sweep_jobs()
        total = 0.0
        for name, n in jobs.items():
            cpu = (n["stage1"] * a["analytic_stages1_cpu_s"]
                   + n["cao_search"] * a["analytic_search2_cpu_s"]
                   + n["cao_grid"] * a["analytic_stages2_cpu_s"])
            total += cpu
            n_all = n["stage1"] + n["cao_search"] + n["cao_grid"]
            print(f"  {name:28s} {n_all:4d} jobs ({n['cao_search'] + n['cao_grid']} CAO): "
                  f"{cpu / 2:5.0f} s on two cores (projected from the CPU per configuration)")
        print(f"  every paper sweep: {total / 2:.0f} s on two cores, projected; issue 18 "
              f"target 120 s: {'met' if total / 2 <= 120 else 'NOT met'}")
        if not quick:
            p = _child("paper_sweeps", cache)
            print(f"  run for real (--fidelity analytic, 2 loky workers, load average "
                  f"{p['load_before']:.1f} -> {p['load_after']:.1f}; geometry set-ups "
                  f"{p['setup_s']:.0f} s before):")
            for name, r in p["specs"].items():
                print(f"  {name:28s} {r['jobs']:4d} jobs: {r['wall_s']:5.0f} s wall, "
                      f"{r['cpu_s']:5.0f} s CPU ({r['diverged']} diverged, "
                      f"{r['failed']} failed)")
            wall = sum(r["wall_s"] for r in p["specs"].values())
            cpu = sum(r["cpu_s"] for r in p["specs"].values())
            print(f"  every paper sweep: {wall:.0f} s wall on two cores"
                  f"{' (machine loaded)' if p['load_before'] > 2.5 else ''}, {cpu:.0f} s "
                  f"CPU (parent + workers); issue 18 target 120 s: "
                  f"{'met' if wall <= 120 else 'NOT met'} by this wall time, "
                  f"{'met' if cpu / 2 <= 120 else 'NOT met'} by the idle two-core "
                  f"projection CPU / 2 = {cpu / 2:.0f} s (both workers busy)")
    print(f"(peak RSS of this driver: "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB)")


if __name__ == "__main__":
    main()
