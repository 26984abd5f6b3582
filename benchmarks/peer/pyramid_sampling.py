"""Isolating run for docs/VALIDATION.md: what the pyramid's focal-plane sampling does to the
stage-2 modal estimate at the real operating point (cao-sweep only; no peer code needed).

OOPAO computes the unmodulated pyramid on the smallest FFT grid that holds the four pupil
images, M = 4 c = 2 n + 2 gap (480 px for our 216 px pupil and 24 px gap); cao-sweep uses the
continuous focal plane (M -> infinity, docs/physics/pyramid.md).  This script builds our
pyramid both ways on the same pupil, DM and KL modes, and reconstructs stage-1 residual
screens of our loop (I = 5, r0 = 0.157 m, grey 80/20) with each.  For every screen ``phi``
the true modal content ``t`` is the least-squares fit of the DM2 modes (plus piston) to
``phi``, the estimate is ``e = R s(phi)``, and

    gain = e . t / |t|^2,        error = |e - gain t| / |t|

(the part of the estimate that is not a scaled copy of the truth: aliasing of the
uncorrectable residual and non-linear cross-talk; the loop integrates it like noise).

    python benchmarks/peer/pyramid_sampling.py [--tiny]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def modal_gain_and_error(R, wfs, surfaces, screens, pupil):
    gains, errors = [], []
    for phi in screens:
        t = np.linalg.lstsq(surfaces, phi, rcond=None)[0][1:]        # drop piston
        e = R @ wfs.measure(phi, 1.0)
        g = e @ t / (t @ t)
        gains.append(g)
        errors.append(np.linalg.norm(e - g * t) / np.linalg.norm(t))
    return float(np.mean(gains)), float(np.mean(errors))


def main(argv=None) -> int:
    from compare import TINY

    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.calibration import calibrate, interaction_matrix
    from caosweep.engine.optical_gains import collect_stage1_residuals
    from caosweep.optics.pyramid import make_pyramid

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true")
    p.add_argument("--screens", type=int, default=3)
    args = p.parse_args(argv)
    over = dict(TINY) if args.tiny else {}
    cfg = apply_overrides(SystemConfig(), dict(over, **{"run.burn_in_s": 0.05,
                                                       "star.mag_I": 5.0}))
    cal = calibrate(cfg)
    screens = collect_stage1_residuals(cfg, args.screens, 0.01, cal)
    pupil, s2 = cal.pupil, cal.stage2
    M = s2.basis.commands
    n, gap = pupil.n, cfg.stage2.pyramid.gap_px
    c = (n + gap + 1) // 2
    surfaces = np.column_stack([np.ones(pupil.n_valid)] +
                               [s2.dm.surface_m(M[:, i]) for i in range(M.shape[1])])
    lam = s2.wavelength_m
    print(f"stage-1 residual screens: {screens.std(axis=1).mean() * 1e9:.0f} nm RMS, "
          f"{len(screens)} screens")
    print("| pyramid focal plane | reconstructor | gain | error |\n|---|---|---|---|")
    finite = make_pyramid(pupil, cfg.stage2.n_subap, lam, gap_px=gap, fft_px=4 * c)
    for name, wfs in (("continuous (ours)", s2.wfs), (f"FFT grid M = 4c = {4 * c}", finite)):
        D = interaction_matrix(wfs, s2.dm, M, pupil, lam)
        rows = [("controlled modes", np.linalg.pinv(D, rcond=1e-3))]
        if wfs is s2.wfs:
            rows.append(("all sensed modes (ours)", s2.reconstructor))
        for rname, R in rows:
            g, e = modal_gain_and_error(R, wfs, surfaces, screens, pupil)
            print(f"| {name} | {rname} | {g:.3f} | {e:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
