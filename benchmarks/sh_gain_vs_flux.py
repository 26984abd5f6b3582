"""SH centroid gain against flux (docs/physics/shack_hartmann.md, "The slope gain at low
flux"): a tilt of +-0.25 px on every subaperture of the default 36x36 SH, NREAL noise
realisations per sign (argument, default 40; the doc used 150); gain = mean measured x-slope
difference / the noise-free one, over the fully illuminated subapertures.

Run: python benchmarks/sh_gain_vs_flux.py 150   (about 6 minutes on one core)
"""

import sys

import numpy as np

from caosweep.config import BANDS_M, SystemConfig, apply_overrides
from caosweep.optics.detector import add_detector_noise
from caosweep.optics.photometry import photons_per_subap_frame
from caosweep.optics.pupil import make_pupil
from caosweep.optics.shack_hartmann import make_shack_hartmann


def main(n_real: int) -> None:
    pupil = make_pupil(8.0, 1.16, 216)
    n = pupil.n
    x = (np.arange(n) - (n - 1) / 2) * pupil.pixel_m
    rng = np.random.default_rng(1)
    for mode in ("grey", "dichroic"):
        cfg = apply_overrides(SystemConfig(), {"beam.mode": mode})
        lam = BANDS_M[cfg.beam.band(1)][0]
        shs = {"CoG threshold 0": make_shack_hartmann(pupil, 36, lam, threshold_e=0.0),
               "CoG no threshold": make_shack_hartmann(pupil, 36, lam),
               "CoG threshold 1 e-": make_shack_hartmann(pupil, 36, lam, threshold_e=1.0),
               "expected-flux": make_shack_hartmann(pupil, 36, lam, expected_flux=True)}
        ref = shs["expected-flux"]
        keep = np.flatnonzero(ref.illumination[ref.valid] > 0.999)   # x slopes, full subaps
        tilt = 0.25 * ref.pixel_scale_rad
        spots = {s: ref.spots(np.broadcast_to(s * tilt * x[None, :], (n, n)).copy())
                 for s in (1, -1)}
        ron = cfg.stage1.ron_e
        print(f"\n{mode} (stage 1 in {cfg.beam.band(1)}), ron {ron} e-, {n_real} frames x "
              f"{keep.size} subapertures")
        print("| I | photons/subap/frame | " + " | ".join(shs)
              + " | expected-flux slope RMS [px] |")
        for mag in (3, 5, 7, 8, 9, 10, 11, 12):
            ph = photons_per_subap_frame(apply_overrides(cfg, {"star.mag_I": mag}), 1)
            row = []
            for sh in shs.values():
                d0 = (sh.slopes(ph * spots[1], ph) - sh.slopes(ph * spots[-1], ph))[keep].mean()
                acc = var = 0.0
                for _ in range(n_real):
                    a = sh.slopes(add_detector_noise(ph * spots[1], ron, rng), ph)[keep]
                    b = sh.slopes(add_detector_noise(ph * spots[-1], ron, rng), ph)[keep]
                    acc += (a - b).mean()
                    var += 0.5 * (a.var() + b.var())
                row.append(acc / n_real / d0 if d0 else float("nan"))
            print(f"| {mag} | {ph:.2f} | " + " | ".join(f"{g:.3f}" for g in row)
                  + f" | {np.sqrt(var / n_real):.3f} |", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 40)
