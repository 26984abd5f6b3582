"""Isolate the SH terms of the analytic tier against the physical sensor + reconstructor
(docs/ANALYTIC.md, "cases outside the targets").

Open loop, one frame at a time, no temporal filtering:

* noise: flat wavefront, photon + read-out noise at the configuration's flux, the physical
  SH slopes through the calibrated stage-1 reconstructor and DM (`engine.calibration`);
  against the analytic per-frame reconstruction noise PSD (`analytic.model.sh_noise_psd`);
* aliasing: von Karman screens with the SH's in-band square removed (only what aliases),
  noise-free physical slopes, reconstructor, DM; against the analytic aliased PSD
  ``sum a_mn(f) W(g_mn)`` inside stage 1's control region.

Both as first-order coronagraphic images ``|DFT(A 2 pi opd / lambda)|^2 / (sum A)^2`` of the
reconstructed OPD (piston removed), annular means at 2-15 lambda/D, and the OPD RMS.

Run: ``python benchmarks/analytic_sh_terms.py [--mag 7] [--r0 0.157] [--samples 40]``.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

SEPARATIONS = (2.0, 3.0, 5.0, 8.0, 12.0, 15.0)


def main(argv=None) -> int:
    import numpy as np

    from caosweep.analytic import atmosphere as atm
    from caosweep.analytic import psf as psfm
    from caosweep.analytic.aliasing import alias_weights_measured
    from caosweep.analytic.model import _embed, _grid, sh_noise_psd
    from caosweep.analytic.setup import geometry
    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.calibration import calibrate
    from caosweep.optics.photometry import photons_per_subap_frame
    from caosweep.optics.science import contrast_curve

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mag", type=float, default=7.0)
    ap.add_argument("--r0", type=float, default=0.157)
    ap.add_argument("--samples", type=int, default=40)
    args = ap.parse_args(argv)
    cfg = apply_overrides(SystemConfig(), {"star.mag_I": args.mag, "atmosphere.r0_m": args.r0,
                                           "beam.mode": "grey", "beam.split": 0.8})
    cal = calibrate(cfg)
    geo = geometry(cfg)
    s1, pupil = cal.stage1, cal.pupil
    sh = s1.wfs
    sci = cfg.science
    lam, n, nf = sci.wavelength_m, pupil.n, geo.n_fft
    k = 2 * np.pi / lam
    idx = np.arange(-geo.half_width_px, geo.half_width_px + 1) % nf
    rng = np.random.default_rng(1)

    def image(opd_pupil):
        m = np.zeros((nf, nf))
        v = opd_pupil - opd_pupil.mean()
        sub = np.zeros((n, n))
        sub[pupil.mask] = v
        m[:n, :n] = sub * k
        f = np.fft.fft2(m)
        return (np.abs(f) ** 2)[np.ix_(idx, idx)] / float(pupil.n_valid) ** 2, np.std(v)

    def curve(img):
        sep, _, mean = contrast_curve(img, 1.0, geo.radius_lambda_d,
                                      width_lambda_d=sci.annulus_width_lambda_d,
                                      r_max_lambda_d=sci.field_lambda_d)
        return [float(np.interp(s, sep, mean)) for s in SEPARATIONS]

    def analytic_image(w_crop):
        w = _embed(np.zeros((nf, nf)), w_crop, geo.half_width_px)
        scale = 1e-6 / max(float(np.sum(w)) * g.df ** 2 * k ** 2, 1e-30)
        _, coro, s2 = psfm.images(w * scale, g.df, lam, geo)   # linear regime
        return coro / scale, np.sqrt(s2 / scale) / k

    g = _grid(geo)
    c1 = atm.control_region(g.fx, g.fy, cfg, 1)
    c1s = atm.control_region(g.sx, g.sy, cfg, 1)
    photons = photons_per_subap_frame(cfg, 1)
    zero = np.zeros((n, n))
    # ---- noise
    acc, var = 0.0, 0.0
    for _ in range(args.samples):
        s = sh.measure(zero[sh.pupil_mask], photons, rng, cfg.stage1.ron_e)
        img, rms = image(s1.dm.surface_m(s1.commands(s1.reconstruct(s))))
        acc, var = acc + img, var + rms ** 2
    phys = curve(acc / args.samples)
    w_n = np.where(c1s, sh_noise_psd(cfg, geo, g.sx, g.sy), 0.0).mean(-1)
    a_img, a_rms = analytic_image(w_n)
    print(f"noise, one frame open loop (I = {args.mag:g}, {photons:.0f} photons/lenslet): "
          f"RMS analytic {a_rms * 1e9:.1f} nm, physical {np.sqrt(var / args.samples) * 1e9:.1f}"
          " nm")
    ana = curve(a_img)
    print("  contrast_mean a/p: " + " ".join(f"{s:g}:{a:.2e}/{p:.2e} ({a / p:.2f})"
                                          for s, a, p in zip(SEPARATIONS, ana, phys)))
    # ---- aliasing
    df = 1.0 / (nf * pupil.pixel_m)
    f1 = np.fft.fftfreq(nf, pupil.pixel_m)
    fx, fy = np.meshgrid(f1, f1)
    d1 = cfg.telescope.diameter_m / cfg.stage1.n_subap
    w_t = atm.von_karman_psd(np.hypot(fx, fy), cfg.atmosphere.r0_m, cfg.atmosphere.L0_m)
    w_t[(np.abs(fx) < 0.5 / d1) & (np.abs(fy) < 0.5 / d1)] = 0.0
    amp = np.sqrt(w_t) * df
    acc, var = 0.0, 0.0
    for _ in range(args.samples):
        c = (rng.standard_normal((nf, nf)) + 1j * rng.standard_normal((nf, nf))) * amp
        scr = np.real(np.fft.ifft2(c)) * nf * nf
        opd = scr[:n, :n]
        s = sh.slopes(sh.frame(opd, photons), photons)
        img, rms = image(s1.dm.surface_m(s1.commands(s1.reconstruct(s))))
        acc, var = acc + img, var + rms ** 2
    phys = curve(acc / args.samples)
    gx, gy, a = alias_weights_measured(geo.sh_response, g.fx[c1], g.fy[c1], d1, 2)
    w_a = np.zeros(g.fx.shape)
    w_a[c1] = np.sum(a * atm.von_karman_psd(np.hypot(gx, gy), cfg.atmosphere.r0_m,
                                            cfg.atmosphere.L0_m), axis=0)
    a_img, a_rms = analytic_image(w_a)
    print(f"aliasing, one frame open loop (r0 = {args.r0:g} m): RMS analytic "
          f"{a_rms * 1e9:.1f} nm, physical {np.sqrt(var / args.samples) * 1e9:.1f} nm")
    ana = curve(a_img)
    print("  contrast_mean a/p: " + " ".join(f"{s:g}:{a:.2e}/{p:.2e} ({a / p:.2f})"
                                          for s, a, p in zip(SEPARATIONS, ana, phys)))
    # ---- centroid gain around the closed-loop residual (the SH's "optical gain")
    from caosweep.analytic.model import residual

    res = residual(apply_overrides(cfg, {"run.stages": 1}), geo)
    w1 = res.w_stage1
    x = (np.arange(n) - (n - 1) / 2) * pupil.pixel_m
    tilt = 0.1 * sh.pixel_scale_rad
    ramp = np.broadcast_to(x[None, :] * tilt, (n, n))
    full = np.isclose(sh.illumination[np.nonzero(sh.valid)], 1.0)
    gains = []
    for _ in range(max(args.samples // 3, 5)):
        c = (rng.standard_normal((nf, nf)) + 1j * rng.standard_normal((nf, nf))) \
            * np.sqrt(w1) * res.df_cpm
        opd = np.real(np.fft.ifft2(c))[:n, :n] * nf * nf
        sp = sh.slopes(sh.frame(opd + ramp, photons), photons)
        sm = sh.slopes(sh.frame(opd - ramp, photons), photons)
        gains.append(np.mean(((sp - sm)[:sh.n_valid] / 2)[full]) / sh.tilt_to_pixels(tilt))
    print(f"SH centroid gain: flat spot {geo.sh_gain:.3f}, around the analytic stage-1 "
          f"residual ({np.sqrt(res.variance_m2(w1)) * 1e9:.0f} nm): {np.mean(gains):.3f} "
          f"+- {np.std(gains) / np.sqrt(len(gains)):.3f} -> phase noise per measurement x"
          f"{(geo.sh_gain / np.mean(gains)) ** 2:.2f} (the loop gain falls by the same "
          f"ratio, which lowers the noise gain)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
