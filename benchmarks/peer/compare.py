"""cao-sweep beside a peer code (OOPAO) on the same configuration (issue 16, part 1).

Runs one configuration in both codes -- stage 1 alone and/or the CAO -- and prints WFE per
stage, raw contrast at 1..15 lambda/D, photons per subaperture and frame and wall time per
simulated ms side by side; ``--json FILE`` also writes the numbers.  Needs the optional
``peer`` extra (``make peer`` installs it into its own venv, .venv-peer).

    python benchmarks/peer/compare.py --stages 1 2 --duration 0.5 --burn-in 0.1
    python benchmarks/peer/compare.py --set stage2.gain=0.25 --tiny      # development

``--tiny`` uses the reduced test geometry (72 px pupil, 12x12 SH, 6x6 pyramid).  The
configuration differences that remain between the two models are listed in
docs/VALIDATION.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1]))

SEPARATIONS = list(range(1, 16))
TINY = {"telescope.pupil_px": 72, "stage1.n_subap": 12, "stage1.n_act": 13,
        "stage1.n_modes": 100, "stage1.detector_px": 72, "stage2.n_subap": 6,
        "stage2.n_act": 7, "stage2.n_modes": 20, "stage2.detector_px": 72,
        "atmosphere.screen_px": 256}


def parse_value(v: str):
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v.lower(), v)


def config(args, stages: int):
    from caosweep.config import SystemConfig, apply_overrides

    over = dict(TINY) if args.tiny else {}
    over.update({"atmosphere.r0_m": args.r0, "star.mag_I": args.mag,
                 "beam.mode": "grey", "beam.split": args.split,
                 "stage1.gain": args.gain1, "stage2.gain": args.gain2,
                 "run.stages": stages, "run.duration_s": args.duration,
                 "run.burn_in_s": args.burn_in, "run.noise": not args.no_noise,
                 "run.seed": args.seed})
    for kv in args.set or []:
        k, v = kv.split("=", 1)
        over[k] = parse_value(v)
    return apply_overrides(SystemConfig(), over)


def at_separations(sep, contrast):
    return [float(np.interp(s, sep, contrast)) for s in SEPARATIONS]


def run_ours(cfg) -> dict:
    from caosweep.engine.loop import simulate

    res = simulate(cfg)
    if res.status != "ok":
        raise SystemExit(f"cao-sweep run {res.status}: {res.message}")
    n_ms = cfg.run.duration_s * 1e3
    return {"wfe_turbulence_nm": res.wfe_turbulence_nm, "wfe_stage1_nm": res.wfe_stage1_nm,
            "wfe_stage2_nm": res.wfe_stage2_nm,
            "contrast": at_separations(res.separation_lambda_d, res.contrast),
            "strehl": res.strehl,
            "stage1_photons_per_subap_frame": res.stage1_photons_per_subap_frame,
            "stage2_photons_per_subap_frame": res.stage2_photons_per_subap_frame
            if cfg.run.stages == 2 else float("nan"),
            "wall_ms_per_simulated_ms": res.loop_wall_s * 1e3 / n_ms}


def run_theirs(cfg, cache_dir: Path, seed: int, reconstructor: str,
               pyramid_edge_px: int | None = None) -> dict:
    from oopao_model import run_peer

    out = run_peer(cfg, cache_dir, noise=cfg.run.noise, seed=seed,
                   reconstructor=reconstructor, pyramid_edge_px=pyramid_edge_px)
    out["contrast"] = at_separations(out.pop("separation_lambda_d"), out["contrast"])
    return out


def table(label: str, ours: dict, theirs: dict) -> str:
    def f(v, fmt):
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt % v

    rows = [f"## {label}", "", "| quantity | cao-sweep | OOPAO | ours / theirs |",
            "|---|---|---|---|"]
    for key, name, fmt in (("wfe_turbulence_nm", "turbulence WFE [nm]", "%.1f"),
                           ("wfe_stage1_nm", "stage-1 WFE [nm]", "%.1f"),
                           ("wfe_stage2_nm", "CAO WFE [nm]", "%.1f"),
                           ("strehl", "Strehl at 760 nm", "%.3f"),
                           ("stage1_photons_per_subap_frame", "stage-1 photons/subap/frame",
                            "%.1f"),
                           ("stage2_photons_per_subap_frame", "stage-2 photons/subap/frame",
                            "%.1f"),
                           ("wall_ms_per_simulated_ms", "wall ms per simulated ms", "%.0f")):
        a, b = ours.get(key), theirs.get(key)
        ratio = a / b if a is not None and b and not math.isnan(a) and not math.isnan(b) \
            else float("nan")
        rows.append(f"| {name} | {f(a, fmt)} | {f(b, fmt)} | {f(ratio, '%.2f')} |")
    for s, a, b in zip(SEPARATIONS, ours["contrast"], theirs["contrast"]):
        rows.append(f"| contrast at {s} lambda/D | {a:.2e} | {b:.2e} | {a / b:.2f} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stages", type=int, nargs="+", default=[1, 2], choices=[1, 2])
    p.add_argument("--r0", type=float, default=0.157)
    p.add_argument("--mag", type=float, default=5.0)
    p.add_argument("--split", type=float, default=0.8)
    p.add_argument("--gain1", type=float, default=0.5)
    p.add_argument("--gain2", type=float, default=0.5)
    p.add_argument("--duration", type=float, default=0.5, help="simulated s incl. burn-in")
    p.add_argument("--burn-in", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-noise", action="store_true")
    p.add_argument("--tiny", action="store_true", help="reduced geometry (development)")
    p.add_argument("--set", action="append", help="KEY=VALUE configuration override")
    p.add_argument("--peer-reconstructor", choices=["controlled", "all"],
                   default="controlled",
                   help="peer: invert the controlled modes only (OOPAO practice) or all "
                        "KL modes keeping the controlled rows (ours)")
    p.add_argument("--peer-pyramid-edge", type=int, default=None,
                   help="peer: detector pixels of zero padding around the pyramid's pupil "
                        "images (OOPAO default: half the separation, 1 px, i.e. its FFT grid "
                        "M = 480); 20 gives M = 936, close to a continuous focal plane")
    p.add_argument("--only", choices=["ours", "theirs"], help="run one code only")
    p.add_argument("--cache", type=Path, default=HERE.parents[1] / ".cache" / "peer")
    p.add_argument("--json", type=Path, help="write the numbers to this file")
    args = p.parse_args(argv)
    doc = {"args": {k: (str(v) if isinstance(v, Path) else v)
                    for k, v in vars(args).items()}, "runs": {}}
    for stages in args.stages:
        cfg = config(args, stages)
        label = ("stage 1 alone" if stages == 1 else "CAO") + \
            f", r0 = {cfg.atmosphere.r0_m:g} m, I = {cfg.star.mag_I:g}, grey " \
            f"{cfg.beam.split:g}/{1 - cfg.beam.split:g}, gains {cfg.stage1.gain:g}" \
            f"/{cfg.stage2.gain:g}, {cfg.run.duration_s:g} s ({cfg.run.burn_in_s:g} s " \
            f"burn-in), noise {'on' if cfg.run.noise else 'off'}"
        print(f"# {label}", flush=True)
        ours = run_ours(cfg) if args.only != "theirs" else {}
        theirs = run_theirs(cfg, args.cache, args.seed, args.peer_reconstructor,
                            args.peer_pyramid_edge) if args.only != "ours" else {}
        doc["runs"][str(stages)] = {"label": label, "ours": ours, "theirs": theirs}
        if ours and theirs:
            print(table(label, ours, theirs), flush=True)
        else:
            print(json.dumps(ours or theirs, default=float), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
