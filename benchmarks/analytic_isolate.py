"""Isolating runs behind docs/ANALYTIC.md's "cases outside the targets" (issue 18).

Subcommands (full-size system, grey 80/20; minutes each on a loaded machine):

* ``sh-noise [r0 mag g1]``: the SH centroid noise variance around screens of the model's
  stage-1 residual against the flat spot's (noisy minus noise-free slopes of the physical
  SH, full lenslets), beside the model's ``sh_noise_factor``;
* ``sh-response [r0 mag]``: the SH lenslet response around the same screens relative to
  the flat spot's, at in-band and aliasing frequencies (push-pull sinusoids, phase-averaged
  over the full lenslets): a uniform ratio leaves the aliasing weights unchanged;
* ``edge-noise``: the noise variance of the partially illuminated lenslets (flat spot);
* ``og-shape [r0 mag]``: the pyramid's optical gain (the table's probes) around screens of
  the model's final CAO residual (g 0.5 / 0.5), of the table's shapes at the same
  in-band / out-of-band variances, of ``f^-2`` per region (stage 2's control region, the
  rest of stage 1's band, beyond) with the residual's variances, and with the split at the
  pyramid's own band;
* ``og-frequency [r0 mag]``: the pyramid's optical gain per probe frequency around screens
  of the model's final CAO residual;
* ``compensation``: the model's CAO with the stage-2 reconstructor compensated by a fixed
  ``c`` (effective gain ``g2 OG / c``, noise ``/ OG^2``) at r0 0.157, I 7.41.
"""

from __future__ import annotations

import math
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _cfg(r0, mag, **over):
    from caosweep.config import SystemConfig, apply_overrides
    return apply_overrides(SystemConfig(), {"star.mag_I": mag, "atmosphere.r0_m": r0,
                                            "beam.mode": "grey", "beam.split": 0.8, **over})


def _screens(res, n, nf, rng, k):
    import numpy as np
    out = []
    for _ in range(k):
        c = (rng.standard_normal((nf, nf)) + 1j * rng.standard_normal((nf, nf))) \
            * np.sqrt(res.w_stage1) * res.df_cpm
        out.append(np.real(np.fft.ifft2(c))[:n, :n] * nf * nf)
    return out


def sh_noise(r0=0.157, mag=7.0, g1=0.5):
    import numpy as np

    from caosweep.analytic.model import _sh_sigma_px, residual
    from caosweep.analytic.setup import geometry
    from caosweep.engine.calibration import calibrate
    from caosweep.optics.photometry import photons_per_subap_frame
    cfg = _cfg(r0, mag, **{"run.stages": 1, "stage1.gain": g1})
    cal, geo = calibrate(cfg), geometry(cfg)
    sh, pupil = cal.stage1.wfs, cal.pupil
    ph, ron = photons_per_subap_frame(cfg, 1), cfg.stage1.ron_e
    rng = np.random.default_rng(5)
    full = np.isclose(sh.illumination[np.nonzero(sh.valid)], 1.0)
    full = np.concatenate([full, full])
    res = residual(cfg, geo)

    def noise_var(opd, k=6):
        clean = sh.slopes(sh.frame(opd, ph), ph)
        return float(np.mean([np.mean((sh.slopes(sh.frame(opd, ph, rng, ron), ph)
                                       - clean)[full] ** 2) for _ in range(k)]))
    v0 = noise_var(np.zeros((pupil.n, pupil.n)), 20)
    vals = [noise_var(s) for s in _screens(res, pupil.n, geo.n_fft, rng, 6)]
    print(f"r0 {r0} I {mag} g1 {g1}: {ph:.1f} photons/lenslet; flat spot sigma_c "
          f"{math.sqrt(v0):.4f} px (model {_sh_sigma_px(cfg, geo):.4f}); around the stage-1 "
          f"residual ({math.sqrt(res.variance_m2(res.w_stage1)) * 1e9:.0f} nm) variance x"
          f"{np.mean(vals) / v0:.3f} +- {np.std(vals) / math.sqrt(len(vals)) / v0:.3f}; model "
          f"sh_noise_factor {res.sh_noise_factor:.3f}")


