"""Batches (jobs sharing one turbulence) and the fast path (run.fidelity = "fast").

The fast path is only acceptable within the tolerances of issue 8: WFE within 5 % and raw
contrast within 20 % over 2-15 lambda/D of the physical path on the same seeds, for a bright
and a faint star and both splittings (``test_fast_path_matches_physical``, full size, slow),
or within 3 x the measured run-to-run scatter of the contrast where that is larger
(:data:`CONTRAST_TOLERANCE`).
"""

import numpy as np
import pytest

from caosweep.config import ConfigError, SystemConfig, apply_overrides
from caosweep.engine.loop import simulate, simulate_batch, turbulence_group
from caosweep.optics.pupil import make_pupil, sampling_operator


def _same(a, b):
    for name in ("status", "wfe_nm", "wfe_stage1_nm", "wfe_stage2_nm", "wfe_turbulence_nm",
                 "contrast_40mas", "n_psf", "stage1_frames", "diverged_at_s"):
        x, y = getattr(a, name), getattr(b, name)
        assert x == y or (isinstance(x, float) and np.isnan(x) and np.isnan(y)), name
    for name in ("contrast", "psf", "coronagraphic_psf", "wfe_series_nm"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None and y is None) or np.array_equal(x, y, equal_nan=True), name


def test_batch_gives_each_job_its_solo_numbers_bit_for_bit(small_cfg, cache_dir):
    """Sharing the atmosphere changes nothing: magnitude, stages, gains, a diverging member
    and a fast member in one batch each give exactly what they give alone."""
    cfgs = [apply_overrides(small_cfg, o) for o in
            ({}, {"run.stages": 1}, {"star.mag_I": 11.0, "beam.mode": "dichroic"},
             {"stage1.gain": 1.9, "stage1.sh.centroid": "cog"},   # CoG: diverges
                 {"run.fidelity": "fast"})]
    assert len({turbulence_group(c) for c in cfgs}) == 1
    solo = [simulate(c, cache_dir=cache_dir) for c in cfgs]
    batch = simulate_batch(cfgs, cache_dir=cache_dir)
    assert solo[3].status == "diverged" and solo[0].status == "ok"
    for a, b in zip(solo, batch):
        _same(a, b)
    # and the batch's order does not matter
    for a, b in zip(solo[::-1], simulate_batch(cfgs[::-1], cache_dir=cache_dir)):
        _same(a, b)


def test_batch_refuses_jobs_with_different_turbulence(small_cfg, cache_dir):
    other = apply_overrides(small_cfg, {"run.seed": small_cfg.run.seed + 1})
    assert turbulence_group(other) != turbulence_group(small_cfg)
    with pytest.raises(ValueError, match="share one turbulence"):
        simulate_batch([small_cfg, other], cache_dir=cache_dir)


def test_sampling_operator_takes_the_block_centre_pixel():
    fine, coarse = make_pupil(8.0, 1.16, 72), make_pupil(8.0, 1.16, 36)
    S = sampling_operator(fine, coarse)
    assert S.shape == (coarse.n_valid, fine.n_valid)
    assert np.allclose(S @ np.full(fine.n_valid, 3.0), 3.0)      # every coarse pixel lit
    rng = np.random.default_rng(0)
    m = np.zeros(fine.mask.shape)
    m[fine.mask] = rng.normal(size=fine.n_valid)
    out = np.zeros(coarse.mask.shape)
    out[coarse.mask] = S @ m[fine.mask]
    centre = fine.mask[1::2, 1::2] & coarse.mask               # offset (b//2, b//2) lit
    assert centre.sum() > 0.9 * coarse.n_valid
    assert np.array_equal(out[centre], m[1::2, 1::2][centre])
    # a coarse pixel whose centre sample is dark takes a lit pixel of its own block
    for yc, xc in zip(*np.nonzero(coarse.mask & ~centre)):
        block = m[2 * yc:2 * yc + 2, 2 * xc:2 * xc + 2][fine.mask[2 * yc:2 * yc + 2,
                                                                  2 * xc:2 * xc + 2]]
        assert out[yc, xc] in block
    with pytest.raises(ValueError, match="divide"):
        sampling_operator(fine, make_pupil(8.0, 1.16, 50))


