"""Isolating run for docs/VALIDATION.md: the stage-1 loop of both codes closed on one frozen
turbulence screen (no temporal error, no noise), so that only fitting, WFS model and
reconstructor remain.  Needs the peer venv (``make peer`` builds it).

Prints the residual after 25 integrator steps (gain 0.5, no delay) for: the peer with its
usual reconstructor (pseudo-inverse of the 800 controlled KL modes), the peer with the
reconstructor inverted on all its KL modes keeping the controlled rows (cao-sweep's method),
ours, ours with the controlled-mode inverse, and the best fit of each code's 800 modes to
the screen (the fitting error, which no reconstructor can beat).

    .venv-peer/bin/python benchmarks/peer/static_stage1.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1]))

N_ITER = 25
GAIN = 0.5


def static_loop(measure, reconstruct, surface, phi, n_modes):
    c = np.zeros(n_modes)
    dm = np.zeros_like(phi)
    for _ in range(N_ITER):
        c = c - GAIN * reconstruct(measure(phi + dm))
        dm = surface(c)
    return phi + dm


def fitting_nm(surfaces, x):
    co = np.linalg.lstsq(surfaces, x, rcond=None)[0]
    return float((x - surfaces @ co).std() * 1e9)


def main() -> int:
    import oopao_model as om
    from OOPAO.Telescope import Telescope

    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.calibration import calibrate
    from caosweep.optics.photometry import photons_per_subap_frame

    cfg = apply_overrides(SystemConfig(), {"star.mag_I": 5.0, "run.noise": False})
    cal = calibrate(cfg)
    pupil = cal.pupil
    mask, n = pupil.mask, pupil.n
    ph = photons_per_subap_frame(cfg, 1)
    with om.quiet():
        tel = Telescope(resolution=n, diameter=cfg.telescope.diameter_m,
                        samplingTime=cfg.step_s,
                        centralObstruction=cfg.telescope.obstruction_m
                        / cfg.telescope.diameter_m)
        tel.pupil = mask.astype(float)
    atm, src = om.build_atmosphere(cfg, tel, 1)
    atm.update()
    src ** atm
    phi = np.asarray(src.OPD_no_pupil, dtype=np.float64)
    print(f"frozen screen (OOPAO's atmosphere): {phi[mask].std() * 1e9:.0f} nm RMS")
    cache = HERE.parents[1] / ".cache" / "peer"
    for rec in ("controlled", "all"):
        s1 = om.build_stage(cfg, 1, pupil, cache, 0.02, ph, rec)
        res = static_loop(lambda r, s=s1: om._measure(s.src, s.tel, s.wfs, r),
                          lambda sig, s=s1: s.reconstructor @ sig,
                          lambda c, s=s1: s.surf.surface(s.m2c @ c), phi, s1.m2c.shape[1])
        print(f"OOPAO, reconstructor of the {rec} KL modes: {res[mask].std() * 1e9:.1f} nm")
    surf_p = np.column_stack([np.ones(mask.sum()), s1.mode_surfaces(mask)])
    st = cal.stage1

    def ours_measure(r):
        return st.wfs.measure(r[mask], ph)

    def ours_surface(c):
        out = np.zeros((n, n))
        out[mask] = st.dm.surface_m(st.commands(c))
        return out

    r_ctrl = np.linalg.pinv(st.interaction, rcond=1e-3)
    for name, rec in (("all sensed modes (ours)", st.reconstruct),
                      ("controlled modes", lambda sig: r_ctrl @ sig)):
        res = static_loop(ours_measure, rec, ours_surface, phi, st.basis.n_modes)
        print(f"cao-sweep, reconstructor of the {name}: {res[mask].std() * 1e9:.1f} nm")
    surf_o = np.column_stack([np.ones(mask.sum())] +
                             [st.dm.surface_m(st.basis.commands[:, i])
                              for i in range(st.basis.n_modes)])
    print(f"fitting error of the 800 modes: OOPAO {fitting_nm(surf_p, phi[mask]):.1f} nm, "
          f"cao-sweep {fitting_nm(surf_o, phi[mask]):.1f} nm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
