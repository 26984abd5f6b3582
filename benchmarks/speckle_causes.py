"""What decorrelates the stage-1 speckles of a single frozen layer (issue 15, part 4).

One frozen-flow layer (default 15 m/s x 1.5 = 22.5 m/s towards 38 deg, r0 = 0.157 m), noise
off, stage 1 alone (or the CAO with ``--stages 2``), coronagraphic frames every ``--every``
stage-2 steps, streamed into :class:`caosweep.engine.speckle.SpeckleObserver`.  Each switch
removes one candidate cause:

- ``--lowpass F``: the layer's periodic screen is low-passed before the run to
  ``|k_x|, |k_y| < F / (2 d)`` (d = the SH subaperture pitch; F = 1: the SH Nyquist square),
  so the WFS has nothing to alias: a perfect anti-aliasing filter on the turbulence (which
  also removes the fitting error, which lies beyond the DM cut-off, outside A1-A3).
- ``--direction`` / ``--speed``: move the aliased frequencies m v / d (a frozen layer's
  aliased speckles rotate at m . v / d relative to the rest of the field).
- ``--every 1``: frames at every 4 kHz step instead of one sub-step of each stage-1 frame.
- ``--noise``: photon + read noise on.
- ``--paper-profile``: the paper's nine layers (every layer low-passed with ``--lowpass``).

Prints one JSON line: the first 1/e crossings (paper's and pooled estimator), the
two-component fits, the WFE and the first 60 lags of the A1 curve.  A measurement, never an
assertion.  Example (about 2 min of CPU for 0.5 s at full size):

    python benchmarks/speckle_causes.py --duration 0.5 --lowpass 1
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def one_layer_config(args):
    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.speckle import speckle_run_config

    o = {"run.noise": bool(args.noise), "run.seed": args.seed}
    if not args.paper_profile:
        o.update({"atmosphere.fractional_r0": [100.0], "atmosphere.altitude_m": [0.0],
                  "atmosphere.wind_speed_mps": [args.speed],
                  "atmosphere.wind_direction_deg": [args.direction]})
    for kv in args.set or []:
        k, v = kv.split("=", 1)
        o[k] = json.loads(v) if v[:1] in "[{" or v in ("true", "false") else (
            float(v) if any(c in v for c in ".e") else int(v) if v.lstrip("-").isdigit()
            else v)
    cfg = apply_overrides(SystemConfig(), o)
    return speckle_run_config(cfg, args.stages, args.duration, args.every, args.r0,
                              args.wind_scale)


def run(args) -> dict:
    from caosweep.engine.calibration import calibrate
    from caosweep.engine.loop import job_seeds, simulate
    from caosweep.engine.speckle import (
        lowpassed_atmosphere,
        make_speckle_observer,
        two_component_fit,
    )
    from caosweep.optics.atmosphere import make_atmosphere

    cfg = one_layer_config(args)
    cal = calibrate(cfg)
    obs = make_speckle_observer(cfg, args.max_lag)
    disturbance = None
    d_m = cfg.telescope.diameter_m / cfg.stage1.n_subap
    if args.lowpass:
        pupil = cal.pupil
        atm = make_atmosphere(cfg.atmosphere, pupil.n, pupil.pixel_m,
                              np.random.default_rng(job_seeds(cfg.run.seed)[0]))
        atm = lowpassed_atmosphere(atm, args.lowpass / (2.0 * d_m))
        buf = np.empty((pupil.n, pupil.n))
        disturbance = lambda t: atm.opd_m(t, out=buf)  # noqa: E731
    t0 = time.process_time()
    res = simulate(cfg, calibration=cal, observer=obs, disturbance=disturbance)
    cpu = time.process_time() - t0
    c = obs.result()
    v = cfg.atmosphere.wind_speed_mps[0] * cfg.atmosphere.wind_scale   # first layer
    fits = {k: two_component_fit(c.lag_s, c.correlation[k]) for k in c.correlation}
    return {"args": vars(args), "status": res.status, "wfe_nm": res.wfe_nm, "cpu_s": cpu,
            "v_mps": v, "D_over_v_s": cfg.telescope.diameter_m / v,
            "v_over_d_hz": v / d_m, "n_frames": c.n_frames,
            "frame_interval_s": c.frame_interval_s,
            "t_1e_s": c.decorrelation_time_s, "t_1e_pooled_s": c.decorrelation_time_pooled_s,
            "two_component": {k: {"fast_fraction": f.fast_fraction,
                                  "slow_time_s": f.slow_time_s,
                                  "fast_time_s": f.fast_time_s} for k, f in fits.items()},
            "A1_first_lags": [round(float(x), 3) for x in c.correlation["A1"][:60]],
            "A1_every_10": [round(float(x), 3) for x in c.correlation["A1"][::10]]}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=0.5, help="analysed time [s]")
    p.add_argument("--every", type=int, default=4, help="frame every N 4-kHz steps")
    p.add_argument("--max-lag", type=float, default=0.25, help="largest lag [s]")
    p.add_argument("--stages", type=int, default=1)
    p.add_argument("--speed", type=float, default=15.0, help="layer speed before x wind_scale")
    p.add_argument("--direction", type=float, default=38.0, help="wind direction [deg]")
    p.add_argument("--wind-scale", type=float, default=1.5)
    p.add_argument("--r0", type=float, default=0.157)
    p.add_argument("--lowpass", type=float, default=0.0,
                   help="screen low-pass at this fraction of the SH Nyquist 1/(2d) (0: off)")
    p.add_argument("--noise", action="store_true")
    p.add_argument("--paper-profile", action="store_true",
                   help="the paper's 9 layers instead of one (--speed/--direction ignored)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--set", action="append", help="extra KEY=VALUE override")
    args = p.parse_args()
    out = run(args)
    print(json.dumps(out, default=lambda x: None if isinstance(x, float) and math.isnan(x)
                     else x))


if __name__ == "__main__":
    main()