def test_fast_config_is_validated():
    with pytest.raises(ConfigError, match="fast.pyramid_binning"):
        apply_overrides(SystemConfig(), {"run.fidelity": "fast", "fast.pyramid_binning": 5})
    with pytest.raises(ConfigError, match="optical_gain_compensation"):
        apply_overrides(SystemConfig(), {"run.fidelity": "fast",
                                         "stage2.optical_gain_compensation": True})
    with pytest.raises(ConfigError, match="run.fidelity"):
        apply_overrides(SystemConfig(), {"run.fidelity": "quick"})


def test_fast_path_runs_and_samples_psfs_at_its_cadence(small_cfg, cache_dir):
    """The fast path runs, samples its PSFs every 15 steps and sees the same turbulence; its
    CAO WFE is near the physical path's on this tiny system (0.1 s; 6x6 pyramid binned 2x).
    Measured fast / physical CAO WFE over seeds 1-3: 1.08, 1.11, 1.04 on the band-limited,
    bilinear screens before issue 16; 1.19, 1.21, 1.11 on the current point-sampled screens
    with cubic shifts (1.17, 1.18, 1.09 on band-limited screens with cubic shifts: mostly the
    pixel-scale power the bilinear shifts used to remove; that the binned pyramid's point
    sampling aliases it is a hypothesis).  Tolerance 25 %: the seed-1 value plus its spread
    over seeds; the acceptance test at the paper's sampling is
    ``test_fast_path_matches_physical`` (WFE within 5 %; passes on the current screens)."""
    phys = simulate(small_cfg, cache_dir=cache_dir)
    fast = simulate(apply_overrides(small_cfg, {"run.fidelity": "fast",
                                                "fast.psf_every_steps": 15}),
                    cache_dir=cache_dir)
    assert fast.status == "ok"
    assert fast.n_psf == phys.n_psf // 3          # every 15 steps vs every 5 (default)
    assert fast.wfe_turbulence_nm == phys.wfe_turbulence_nm        # the same turbulence
    assert fast.wfe_nm == pytest.approx(phys.wfe_nm, rel=0.25)     # tiny system, 0.1 s


FAST_CASES = {
    "bright-grey": {"star.mag_I": 5.0, "beam.mode": "grey", "beam.split": 0.5},
    "bright-dichroic": {"star.mag_I": 5.0, "beam.mode": "dichroic"},
    # faint cases: the CoG centroid, whose gain loss at 4 photons per subaperture keeps
    # these gains out of the noise-dominated regime in which the unbiased default centroid
    # puts them (CAO 379 nm vs stage 1 341 nm at I = 9, 0.5 s): the test compares the two
    # paths, not the centroids
    "faint-grey": {"star.mag_I": 9.0, "beam.mode": "grey", "beam.split": 0.5,
                   "stage1.gain": 0.3, "stage2.gain": 0.4, "stage1.sh.centroid": "cog"},
    "faint-dichroic": {"star.mag_I": 9.0, "beam.mode": "dichroic", "stage1.gain": 0.3,
                       "stage2.gain": 0.4, "stage1.sh.centroid": "cog"},
}


