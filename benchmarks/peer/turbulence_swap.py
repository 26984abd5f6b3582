"""Isolating run for docs/VALIDATION.md (issue 16, the CAO gap): our whole CAO loop run on the
*peer's* turbulence, and the small-scale statistics of both codes' turbulence against theory.

``replay_stage2.py`` showed that the two stage 2s agree when they are fed the same stage-1
residual series; what is left upstream is the turbulence (different generators) and stage 1.
This script replaces our atmosphere by OOPAO's (``oopao_model.build_atmosphere``, the same
object, seed and update sequence ``run_peer`` uses: ``atm.update()`` then the source's OPD
once per 4-kHz step) through the ``disturbance`` hook of our loop, and runs our CAO on it
(our stage 1, our stage 2, our science camera): with the peer's turbulence and our optics.
Its WFE and contrast are to be set beside the peer's own runs of the same seeds and beside
ours on our turbulence.

``--structure`` also samples the OPD of both atmospheres at ``--samples`` times and prints
the phase structure function ``D(r) = <(phi(x + r) - phi(x))^2>`` along rows and columns
inside the pupil at lags of 1-24 pupil pixels (3.7 cm - 0.89 m), as a ratio to the von
Karman theory (Conan et al. 1995; Kolmogorov ``6.88 (r / r0)^(5/3)`` at small r; r0 at
550 nm, L0 = 25 m), OPD at 550 nm.

    .venv-peer/bin/python benchmarks/peer/turbulence_swap.py --seed 1 --duration 0.45 \
        --json swap-s1.json [--structure]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1]))

LAGS_PX = (1, 2, 3, 6, 12, 24)


class PeerTurbulence:
    """``disturbance(t)`` of our loop: OOPAO's atmosphere advanced by one step per call
    (the loop calls it once per step, in order), its OPD [m] on the (n, n) pupil grid."""

    def __init__(self, cfg, mask, seed):
        import oopao_model as om
        from OOPAO.Telescope import Telescope

        tel = cfg.telescope
        with om.quiet():
            self.tel = Telescope(resolution=mask.shape[0], diameter=tel.diameter_m,
                                 samplingTime=cfg.step_s,
                                 centralObstruction=tel.obstruction_m / tel.diameter_m)
            self.tel.pupil = mask.astype(float)
        self.atm, self.src = om.build_atmosphere(cfg, self.tel, seed)
        self.calls = 0

    def __call__(self, t_s):
        self.atm.update()
        self.src ** self.atm
        self.calls += 1
        return np.asarray(self.src.OPD_no_pupil, dtype=np.float64)


def structure_function(maps, mask, lags=LAGS_PX):
    """Mean squared OPD difference [m^2] at each lag (pixels) along rows and columns over
    pixel pairs both inside ``mask``, averaged over ``maps``."""
    out = []
    for d in lags:
        acc = cnt = 0.0
        for m in maps:
            for a, b, ma, mb in ((m[:, d:], m[:, :-d], mask[:, d:], mask[:, :-d]),
                                 (m[d:, :], m[:-d, :], mask[d:, :], mask[:-d, :])):
                w = ma & mb
                acc += float(np.sum((a[w] - b[w]) ** 2))
                cnt += float(w.sum())
        out.append(acc / cnt)
    return np.array(out)


def fitting_nm(maps, mask, influence):
    """RMS [nm] (piston removed) of what a DM's influence functions (sparse, pupil pixels x
    actuators) cannot fit, least squares with piston, averaged in variance over ``maps``:
    the part of the turbulence beyond the DM's reach (its fitting error)."""
    import scipy.sparse as sp

    a = sp.hstack([sp.csr_matrix(np.ones((int(mask.sum()), 1))), influence]).tocsr()
    ata = (a.T @ a).toarray()
    v = []
    for m in maps:
        x = m[mask]
        co = np.linalg.lstsq(ata, a.T @ x, rcond=1e-10)[0]
        r = x - a @ co
        v.append(r.var())
    return float(np.sqrt(np.mean(v)) * 1e9)


def theory_structure_m2(r_m, r0_m, L0_m, wavelength_m=550e-9):
    """von Karman phase structure function as OPD [m^2] at ``wavelength_m`` (r0 there):
    (``caosweep.optics.atmosphere.structure_function_von_karman``, Conan et al. 1995)."""
    from caosweep.optics.atmosphere import structure_function_von_karman

    d = structure_function_von_karman(np.asarray(r_m, float), r0_m, L0_m)
    return d * (wavelength_m / (2 * np.pi)) ** 2