def sh_response(r0=0.157, mag=7.0):
    import numpy as np

    from caosweep.analytic.model import residual
    from caosweep.analytic.setup import geometry
    from caosweep.engine.calibration import calibrate
    cfg = _cfg(r0, mag, **{"run.stages": 1, "stage1.gain": 0.5})
    cal, geo = calibrate(cfg), geometry(cfg)
    sh, pupil = cal.stage1.wfs, cal.pupil
    n = pupil.n
    dm, ns = cfg.telescope.diameter_m, cfg.stage1.n_subap
    d = dm / ns
    res = residual(cfg, geo)
    x = (np.arange(n) - (n - 1) / 2) * pupil.pixel_m
    xx, yy = np.meshgrid(x, x)
    iy, ix = np.nonzero(sh.valid)
    cx, cy = (ix + 0.5) * d - dm / 2, (iy + 0.5) * d - dm / 2
    full = np.isclose(sh.illumination[np.nonzero(sh.valid)], 1.0)
    nv, a = sh.n_valid, 5e-9

    def resp(opd, gx, gy):
        out = []
        for comp in (0, 1):
            z = 0
            for ph, w in ((0.0, 1.0), (0.5 * np.pi, -1j)):
                p = a * np.cos(2 * np.pi * (gx * xx + gy * yy) / d + ph)
                ds = (sh.slopes(sh.frame(opd + p, 1.0), 1.0)
                      - sh.slopes(sh.frame(opd - p, 1.0), 1.0)) / (2 * a)
                z = z + w * ds[comp * nv:(comp + 1) * nv]
            out.append(np.mean((z * np.exp(-2j * np.pi * (gx * cx + gy * cy) / d))[full]))
        return np.array(out)
    screens = _screens(res, n, geo.n_fft, np.random.default_rng(3), 4)
    zero = np.zeros((n, n))
    for gx, gy in ((0.25, 0), (0.45, 0), (0.75, 0), (1.0, 0), (1.25, 0), (0.25, 0.25),
                   (0.75, 0.75), (0.75, 0.25)):
        k0 = resp(zero, gx, gy)
        kr = np.mean([resp(s, gx, gy) for s in screens], axis=0)
        i = int(abs(k0[1]) > abs(k0[0]))
        print(f"g d = ({gx}, {gy}): K_res / K_flat = {kr[i] / k0[i]:.3f} (model og1 "
              f"{res.sh_optical_gain:.3f})", flush=True)


def edge_noise():
    import numpy as np

    from caosweep.engine.calibration import calibrate
    from caosweep.optics.photometry import photons_per_subap_frame
    cfg = _cfg(0.157, 7.0)
    cal = calibrate(cfg)
    sh, n = cal.stage1.wfs, cal.pupil.n
    ph, rng = photons_per_subap_frame(cfg, 1), np.random.default_rng(1)
    ill = sh.illumination[np.nonzero(sh.valid)]
    zero = np.zeros((n, n))
    clean = sh.slopes(sh.frame(zero, ph), ph)
    v = np.mean([(sh.slopes(sh.frame(zero, ph, rng, cfg.stage1.ron_e), ph) - clean) ** 2
                 for _ in range(40)], axis=0)
    nv = sh.n_valid
    v = 0.5 * (v[:nv] + v[nv:])
    full = np.isclose(ill, 1.0)
    print(f"{nv} valid lenslets, {(~full).sum()} partial (illumination "
          f"{ill[~full].min():.2f}-{ill[~full].max():.2f}): noise variance x"
          f"{v[~full].mean() / v[full].mean():.2f} of the full lenslets'; mean over all x"
          f"{v.mean() / v[full].mean():.3f}")


def _cao_pyramid(r0, mag):
    """The CAO at gains 0.5 / 0.5: (config, analytic geometry, analytic residual, pupil,
    our physical stage-2 pyramid)."""
    from caosweep.analytic.model import residual
    from caosweep.analytic.setup import geometry
    from caosweep.engine.calibration import _build_wfs
    from caosweep.optics.pupil import make_pupil
    cfg = _cfg(r0, mag, **{"run.stages": 2, "stage1.gain": 0.5, "stage2.gain": 0.5})
    geo = geometry(cfg)
    tel = cfg.telescope
    pupil = make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px)
    pyr, _ = _build_wfs(cfg, pupil, 2)
    return cfg, geo, residual(cfg, geo), pupil, pyr


