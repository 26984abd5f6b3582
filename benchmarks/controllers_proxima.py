"""Issue 22: stage-2 controllers in the Proxima case (dichroic, I = 7.41, r0 = 0.157 m).

One batch (same turbulence step for step) of CAO jobs differing only in the stage-2
controller and its parameters; prints one JSON line per job (WFE, raw contrast in the
annuli A1-A3, at 40 mas) and writes them to the file given as first argument.
Usage: python benchmarks/controllers_proxima.py OUT.jsonl DURATION_S BURN_IN_S PRESET
PRESET "scan" (g1 = 0.6: integrator g2 = 0.4/0.6/0.8, notch, predictor orders 8/32) or
"gains" (integrator over (g1, g2), predictor and notch at g1 = 0.3/0.45) or "low"
(lower stage-1 gains) or "table:R0:MAGS" (integrator and predictor at each magnitude
of the comma-separated MAGS, r0 = R0) or "pair:SEED" (the A1-optimised integrator and the
best predictor with another seed) or "best:NAMES" (the named controllers of
integrator/predictive/lqg at their best settings) or "long" (predictor orders 16 and 64, integrator
0.3/0.6).  The predictor
trains on [0.02 s, burn-in - 0.02 s), so its statistics exclude the training.
"""

from __future__ import annotations

import json
import sys
import time

from caosweep.config import SystemConfig, apply_overrides
from caosweep.engine.loop import simulate_batch


def main() -> None:
    out, duration, burn = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    preset = sys.argv[4] if len(sys.argv) > 4 else "scan"
    base = {"beam.mode": "dichroic", "star.mag_I": 7.41, "atmosphere.r0_m": 0.157,
            "run.duration_s": duration, "run.burn_in_s": burn,
            "stage2.predictor_train_start_s": 0.02,
            "stage2.predictor_train_s": burn - 0.04}
    if preset == "scan":
        g = {"stage1.gain": 0.6}
        variants = [("integrator", {**g, "stage2.gain": g2}) for g2 in (0.4, 0.6, 0.8)]
        variants += [("integrator_notch", {**g, "stage2.gain": 0.6, "stage2.notch_gain": k,
                                           "stage2.notch_radius": 0.995}) for k in (0.01, 0.05)]
        variants += [("predictive", {**g, "stage2.gain": 0.6, "stage2.predictor_order": q})
                     for q in (8, 32)]
    elif preset.startswith("table:"):
        # other r0 and magnitudes (issue 22's table): integrator vs predictor at the same
        # gains, the individual WFE optima of the quick runs (docs/PAPER.md) per magnitude
        base["atmosphere.r0_m"] = float(preset.split(":")[1])
        mags = [float(m) for m in preset.split(":")[2].split(",")]
        gains = {3.0: (0.6, 0.9), 7.41: (0.3, 0.6), 10.0: (0.3, 0.3)}
        variants = [(name, {"star.mag_I": m, "stage1.gain": gains[m][0],
                            "stage2.gain": gains[m][1]})
                    for m in mags for name in ("integrator", "predictive")]
    elif preset.startswith("pair:"):
        # the A1-optimised integrator and the best predictor of the 0.5-s tables, other seed
        base["run.seed"] = int(preset.split(":")[1])
        variants = [("integrator", {"stage1.gain": 0.3, "stage2.gain": 0.6}),
                    ("predictive", {"stage1.gain": 0.3, "stage2.gain": 0.8,
                                    "stage2.predictor_order": 16})]
    elif preset == "long":
        # longer training (burn-in - 0.04 s) for more taps
        variants = [("integrator", {"stage1.gain": 0.3, "stage2.gain": 0.6})]
        variants += [("predictive", {"stage1.gain": 0.3, "stage2.gain": 0.8,
                                     "stage2.predictor_order": q}) for q in (16, 64)]
    elif preset.startswith("best:"):
        # the Proxima comparison: each named controller at its best settings of
        # the tables of docs/CONTROLLERS.md (integrator 0.3 / 0.6 optimised for A1)
        best = {"integrator": {"stage1.gain": 0.3, "stage2.gain": 0.6},
                "predictive": {"stage1.gain": 0.3, "stage2.gain": 0.8,
                               "stage2.predictor_order": 16},
                "lqg": {"stage1.gain": 0.3, "stage2.gain": 0.6}}
        variants = [(n, best[n]) for n in preset.split(":")[1].split(",")]
    elif preset == "low":
        variants = [("integrator", {"stage1.gain": g1, "stage2.gain": g2})
                    for g1, g2 in ((0.2, 0.8), (0.2, 0.6), (0.3, 0.6), (0.1, 0.8))]
        variants += [("predictive", {"stage1.gain": g1, "stage2.gain": 0.8,
                                     "stage2.predictor_order": q})
                     for g1, q in ((0.2, 16), (0.2, 32))]
    else:
        variants = [("integrator", {"stage1.gain": g1, "stage2.gain": g2})
                    for g1, g2 in ((0.6, 0.8), (0.45, 0.8), (0.3, 0.8), (0.45, 1.0))]
        variants += [("integrator_notch", {"stage1.gain": 0.45, "stage2.gain": 0.8})]
        variants += [("predictive", {"stage1.gain": g1, "stage2.gain": 0.8,
                                     "stage2.predictor_order": q})
                     for g1, q in ((0.45, 8), (0.45, 16), (0.3, 16))]
    cfgs = [apply_overrides(SystemConfig(), dict(base, **{"stage2.controller": n}, **o))
            for n, o in variants]
    t0 = time.perf_counter()
    results = simulate_batch(cfgs)
    wall = time.perf_counter() - t0
    with open(out, "w") as fh:
        for (name, o), r, cfg in zip(variants, results, cfgs):
            doc = {"controller": name, **o, "r0_m": cfg.atmosphere.r0_m,
                   "mag_I": cfg.star.mag_I, "duration_s": duration,
                   "burn_in_s": burn, "status": r.status, "message": r.message,
                   "wfe_nm": r.wfe_nm, "wfe_stage1_nm": r.wfe_stage1_nm,
                   "contrast_A1": r.annulus_mean_contrast.get("A1"),
                   "contrast_A2": r.annulus_mean_contrast.get("A2"),
                   "contrast_A3": r.annulus_mean_contrast.get("A3"),
                   "contrast_40mas": r.contrast_40mas, "n_psf": r.n_psf,
                   "batch_wall_s": wall}
            line = json.dumps(doc)
            fh.write(line + "\n")
            print(line, flush=True)


if __name__ == "__main__":
    main()