def main(argv=None) -> int:
    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.calibration import calibrate
    from caosweep.engine.loop import simulate

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--duration", type=float, default=0.45)
    p.add_argument("--burn-in", type=float, default=0.05)
    p.add_argument("--psf-every", type=int, default=4)
    p.add_argument("--stages", type=int, default=2)
    p.add_argument("--structure", action="store_true")
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    cfg = apply_overrides(SystemConfig(), {
        "star.mag_I": 5.0, "atmosphere.r0_m": 0.157, "beam.mode": "grey", "beam.split": 0.8,
        "stage1.gain": 0.5, "stage2.gain": 0.5, "run.stages": args.stages,
        "run.duration_s": args.duration or 0.1, "run.burn_in_s": args.burn_in,
        "run.seed": args.seed, "science.psf_every_steps": args.psf_every})
    cal = calibrate(cfg)
    mask = cal.pupil.mask
    out = {"args": {k: str(v) for k, v in vars(args).items()}}
    if args.structure:
        from caosweep.engine.lockstep import job_seeds, screens_cache_dir
        from caosweep.engine.screens import cached_atmosphere

        peer = PeerTurbulence(cfg, mask, args.seed)
        every = 40                                   # 10 ms apart
        maps_p = []
        for k in range(args.samples * every):
            m = peer(k * cfg.step_s)
            if k % every == every - 1:
                maps_p.append(m)
        pupil = cal.pupil
        atm = cached_atmosphere(cfg.atmosphere, pupil.n, pupil.pixel_m,
                                job_seeds(args.seed)[0], screens_cache_dir(None))
        win = atm.pupil_window(mask)
        maps_o = []
        for k in range(args.samples):
            m = np.zeros(mask.shape)
            m[mask] = win.opd_m((k + 1) * every * cfg.step_s)
            maps_o.append(m)
        r = np.array(LAGS_PX) * pupil.pixel_m
        th = theory_structure_m2(r, cfg.atmosphere.r0_m, cfg.atmosphere.L0_m)
        so, sp = structure_function(maps_o, mask), structure_function(maps_p, mask)
        print("| lag [px] | lag [m] | theory D(r) [nm^2] | ours / theory | peer / theory |")
        print("|---|---|---|---|---|")
        for i, d in enumerate(LAGS_PX):
            print(f"| {d} | {r[i]:.3f} | {th[i] * 1e18:.0f} | {so[i] / th[i]:.3f} | "
                  f"{sp[i] / th[i]:.3f} |")
        out["structure"] = {"lags_px": list(LAGS_PX), "theory_m2": th.tolist(),
                            "ours_m2": so.tolist(), "peer_m2": sp.tolist()}
        for name, st in (("DM2 (19x19)", cal.stage2), ("DM1 (37x37)", cal.stage1)):
            fo = fitting_nm(maps_o, mask, st.dm.influence)
            fp = fitting_nm(maps_p, mask, st.dm.influence)
            print(f"fitting error of {name} on the raw turbulence: ours {fo:.1f} nm, peer "
                  f"{fp:.1f} nm (peer / ours {fp / fo:.3f})", flush=True)
            out[f"fitting_{name[:3]}"] = {"ours_nm": fo, "peer_nm": fp}
        print(f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if args.duration > 0:
        peer = PeerTurbulence(cfg, mask, args.seed)
        res = simulate(cfg, calibration=cal, disturbance=peer)
        if res.status != "ok":
            raise SystemExit(f"run {res.status}: {res.message}")
        sep = np.asarray(res.separation_lambda_d)
        row = {"wfe_turbulence_nm": res.wfe_turbulence_nm, "wfe_stage1_nm": res.wfe_stage1_nm,
               "wfe_stage2_nm": res.wfe_stage2_nm, "strehl": res.strehl,
               "contrast": [float(np.interp(s, sep, res.contrast)) for s in range(1, 16)],
               "contrast_mean": [float(np.interp(s, sep, res.contrast_mean))
                                 for s in range(1, 16)],
               "turbulence": "OOPAO", "steps": peer.calls}
        print(json.dumps(row), flush=True)
        out["runs"] = {str(args.stages): {"label": "ours on the peer's turbulence",
                                          "ours": row, "theirs": {}}}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