def og_frequency(r0=0.10, mag=7.0):
    """The pyramid's optical gain per probe frequency (the table's 4 x 2 probes) around
    screens of the model's final CAO residual (g 0.5 / 0.5) and on the flat wavefront."""
    import numpy as np

    from caosweep.analytic.setup import PYRAMID_GAIN_PROBES, PYRAMID_PROBE_RAD
    cfg, geo, res, pupil, pyr = _cao_pyramid(r0, mag)
    tel = cfg.telescope
    n, nf, df = pupil.n, geo.n_fft, res.df_cpm
    x = (np.arange(n) - (n - 1) / 2.0) * pupil.pixel_m
    xx, yy = np.meshgrid(x, x)
    fc = (cfg.stage2.n_act - 1) / (2 * tel.diameter_m)
    amp = PYRAMID_PROBE_RAD * pyr.wavelength_m / (2 * np.pi)
    freqs = [fc * math.sqrt((j + 0.5) / PYRAMID_GAIN_PROBES) for j in range(PYRAMID_GAIN_PROBES)]
    dirs = ((1.0, 0.0), (math.sqrt(0.5), math.sqrt(0.5)))
    probes = [amp * np.cos(2 * np.pi * f * (ux * xx + uy * yy)) for ux, uy in dirs for f in freqs]

    def responses(opd):
        return [(pyr.signal(pyr.images(opd + p)) - pyr.signal(pyr.images(opd - p)))
                / (2 * amp) for p in probes]
    flat = responses(np.zeros((n, n)))
    rng = np.random.default_rng(8)
    w = res.w_final.copy()
    w[0, 0] = 0.0
    vals = []
    for _ in range(4):
        c = (rng.standard_normal((nf, nf)) + 1j * rng.standard_normal((nf, nf))) \
            * np.sqrt(w) * df
        opd = np.real(np.fft.ifft2(c))[:n, :n] * nf * nf
        vals.append([np.dot(d0, d) / np.dot(d0, d0) for d0, d in zip(flat, responses(opd))])
    v = np.mean(vals, axis=0).reshape(2, -1)
    print(f"r0 {r0} I {mag}: model OG {res.optical_gain:.3f}; measured mean {v.mean():.3f}")
    for j, f in enumerate(freqs):
        print(f"  probe {f * tel.diameter_m:.2f} cycles/pupil: OG x {v[0, j]:.3f}, "
              f"diagonal {v[1, j]:.3f}", flush=True)


