"""Isolating runs for docs/VALIDATION.md (issue 16, the CAO gap left at 1-4 lambda/D): the
stage 2 of each code -- pyramid, DM2 and its influence functions, KL modes, reconstructor --
on the same frozen stage-1 residual screens of our loop, without temporal error, so that each
candidate cause is measured alone.  Needs the peer venv (``make .venv-peer/.installed``).

For each stage 2 ("ours": our calibration; "peer": OOPAO's pyramid at ``--edge`` (20: its
M = 936 grid), its Gaussian DM2, its KL basis and the all-mode reconstructor of
``oopao_model.build_stage``), and for the hybrids that swap the WFS between the two
DM2+modes sets (controlled-mode reconstructors, so that like is compared with like):

* **fitting**: the least-squares fit of the 200 DM2 mode surfaces (+ piston) to the screen;
  residual RMS [nm] and its perfect-coronagraph image (our science camera, 760 nm): the
  annulus mean at 1..8 lambda/D (no WFS involved: DM2 influence functions, coupling,
  valid actuators and modes);
* **modal gain and error** of the open-loop estimate ``e = R s(phi)`` against the true
  content ``t`` of the fit: ``gain = e.t / |t|^2`` (the optical gain of the pyramid at this
  residual, all modes together), ``error = |e - gain t| / |t|``;
* **static loop**: 20 integrator steps, gain 0.5, no delay, no noise, on the frozen screen;
  residual RMS and coronagraphic annulus mean at 1..8 lambda/D (fitting + aliasing +
  WFS non-linearity + reconstructor);
* **noise**: the reconstructed modal noise ``R (s_noisy - s)`` around the converged static
  residual at our photon count and read noise (``--noise-draws`` draws): its RMS per frame
  [nm] and the annulus mean of its coronagraphic image (the noise each code injects per
  frame; the loop's temporal filter is the same in both codes).

    .venv-peer/bin/python benchmarks/peer/static_stage2.py [--screens 4] [--edge 20]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1]))

SEPARATIONS = (1, 2, 3, 4, 5, 6, 7, 8)
N_ITER = 20
GAIN = 0.5


@dataclass
class Side:
    """One stage 2: ``measure(opd (n, n) [m], noisy) -> signal``, ``R`` (n_modes, n_signal)
    reconstructor in metres of mode RMS, ``surfaces`` (n_pupil_px, n_modes) DM2 surfaces
    of the modes [m per m]."""

    name: str
    measure: Callable
    R: np.ndarray
    surfaces: np.ndarray


def annulus_means(cam, opd2d, psf_peak=1.0):
    """Annulus mean of the perfect-coronagraph image of ``opd2d`` at SEPARATIONS, in units
    of the diffraction-limited peak (0.5-lambda/D annuli, our ``contrast_curve``)."""
    from caosweep.optics.science import contrast_curve

    _, coro = cam.images(opd2d)
    sep, _, mean = contrast_curve(coro, psf_peak, cam.radius_lambda_d, 0.5, 10.0)
    return np.array([np.interp(s, sep, mean) for s in SEPARATIONS])


def interaction(measure, surfaces, mask, amp_m):
    """Noise-free push-pull interaction matrix of the mode surfaces (signal per metre)."""
    n = mask.shape[0]
    cols = []
    for i in range(surfaces.shape[1]):
        m = np.zeros((n, n))
        m[mask] = amp_m * surfaces[:, i]
        cols.append((measure(m, False) - measure(-m, False)) / (2 * amp_m))
    return np.column_stack(cols)


def evaluate(side: Side, screens2d, mask, cam, noise_draws: int) -> dict:
    surf1 = np.column_stack([np.ones(mask.sum()), side.surfaces])
    n = mask.shape[0]
    out = {k: [] for k in ("fit_nm", "fit_mean", "gain", "error", "loop_nm", "loop_mean",
                           "noise_nm", "noise_mean", "gain_bands")}
    bands = ((0, 10), (10, 50), (50, 100), (100, side.R.shape[0]))
    for phi in screens2d:
        co = np.linalg.lstsq(surf1, phi[mask], rcond=None)[0]
        t = co[1:]
        fit = np.zeros((n, n))
        fit[mask] = phi[mask] - surf1 @ co
        out["fit_nm"].append(fit[mask].std() * 1e9)
        out["fit_mean"].append(annulus_means(cam, fit))
        e = side.R @ side.measure(phi, False)
        g = e @ t / (t @ t)
        out["gain"].append(g)
        out["error"].append(np.linalg.norm(e - g * t) / np.linalg.norm(t))
        out["gain_bands"].append([e[a:b] @ t[a:b] / (t[a:b] @ t[a:b]) for a, b in bands])
        c = np.zeros(side.R.shape[0])
        res = phi.copy()
        for _ in range(N_ITER):
            c = c - GAIN * (side.R @ side.measure(res, False))
            res = phi.copy()
            res[mask] += side.surfaces @ c
        out["loop_nm"].append(res[mask].std() * 1e9)
        out["loop_mean"].append(annulus_means(cam, res))
        s0 = side.measure(res, False)
        nv, nm = [], []
        for _ in range(noise_draws):
            en = side.R @ (side.measure(res, True) - s0)
            m = np.zeros((n, n))
            m[mask] = side.surfaces @ en
            nv.append(m[mask].std() ** 2)
            nm.append(annulus_means(cam, m))
        out["noise_nm"].append(np.sqrt(np.mean(nv)) * 1e9)
        out["noise_mean"].append(np.mean(nm, axis=0))
    return {k: np.mean(np.asarray(v, dtype=float), axis=0).tolist() for k, v in out.items()}


def print_table(results: dict) -> None:
    names = list(results)
    print("\n| quantity | " + " | ".join(names) + " |\n|---|" + "---|" * len(names))
    for key, fmt in (("fit_nm", ".1f"), ("gain", ".3f"), ("error", ".3f"),
                     ("loop_nm", ".1f"), ("noise_nm", ".2f")):
        print(f"| {key} | " + " | ".join(format(results[k][key], fmt) for k in names) + " |")
    for i, lab in enumerate(("1-10", "11-50", "51-100", "101-200")):
        print(f"| gain, modes {lab} | " +
              " | ".join(f"{results[k]['gain_bands'][i]:.3f}" for k in names) + " |")
    for key in ("fit_mean", "loop_mean", "noise_mean"):
        for j, s in enumerate(SEPARATIONS):
            print(f"| {key} at {s} lambda/D | " +
                  " | ".join(f"{results[k][key][j]:.2e}" for k in names) + " |")
    sys.stdout.flush()


def main(argv=None) -> int:
    import oopao_model as om

    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.calibration import PUSH_PULL_RAD, calibrate
    from caosweep.engine.optical_gains import collect_stage1_residuals
    from caosweep.optics.photometry import photons_per_subap_frame
    from caosweep.optics.science import make_science_camera

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--screens", type=int, default=4)
    p.add_argument("--noise-draws", type=int, default=20)
    p.add_argument("--edge", type=int, default=20, help="peer pyramid edge [detector px]")
    p.add_argument("--hybrids", action="store_true", help="also swap the WFS")
    p.add_argument("--no-peer", action="store_true", help="our stage 2 only")
    p.add_argument("--ours-fft", default="",
                   help="comma list of FFT grids M: our pyramid on that grid as extra sides "
                        "(its own interaction matrix and controlled-mode reconstructor)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    cfg = apply_overrides(SystemConfig(), {"star.mag_I": 5.0, "run.burn_in_s": 0.05})
    cal = calibrate(cfg)
    pupil, s2 = cal.pupil, cal.stage2
    mask, n = pupil.mask, pupil.n
    ph2 = photons_per_subap_frame(cfg, 2)
    ron = cfg.stage2.ron_e
    lam = s2.wavelength_m
    amp_m = PUSH_PULL_RAD * lam / (2 * np.pi)
    cam = make_science_camera(pupil, cfg.science.wavelength_m,
                              cfg.science.sampling_px_per_lambda_d, cfg.science.field_lambda_d)
    screens = collect_stage1_residuals(cfg, args.screens, 0.01, cal)
    screens2d = []
    for s in screens:
        m = np.zeros((n, n))
        m[mask] = s
        screens2d.append(m)
    print(f"{len(screens)} stage-1 residual screens of our loop, "
          f"{screens.std(axis=1).mean() * 1e9:.1f} nm RMS; stage-2 photons {ph2:.1f}/subap/"
          f"frame, RON {ron} e-  ({time.perf_counter() - t0:.0f} s)", flush=True)
    rng = np.random.default_rng(7)

    def ours_measure(opd2d, noisy, wfs=s2.wfs):
        return wfs.measure(opd2d[mask], ph2, rng if noisy else None, ron if noisy else 0.0)

    ours_surf = np.column_stack([s2.dm.surface_m(s2.basis.commands[:, i])
                                 for i in range(s2.basis.n_modes)])
    sides = [Side("ours", ours_measure, s2.reconstructor, ours_surf)]
    for m_fft in [int(v) for v in args.ours_fft.split(",") if v]:
        from caosweep.optics.pyramid import make_pyramid

        wfs = make_pyramid(pupil, cfg.stage2.n_subap, lam, gap_px=cfg.stage2.pyramid.gap_px,
                           min_illumination=cfg.stage2.min_illumination, fft_px=m_fft)

        def meas(opd2d, noisy, wfs=wfs):
            return ours_measure(opd2d, noisy, wfs)

        D = interaction(meas, ours_surf, mask, amp_m)
        if not sides[1:]:
            sides.append(Side("ours, controlled-mode R", ours_measure,
                              np.linalg.pinv(s2.interaction, rcond=1e-3), ours_surf))
        sides.append(Side(f"ours M = {m_fft}, controlled-mode R", meas,
                          np.linalg.pinv(D, rcond=1e-3), ours_surf))
    if args.no_peer:
        return finish(sides, screens2d, mask, cam, args, t0)
    peer = om.build_stage(cfg, 2, pupil, HERE.parents[1] / ".cache" / "peer", PUSH_PULL_RAD,
                          ph2, "all", args.edge)
    print(f"peer stage 2 built ({time.perf_counter() - t0:.0f} s): {peer.dm.nValidAct} "
          f"valid actuators (ours {s2.dm.n_valid}), {peer.wfs.nSignal} signals "
          f"(ours {s2.wfs.n_meas}), {peer.photons_per_subap_frame:.1f} photons/subap/frame",
          flush=True)

    peer_measure, peer_surf = peer.measure_fn(ron), peer.mode_surfaces(mask)
    sides.append(Side("peer", peer_measure, peer.reconstructor, peer_surf))
    if args.hybrids:
        D_op = interaction(peer_measure, ours_surf, mask, amp_m)
        D_po = interaction(ours_measure, peer_surf, mask, amp_m)
        D_pp = peer.interaction_all[:, :peer.m2c.shape[1]]
        sides += [Side("ours, controlled-mode R", ours_measure,
                       np.linalg.pinv(s2.interaction, rcond=1e-3), ours_surf)] \
            if not args.ours_fft else []
        sides += [Side("peer, controlled-mode R", peer_measure,
                       np.linalg.pinv(D_pp, rcond=1e-3), peer_surf),
                  Side("peer WFS + our DM2/modes", peer_measure,
                       np.linalg.pinv(D_op, rcond=1e-3), ours_surf),
                  Side("our WFS + peer DM2/modes", ours_measure,
                       np.linalg.pinv(D_po, rcond=1e-3), peer_surf)]
        print(f"hybrid interaction matrices ({time.perf_counter() - t0:.0f} s)", flush=True)
    return finish(sides, screens2d, mask, cam, args, t0)


def finish(sides, screens2d, mask, cam, args, t0) -> int:
    results = {}
    for side in sides:
        results[side.name] = evaluate(side, screens2d, mask, cam, args.noise_draws)
        print(f"{side.name}: {json.dumps(results[side.name], default=float)}"
              f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    print_table(results)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