#: Contrast tolerances of the fast path, on ln(fast / physical), per star and separation band
#: [lambda/D]: (lo, hi, at each separation, on the band's mean of ln contrast).  Each is
#: 3 x the standard deviation of that quantity between runs of the same turbulence (seed 5)
#: that differ only in their noise realisation, measured for the 1-s runs of this test
#: (bright: 5 physical and 4 fast realisations of bright-grey, 3 + 3 of bright-dichroic;
#: faint: 3 + 3 of each faint case; the larger of the two splittings; docs/FASTPATH.md,
#: "Statistics of the contrast check"), never below issue 8's 0.20 at a separation and
#: 0.05 on a band mean (the systematic difference the fast path is allowed).  Inside the
#: control radius one 1-s run cannot resolve a 20 % difference at a single separation: two
#: physical runs differing only in their noise already differ by up to 16 % (bright) and
#: 36 % (faint) there.
CONTRAST_TOLERANCE = {
    "bright": ((2.0, 5.0, 0.43, 0.20), (5.0, 8.0, 0.34, 0.07), (8.0, 15.0, 0.20, 0.05)),
    "faint": ((2.0, 5.0, 0.80, 0.28), (5.0, 8.0, 0.58, 0.26),
              (8.0, 15.0, 0.52, 0.06)),
}


@pytest.mark.slow
def test_fast_path_matches_physical(cache_dir):
    """Issue 8's acceptance test, at the default (paper) sampling: physical and fast on the
    same seeds; WFE within 5 %; raw contrast over 2-15 lambda/D within the tolerances of
    :data:`CONTRAST_TOLERANCE` (3 x the measured run-to-run scatter of the contrast of
    these 1-s runs), at every separation and on each band's mean; bright (I = 5) and faint
    (I = 9) star, grey 50/50 and dichroic."""
    base = {"run.duration_s": 1.0, "run.burn_in_s": 0.1, "run.seed": 5,
            "atmosphere.r0_m": 0.157}
    phys = [apply_overrides(SystemConfig(), dict(base, **o)) for o in FAST_CASES.values()]
    fast = [apply_overrides(c, {"run.fidelity": "fast"}) for c in phys]
    P = [simulate(c, cache_dir=cache_dir) for c in phys]
    F = simulate_batch(fast, cache_dir=cache_dir)
    for name, p, f in zip(FAST_CASES, P, F):
        assert p.status == f.status == "ok", name
        assert f.wfe_nm == pytest.approx(p.wfe_nm, rel=0.05), name
        assert f.wfe_stage1_nm == pytest.approx(p.wfe_stage1_nm, rel=0.05), name
        assert np.array_equal(p.separation_lambda_d, f.separation_lambda_d)
        sep = p.separation_lambda_d
        log_ratio = np.log(f.contrast / p.contrast)
        for lo, hi, tol, tol_mean in CONTRAST_TOLERANCE[name.split("-")[0]]:
            sel = (sep >= lo) & ((sep < hi) if hi < 15 else (sep <= hi))
            assert np.all(np.abs(log_ratio[sel]) <= tol), (name, lo, log_ratio[sel].round(2))
            band = np.mean(np.log(f.contrast[sel])) - np.mean(np.log(p.contrast[sel]))
            assert abs(band) <= tol_mean, (name, lo, round(band, 3))


def test_gaussian_photon_noise_above_threshold_keeps_mean_and_variance():
    from caosweep.optics.detector import add_detector_noise

    lam = np.concatenate([np.full(200_000, 100.0), np.full(200_000, 3.0)])
    a = add_detector_noise(lam, 0.0, np.random.default_rng(1), gaussian_above_e=30.0)
    hi, lo = a[:200_000], a[200_000:]
    assert hi.mean() == pytest.approx(100.0, abs=0.1)             # 5 sigma: 0.11
    assert hi.var() == pytest.approx(100.0, rel=0.02)
    assert np.any(hi != np.round(hi))                             # Gaussian: not integers
    assert np.all(lo == np.round(lo)) and lo.var() == pytest.approx(3.0, rel=0.03)
    # threshold 0 is the physical path: Poisson everywhere, the same draws as by default
    b = add_detector_noise(lam, 0.5, np.random.default_rng(2), gaussian_above_e=0.0)
    c = add_detector_noise(lam, 0.5, np.random.default_rng(2))
    assert np.array_equal(b, c)