def og_shape(r0=0.157, mag=7.41):  # noqa: C901
    import numpy as np

    from caosweep.analytic import atmosphere as atm
    from caosweep.analytic.setup import (
        PYRAMID_GAIN_PROBES,
        PYRAMID_PROBE_RAD,
        residual_reference_psds,
        stage1_band,
    )
    cfg, geo, res, pupil, pyr = _cao_pyramid(r0, mag)
    tel = cfg.telescope
    lam = pyr.wavelength_m
    f, df = geo.freq_cpm, res.df_cpm
    nf, n = f.size, pupil.n
    fy, fx = np.meshgrid(f, f, indexing="ij")
    r = np.hypot(fx, fy)
    pw = 1.0 - atm.piston_filter(r, tel.diameter_m, tel.obstruction_m)
    k = (2 * np.pi / lam) ** 2 * df ** 2
    band = stage1_band(cfg, f)
    reg2 = atm.control_region(fx, fy, cfg, 2) & atm.control_region(fx, fy, cfg, 1)
    fb2 = 0.5 * cfg.stage2.n_subap / tel.diameter_m
    band2 = (np.abs(fx) < fb2) & (np.abs(fy) < fb2)

    def var(w, m):
        return float(np.sum((w * pw)[m])) * k
    w = res.w_final.copy()
    w[0, 0] = 0.0
    print(f"model OG {res.optical_gain:.3f}; in band {var(w, band):.3f} (stage-2 region "
          f"{var(w, reg2):.3f}, rest {var(w, band & ~reg2):.3f}), out {var(w, ~band):.3f} "
          f"rad^2; table {geo.pyramid_optical_gain(var(w, band), var(w, ~band)):.3f}")
    x = (np.arange(n) - (n - 1) / 2.0) * pupil.pixel_m
    xx, yy = np.meshgrid(x, x)
    fc = (cfg.stage2.n_act - 1) / (2 * tel.diameter_m)
    amp = PYRAMID_PROBE_RAD * lam / (2 * np.pi)
    probes = [amp * np.cos(2 * np.pi * fc * math.sqrt((j + 0.5) / PYRAMID_GAIN_PROBES)
                           * (ux * xx + uy * yy))
              for ux, uy in ((1.0, 0.0), (math.sqrt(0.5), math.sqrt(0.5)))
              for j in range(PYRAMID_GAIN_PROBES)]

    def responses(opd):
        return [(pyr.signal(pyr.images(opd + p)) - pyr.signal(pyr.images(opd - p)))
                / (2 * amp) for p in probes]
    flat = responses(np.zeros((n, n)))
    rng = np.random.default_rng(7)

    def og(wpsd, screens=4):
        vals = []
        for _ in range(screens):
            c = (rng.standard_normal((nf, nf)) + 1j * rng.standard_normal((nf, nf))) \
                * np.sqrt(wpsd) * df
            opd = np.real(np.fft.ifft2(c))[:n, :n] * nf * nf
            vals.append(np.mean([np.dot(d0, d) / np.dot(d0, d0)
                                 for d0, d in zip(flat, responses(opd))]))
        return np.mean(vals), np.std(vals) / math.sqrt(len(vals))
    w_in, w_out = residual_reference_psds(cfg, f)

    def scaled(shape, m, v):
        s = np.where(m, shape, 0.0)
        return s * v / var(s, m) if var(s, m) > 0 else s
    w_in2 = np.where(band2 & (r > 0), 1.0 / np.where(r > 0, r, 1.0) ** 2, 0.0)
    w_out2 = np.where(band2, 0.0, atm.von_karman_psd(r, 0.157, 25.0))
    cases = {
        "model residual": w,
        "table shapes, same in / out variances": scaled(w_in, band, var(w, band))
        + scaled(w_out, ~band, var(w, ~band)),
        "f^-2 per region, the residual's variances": scaled(w_in, reg2, var(w, reg2))
        + scaled(w_in, band & ~reg2, var(w, band & ~reg2)) + scaled(w_out, ~band, var(w, ~band)),
        "split at the pyramid's band": scaled(w_in2, band2, var(w, band2))
        + scaled(w_out2, ~band2, var(w, ~band2))}
    print(f"the table's f^-2 shape puts {var(scaled(w_in, band, 1.0), reg2):.3f} of the "
          f"in-band variance in stage 2's region, the residual {var(w, reg2) / var(w, band):.3f}")
    for name, ww in cases.items():
        m, e = og(ww)
        print(f"{name}: OG {m:.3f} +- {e:.3f}", flush=True)


def compensation():
    import caosweep.analytic.model as model
    from caosweep.analytic.setup import geometry
    from caosweep.analytic.temporal import Loops
    state = {}

    def loops(cfg, og, og1=1.0):       # the stage-2 reconstructor divided by a fixed c
        s1, s2 = cfg.stage1, cfg.stage2
        g2 = s2.gain * og / state["c"] if og != 1.0 else s2.gain
        return Loops(f1_hz=s1.rate_hz, f2_hz=s2.rate_hz, gain1=s1.gain * og1, gain2=g2,
                     delay1=s1.delay_frames, delay2=s2.delay_frames, stages=cfg.run.stages)
    orig = model._loops
    model._loops = loops
    try:
        cfg = _cfg(0.157, 7.41, **{"run.stages": 2, "stage1.gain": 0.5, "stage2.gain": 0.5})
        geo = geometry(cfg)
        for c in (0.485, 0.363):
            state["c"] = c
            model._STAGE1_MEMO.clear()
            r = model.simulate(cfg, geo=geo)
            print(f"compensated by a fixed c = {c}: WFE {r.wfe_nm:.0f} nm, OG at its "
                  f"residual {model.residual(cfg, geo).optical_gain:.3f}")
    finally:
        model._loops = orig
        model._STAGE1_MEMO.clear()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    cmds = {"sh-noise": sh_noise, "sh-response": sh_response, "edge-noise": edge_noise,
            "og-shape": og_shape, "og-frequency": og_frequency,
            "compensation": compensation}
    if not argv or argv[0] not in cmds:
        print(__doc__)
        return 2
    cmds[argv[0]](*[float(a) for a in argv[1:]])
    return 0


if __name__ == "__main__":
    sys.exit(main())
