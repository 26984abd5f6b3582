"""Isolating run for docs/VALIDATION.md (issue 16, the CAO gap left at 1-4 lambda/D): both
codes' stage 2 closed on the *same* stage-1 residual time series.

Our stage-1 loop (I = 5, r0 = 0.157 m, grey 80/20, gain 0.5) is run once and its residual
``r1_k`` recorded at every 4-kHz step after its burn-in.  That series is then fed to each
stage 2 in one re-implemented loop (the timing of ``oopao_model.run_peer``:
``r2_k = r1_k + DM2_k``, the pyramid measures ``r2_k``, integrator gain 0.5, the command
acts two steps later; science images at 760 nm every ``science.psf_every_steps`` steps after
the stage-2 burn-in).  Turbulence, stage 1, loop code and science camera are then common to
both, and the only difference left is the stage 2 itself (pyramid model, DM2 influence
functions and valid actuators, KL basis, reconstructor, detector noise).  The two runs are
paired (same input), so their difference is not the scatter between turbulence draws.

Stage 2s (``static_stage2.Side``): ours; the peer's (OOPAO pyramid with ``--edge`` px of
padding, M = 936 for 20; its DM2 and KL basis; all-mode reconstructor); with ``--hybrids``
also the WFS swapped between the two DM2+modes sets (controlled-mode reconstructors).

    .venv-peer/bin/python benchmarks/peer/replay_stage2.py --duration 0.2 --json out.json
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

SEPARATIONS = list(range(1, 16))


class R1Recorder:
    """Observer of our loop (``stage1_residual`` hook): the stage-1 residual of every step
    after the burn-in, float32 [m] over the pupil pixels."""

    def __init__(self):
        self.frames = []

    def stage1_residual(self, k, r1):
        self.frames.append(r1.astype(np.float32))


def record_peer_stage1(cfg, pupil, duration_s, burn_s, seed):
    """The peer's stage 1 (OOPAO's SH, DM1, KL basis, all-mode reconstructor; the loop of
    ``oopao_model.run_peer``) on OOPAO's turbulence of ``seed``: its residual at every
    4-kHz step after ``burn_s`` (float32 [m] over the pupil pixels) and its WFE [nm]."""
    import oopao_model as om
    from OOPAO.Telescope import Telescope

    from caosweep.engine.calibration import PUSH_PULL_RAD
    from caosweep.optics.photometry import photons_per_subap_frame

    mask, n = pupil.mask, pupil.n
    tel = cfg.telescope
    with om.quiet():
        atm_tel = Telescope(resolution=n, diameter=tel.diameter_m, samplingTime=cfg.step_s,
                            centralObstruction=tel.obstruction_m / tel.diameter_m)
        atm_tel.pupil = mask.astype(float)
    atm, atm_src = om.build_atmosphere(cfg, atm_tel, seed)
    s1 = om.build_stage(cfg, 1, pupil, HERE.parents[1] / ".cache" / "peer", PUSH_PULL_RAD,
                        photons_per_subap_frame(cfg, 1), "all")
    s1.set_noise(cfg.run.noise, cfg.stage1.ron_e)
    n_sub = cfg.rate_ratio
    n_steps = int(round((burn_s + duration_s) / cfg.step_s))
    burn = int(round(burn_s / cfg.step_s))
    ctl1 = om.DelayedIntegrator(s1.m2c.shape[1], cfg.stage1.gain, cfg.stage1.delay_frames)
    dm1 = np.zeros((n, n))
    acc = np.zeros((n, n))
    frames, w0, w1 = [], [], []
    for k in range(n_steps):
        atm.update()
        atm_src ** atm
        r1 = np.asarray(atm_src.OPD_no_pupil, dtype=np.float64) + dm1
        if k >= burn:
            frames.append(r1[mask].astype(np.float32))
            w0.append(np.asarray(atm_src.OPD_no_pupil)[mask].std())
            w1.append(r1[mask].std())
        acc += r1
        if k % n_sub == n_sub - 1:
            u1 = ctl1.step(s1.reconstructor @ om._measure(s1.src, s1.tel, s1.wfs, acc / n_sub))
            dm1 = s1.surf.surface(s1.m2c @ u1)
            acc[:] = 0.0
    return np.array(frames), float(np.sqrt(np.mean(np.square(w0))) * 1e9), \
        float(np.sqrt(np.mean(np.square(w1))) * 1e9)


def record_stage1(cfg, calibration, duration_s, burn_s, disturbance=None):
    from caosweep.config import apply_overrides
    from caosweep.engine.lockstep import run_lockstep

    run_cfg = apply_overrides(cfg, {"run.stages": 1, "run.duration_s": burn_s + duration_s,
                                    "run.burn_in_s": burn_s,
                                    "science.psf_every_steps": 100000,
                                    "run.fidelity": "physical"})
    rec = R1Recorder()
    res = run_lockstep([run_cfg], calibrations=[calibration], observers=[rec],
                       disturbance=disturbance)[0]
    if res.status != "ok":
        raise RuntimeError(f"stage-1 run: {res.status}")
    return np.array(rec.frames), res


def replay(side, r1, mask, cam, cfg, burn_steps, noisy=True):
    """Stage 2 of ``side`` closed on the recorded ``r1`` series; returns WFE [nm] of r1 and
    r2 after the burn-in, contrast (std and mean in 0.5-lambda/D annuli over the peak of
    the long-exposure PSF) at 1..15 lambda/D, and the long-exposure images."""
    from oopao_model import DelayedIntegrator

    from caosweep.optics.science import contrast_curve

    n = mask.shape[0]
    st = cfg.stage2
    ctl = DelayedIntegrator(side.R.shape[0], st.gain, st.delay_frames)
    dm2 = np.zeros(mask.sum())
    r2 = np.zeros((n, n))
    w1, w2 = [], []
    psf_sum = coro_sum = None
    n_psf = 0
    every = cfg.science.psf_every_steps
    for k in range(r1.shape[0]):
        r2[mask] = r1[k] + dm2
        if k >= burn_steps:
            w1.append(r1[k].std())
            w2.append(r2[mask].std())
        u = ctl.step(side.R @ side.measure(r2, noisy))
        if k >= burn_steps and (k + 1) % every == 0:
            psf, coro = cam.images(r2)
            psf_sum = psf.copy() if psf_sum is None else psf_sum + psf
            coro_sum = coro.copy() if coro_sum is None else coro_sum + coro
            n_psf += 1
        dm2 = side.surfaces @ u
    psf, coro = psf_sum / n_psf, coro_sum / n_psf
    sep, c_std, c_mean = contrast_curve(coro, psf.max(), cam.radius_lambda_d,
                                        cfg.science.annulus_width_lambda_d,
                                        cfg.science.field_lambda_d)
    return {"wfe_stage1_nm": float(np.sqrt(np.mean(np.square(w1))) * 1e9),
            "wfe_stage2_nm": float(np.sqrt(np.mean(np.square(w2))) * 1e9),
            "strehl": float(psf.max()), "n_psf": n_psf,
            "contrast": [float(np.interp(s, sep, c_std)) for s in SEPARATIONS],
            "contrast_mean": [float(np.interp(s, sep, c_mean)) for s in SEPARATIONS]}, \
        psf, coro


def main(argv=None) -> int:
    import oopao_model as om
    from static_stage2 import Side, interaction

    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.calibration import PUSH_PULL_RAD, calibrate
    from caosweep.optics.photometry import photons_per_subap_frame
    from caosweep.optics.science import make_science_camera

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=0.2, help="stage-2 replay [s]")
    p.add_argument("--burn-in", type=float, default=0.05, help="stage-1 burn-in [s]")
    p.add_argument("--burn-in2", type=float, default=0.02,
                   help="stage-2 burn-in inside the replay [s]")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--edge", type=int, default=20)
    p.add_argument("--no-noise", action="store_true")
    p.add_argument("--stage1", choices=["ours", "ours-peer-turbulence", "peer"],
                   default="ours", help="the recorded stage-1 series: our stage 1 on our "
                   "turbulence, our stage 1 on OOPAO's turbulence (turbulence_swap."
                   "PeerTurbulence), or the peer's stage 1 on OOPAO's turbulence")
    p.add_argument("--sides", default="ours,peer",
                   help="comma list of: ours, peer, ours-ctrl, peer-ctrl, peerwfs-ourdm, "
                        "ourwfs-peerdm, ours-m<M> (our pyramid on the FFT grid M, "
                        "controlled-mode reconstructor)")
    p.add_argument("--images", type=Path, help="write the long-exposure images (.npz)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    cfg = apply_overrides(SystemConfig(), {"star.mag_I": 5.0, "run.seed": args.seed,
                                           "run.noise": not args.no_noise})
    cal = calibrate(cfg)
    pupil, s2 = cal.pupil, cal.stage2
    mask = pupil.mask
    ph2 = photons_per_subap_frame(cfg, 2)
    ron = cfg.stage2.ron_e
    amp_m = PUSH_PULL_RAD * s2.wavelength_m / (2 * np.pi)
    cam = make_science_camera(pupil, cfg.science.wavelength_m,
                              cfg.science.sampling_px_per_lambda_d, cfg.science.field_lambda_d)
    if args.stage1 == "peer":
        r1, wfe0, wfe1 = record_peer_stage1(cfg, pupil, args.duration, args.burn_in,
                                            args.seed)
    else:
        dist = None
        if args.stage1 == "ours-peer-turbulence":
            from turbulence_swap import PeerTurbulence
            dist = PeerTurbulence(cfg, mask, args.seed)
        r1, res1 = record_stage1(cfg, cal, args.duration, args.burn_in, dist)
        wfe0, wfe1 = res1.wfe_turbulence_nm, res1.wfe_stage1_nm
    print(f"stage-1 series ({args.stage1}): {r1.shape[0]} steps, stage-1 WFE {wfe1:.1f} nm, "
          f"turbulence {wfe0:.0f} nm ({time.perf_counter() - t0:.0f} s)", flush=True)
    rng = np.random.default_rng(args.seed + 100)

    def ours_measure(opd2d, noisy):
        return s2.wfs.measure(opd2d[mask], ph2, rng if noisy else None, ron if noisy else 0.0)

    ours_surf = np.column_stack([s2.dm.surface_m(s2.basis.commands[:, i])
                                 for i in range(s2.basis.n_modes)])
    wanted = args.sides.split(",")
    sides = {}
    if "ours" in wanted:
        sides["ours"] = Side("ours", ours_measure, s2.reconstructor, ours_surf)
    if "ours-ctrl" in wanted:
        sides["ours-ctrl"] = Side("ours-ctrl", ours_measure,
                                  np.linalg.pinv(s2.interaction, rcond=1e-3), ours_surf)
    for w in wanted:
        if w.startswith("ours-m"):                # our pyramid on the FFT grid M
            from caosweep.optics.pyramid import make_pyramid

            wfs = make_pyramid(pupil, cfg.stage2.n_subap, s2.wavelength_m,
                               gap_px=cfg.stage2.pyramid.gap_px,
                               min_illumination=cfg.stage2.min_illumination,
                               fft_px=int(w[6:]))

            def meas(opd2d, noisy, wfs=wfs):
                return wfs.measure(opd2d[mask], ph2, rng if noisy else None,
                                   ron if noisy else 0.0)

            D = interaction(meas, ours_surf, mask, amp_m)
            sides[w] = Side(w, meas, np.linalg.pinv(D, rcond=1e-3), ours_surf)
    if any(w.startswith("peer") or w.endswith("peerdm") for w in wanted):
        np.random.seed(args.seed + 200)          # OOPAO's detector noise uses numpy's global
        peer = om.build_stage(cfg, 2, pupil, HERE.parents[1] / ".cache" / "peer",
                              PUSH_PULL_RAD, ph2, "all", args.edge)
        peer_measure, peer_surf = peer.measure_fn(ron), peer.mode_surfaces(mask)
        print(f"peer stage 2 ({time.perf_counter() - t0:.0f} s): {peer.dm.nValidAct} valid "
              f"actuators (ours {s2.dm.n_valid}), {peer.wfs.nSignal} signals (ours "
              f"{s2.wfs.n_meas}), {peer.photons_per_subap_frame:.1f} photons/subap/frame "
              f"(ours {ph2:.1f})", flush=True)
        if "peer" in wanted:
            sides["peer"] = Side("peer", peer_measure, peer.reconstructor, peer_surf)
        if "peer-ctrl" in wanted:
            D = peer.interaction_all[:, :peer.m2c.shape[1]]
            sides["peer-ctrl"] = Side("peer-ctrl", peer_measure,
                                      np.linalg.pinv(D, rcond=1e-3), peer_surf)
        if "peerwfs-ourdm" in wanted:
            D = interaction(peer_measure, ours_surf, mask, amp_m)
            sides["peerwfs-ourdm"] = Side("peerwfs-ourdm", peer_measure,
                                          np.linalg.pinv(D, rcond=1e-3), ours_surf)
        if "ourwfs-peerdm" in wanted:
            D = interaction(ours_measure, peer_surf, mask, amp_m)
            sides["ourwfs-peerdm"] = Side("ourwfs-peerdm", ours_measure,
                                          np.linalg.pinv(D, rcond=1e-3), peer_surf)
    burn2 = int(round(args.burn_in2 / cfg.step_s))
    out, images = {"args": {k: str(v) for k, v in vars(args).items()},
                   "wfe_turbulence_nm": wfe0, "wfe_stage1_series_nm": wfe1}, {}
    for name, side in sides.items():
        t1 = time.perf_counter()
        r, psf, coro = replay(side, r1, mask, cam, cfg, burn2, not args.no_noise)
        r["wall_s"] = time.perf_counter() - t1
        out[name] = r
        images[f"{name}_psf"], images[f"{name}_coro"] = psf, coro
        print(f"{name}: stage 1 {r['wfe_stage1_nm']:.1f} nm, CAO {r['wfe_stage2_nm']:.1f} nm,"
              f" Strehl {r['strehl']:.3f}, {r['wall_s']:.0f} s", flush=True)
        print("  contrast (std) " + " ".join(f"{c:.2e}" for c in r["contrast"]), flush=True)
        print("  contrast (mean) " + " ".join(f"{c:.2e}" for c in r["contrast_mean"]),
              flush=True)
    names = [k for k in sides]
    if len(names) > 1:
        a = names[0]
        for b in names[1:]:
            w = out[a]["wfe_stage2_nm"] / out[b]["wfe_stage2_nm"]
            print(f"ratio {a} / {b}: CAO WFE {w:.3f}")
            print("  std  " + " ".join(f"{x / y:.2f}" for x, y in
                                       zip(out[a]["contrast"], out[b]["contrast"])))
            print("  mean " + " ".join(f"{x / y:.2f}" for x, y in
                                       zip(out[a]["contrast_mean"], out[b]["contrast_mean"])))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    if args.images:
        np.savez_compressed(args.images, radius_lambda_d=cam.radius_lambda_d, **images)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
