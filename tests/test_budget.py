"""The error budget (engine/budget.py, ``cao-sweep budget``): each term against its
analytic law, on the small test system (docs/physics/budget.md states the laws and the
tolerances)."""

import json
import math

import numpy as np
import pytest

from caosweep.config import apply_overrides
from caosweep.control.transfer import integrator_rtf
from caosweep.engine.budget import TERMS, run_budget
from caosweep.engine.calibration import calibrate
from caosweep.optics.atmosphere import OPD_PER_RAD_M, von_karman_psd
from caosweep.optics.kernels import pupil_std
from caosweep.optics.photometry import photons_per_subap_frame

#: One frozen layer along +x (servo-lag and noise tests).
ONE_LAYER = {"atmosphere.fractional_r0": [1.0], "atmosphere.altitude_m": [0.0],
             "atmosphere.wind_speed_mps": [20.0], "atmosphere.wind_direction_deg": [0.0]}


@pytest.fixture(scope="module")
def default_budget(cache_dir):
    from conftest import SMALL_SYSTEM

    from caosweep.config import SystemConfig

    cfg = apply_overrides(SystemConfig(), dict(SMALL_SYSTEM, **{
        "run.duration_s": 0.12, "run.burn_in_s": 0.04, "star.mag_I": 8.0}))
    return cfg, run_budget(cfg, cache_dir=cache_dir)


def test_budget_terms_and_json_shape(default_budget):
    """Every term is there with its WFE, contrast and decorrelation times; the terms are
    residual phases summing to the total, so the total's WFE is within the quadrature sum
    +- the cross terms (< 25 % here, the small system's large phases)."""
    cfg, b = default_budget
    doc = json.loads(json.dumps(b.summary()))
    n_sep = len(doc["separation_lambda_d"])
    for sec in ("stage1", "cao"):
        assert set(doc[sec]) == {"total", *TERMS, "quadrature_sum"}
        for r in doc[sec].values():
            assert len(r["contrast"]) == n_sep
            assert set(r["decorrelation_time_s"]) == {"A1", "A2", "A3"}
            assert r["wfe_nm"] > 0
        tot, qs = doc[sec]["total"]["wfe_nm"], doc[sec]["quadrature_sum"]["wfe_nm"]
        assert abs(qs / tot - 1) < 0.25
        # the total term is the loop's own residual at the science frames
        assert tot == pytest.approx(b.runs_wfe_nm[sec]["total"], rel=0.05)


def test_fitting_term_follows_the_fitting_law(default_budget):
    """sigma^2 = a (d/r0)^(5/3) rad^2 at 550 nm (r0's wavelength), a = 0.23-0.28 for an
    ideal DM of pitch d (Hudgin 1977; Rigaut et al. 1998).  Here d = 8/12 m, 6 pupil px per
    pitch.  The chain from the law to this system, each step a measured, isolated run
    (docs/physics/budget.md, "The fitting coefficient"): the von Karman power outside the
    square |fx|, |fy| < 1/(2d) gives a = 0.231; the point-sampled FFT grid folds all of it
    onto the grid, 0.230; the Gaussian DM (coupling 0.2) fitting static screens in the
    pupil, 0.229 (``test_fitting_of_static_screens_by_the_dm``); the 9-layer atmosphere at
    t = 0, 0.215 (seeds 0-7); the cubic B-spline sub-pixel shifts of the moving screens
    smooth them slightly, 0.212 (mean of seeds 0-7 along 0.04-0.12 s, seed-to-seed SD
    0.0135; 0.171 with the band-limited screens and bilinear shifts of before).  Accepted:
    a within 3 SD of that mean, [0.172, 0.253] (measured 0.186 for this seed, seed 1, the
    lowest of the eight, as before: 0.148).  The CAO's two DMs fit at least as well as DM1
    and DM2 adds little (coarser pitch): CAO fitting within 0.85-1.0 of stage 1's."""
    cfg, b = default_budget
    d = cfg.telescope.diameter_m / (cfg.stage1.n_act - 1)
    fit1 = b.sections["stage1"]["fitting"].wfe_nm * 1e-9 / OPD_PER_RAD_M
    a = fit1 ** 2 / (d / cfg.atmosphere.r0_m) ** (5 / 3)
    assert 0.212 - 3 * 0.0135 < a < 0.212 + 3 * 0.0135, a
    ratio = b.sections["cao"]["fitting"].wfe_nm / b.sections["stage1"]["fitting"].wfe_nm
    assert 0.85 < ratio <= 1.0 + 1e-9


def test_fitting_of_static_screens_by_the_dm():
    """The fitting law's ideal DM against this DM, without the moving screens' sub-pixel
    interpolation: the power of a von Karman spectrum outside the square
    |fx|, |fy| < 1/(2d) (the ideal DM's residual) is a = 0.231 integrated to infinity, 0.220
    to 6 x the cutoff (the Nyquist frequency of 6 px per pitch).  The screens are
    point-sampled (their spectrum folded over the alias orders, atmosphere._fft_grid_power),
    so the power they hold outside the square is the one to infinity: the grid's folded
    sum gives 0.230.  The least-squares fit by DM1's Gaussian influence functions
    (coupling 0.2) of static periodic screens at integer offsets, inside the small
    system's pupil, must give a within 15 % of it (measured 0.229 +- 0.007 over these 8
    screens; 0.218 +- 0.006 with the band-limited screens of before; coupling 0.1 gives
    0.261, 0.4 gives 0.205 on those: the influence functions' shape moves a by up to 20 %).
    """
    from caosweep.engine.budget import DMFit
    from caosweep.optics.atmosphere import _fft_grid_power, fft_phase_screen
    from caosweep.optics.dm import make_dm
    from caosweep.optics.pupil import make_pupil

    D, r0, L0, n_act, ppp = 8.0, 0.157, 25.0, 13, 6
    d = D / (n_act - 1)
    law = (d / r0) ** (5 / 3)
    n_px = (n_act - 1) * ppp
    px = d / ppp
    f = np.abs(np.fft.fftfreq(1024, px))
    out = (f[None, :] >= 1 / (2 * d)) | (f[:, None] >= 1 / (2 * d))
    a_band = _fft_grid_power(1024, px, r0, L0, aliased=False)[out].sum() / law
    assert a_band == pytest.approx(0.220, abs=0.003)
    a_grid = _fft_grid_power(1024, px, r0, L0)[out].sum() / law
    assert a_grid == pytest.approx(0.231, abs=0.003)
    pupil = make_pupil(D, 1.16, n_px)
    fit = DMFit([make_dm(pupil, n_act, coupling=0.2)])
    a = [np.var(fit.residual(fft_phase_screen(4 * n_px, px, r0, L0, np.random.default_rng(s),
                                              subharmonics=False)[:n_px, :n_px][pupil.mask]))
         / law for s in range(8)]
    assert np.mean(a) == pytest.approx(a_grid, rel=0.15), np.mean(a)


def test_noise_free_run_has_no_noise_term(cache_dir, small_cfg):
    cfg = apply_overrides(small_cfg, {"run.noise": False, "run.duration_s": 0.06,
                                      "run.burn_in_s": 0.02})
    b = run_budget(cfg, cache_dir=cache_dir, stages=(1,))
    assert b.sections["stage1"]["noise"].wfe_nm == 0.0
    assert "cao" not in b.sections


def _one_layer(small_cfg, **extra):
    return apply_overrides(small_cfg, dict(ONE_LAYER, **{
        "stage1.rate_hz": 250.0, "stage2.rate_hz": 1000.0, "stage1.gain": 0.4,
        "run.duration_s": 0.5, "run.burn_in_s": 0.1}, **extra))


def test_servo_lag_term_follows_the_integrator_rejection(cache_dir, small_cfg):
    """One frozen layer at v = 20 m/s, stage 1 at 250 Hz, g = 0.4, d = 2 frames: each
    spatial frequency k of the DM band (|kx|, |ky| < 1/(2 pitch)) is a temporal sine at
    f = k . v, rejected by the integrator, so
    sigma^2 = int_band W(k) |R(k . v)|^2 d^2k (W the von Karman PSD, R
    control.transfer.integrator_rtf; the WFS's frame average and the DM's hold change it
    by < (pi f T)^2 / 3 = 4 % at the band edge, f = 15 Hz).  Tolerance +-25 %: the DM's
    Gaussian influence functions do not fit the square band exactly, the pupil edge and
    the 100 controlled modes of 13 x 13 actuators (the uncontrolled ones count as
    servo-lag here), one 0.4-s realisation.  Measured 183 nm for 177 nm predicted."""
    cfg = _one_layer(small_cfg, **{"run.noise": False})
    b = run_budget(cfg, cache_dir=cache_dir, stages=(1,))
    pitch = cfg.telescope.diameter_m / (cfg.stage1.n_act - 1)
    fc = 1 / (2 * pitch)
    k = np.linspace(-fc, fc, 801)[1:-1]
    dk = k[1] - k[0]
    kx, ky = np.meshgrid(k, k)
    w = von_karman_psd(np.hypot(kx, ky), cfg.atmosphere.r0_m, cfg.atmosphere.L0_m)
    rej = np.abs(integrator_rtf(kx * 20.0, cfg.stage1.rate_hz, cfg.stage1.gain,
                                cfg.stage1.delay_frames)) ** 2
    predicted_nm = math.sqrt(np.sum(w * rej) * dk * dk) * OPD_PER_RAD_M * 1e9
    measured = b.sections["stage1"]["servo_lag"].wfe_nm
    assert measured == pytest.approx(predicted_nm, rel=0.25), (measured, predicted_nm)


def test_noise_term_follows_propagated_photon_noise(cache_dir, small_cfg):
    """Photon noise only (read noise 0), large r0 (small residual: the spots stay close to
    the flat-wavefront spot).  Centre-of-gravity photon noise of a spot s_i (counts
    Poisson(N_ph s_i)): var(x) = sum_i N_ph s_i (x_i - x_bar)^2 / (N_ph sum s_i)^2 per
    slope (Rousset 1999, linearised), propagated through the reconstructor and the DM to a
    pupil WFE (Monte Carlo of white slope noise) and through the loop by the integrator's
    noise gain g (1 + g) / ((1 - g)(2 + g)) (d = 2).  Tolerance +-25 %: the spots are
    broadened by the residual turbulence, the CoG is linearised.  Measured 14.8 nm for
    14.0 nm predicted."""
    cfg = _one_layer(small_cfg, **{"stage1.ron_e": 0.0, "star.mag_I": 9.0,
                                   "atmosphere.r0_m": 0.5})
    b = run_budget(cfg, cache_dir=cache_dir, stages=(1,))
    cal = calibrate(cfg, cache_dir=cache_dir)
    s1 = cal.stage1
    sh = s1.wfs
    spots = sh.spots(np.zeros(cal.pupil.mask.shape))            # (nv, p, p)
    ph = photons_per_subap_frame(cfg, 1)
    x = sh._coord_px
    tot = spots.sum(axis=(1, 2))
    mx = (spots * x[None, None, :]).sum(axis=(1, 2)) / tot
    my = (spots * x[None, :, None]).sum(axis=(1, 2)) / tot
    vx = (spots * (x[None, None, :] - mx[:, None, None]) ** 2).sum(axis=(1, 2)) / (ph * tot ** 2)
    vy = (spots * (x[None, :, None] - my[:, None, None]) ** 2).sum(axis=(1, 2)) / (ph * tot ** 2)
    sigma = np.sqrt(np.concatenate([vx, vy]))
    rng = np.random.default_rng(3)
    var = np.mean([pupil_std(s1.dm.surface_m(s1.commands(s1.reconstruct(
        sigma * rng.standard_normal(sigma.size))))) ** 2 for _ in range(300)])
    g = cfg.stage1.gain
    predicted_nm = math.sqrt(var * g * (1 + g) / ((1 - g) * (2 + g))) * 1e9
    measured = b.sections["stage1"]["noise"].wfe_nm
    assert measured == pytest.approx(predicted_nm, rel=0.25), (measured, predicted_nm)


def test_spatial_filter_cuts_the_aliasing_term(cache_dir, small_cfg):
    """A 1 lambda/d square field stop before the lenslets (stage1.sh.spatial_filter_lambda_d):
    for small phases the stopped field is 1 + i LP(phi) with LP the box |fx|, |fy| <
    1/(2 d), d = pitch: exactly the perfect anti-aliasing filter of the budget (Poyneer &
    Macintosh 2004), so theory predicts the aliasing term to vanish to first order in the
    phase.  Required, where first order applies (phase x 0.3: r0 = 0.3 x 0.3^(-6/5) =
    1.27 m): the aliasing variance falls by at least 8x (measured 19.7 -> 5.5 nm, 12.7x, in
    0.12 s; noise off) with the CoG centroid.  At r0 = 0.3 m (about 0.8 rad RMS on the SH)
    it falls by at least 1.5x (measured 67.8 -> 50.2 nm, 1.8x; 2.2x on the screens before
    the cubic B-spline shifts, whose bilinear smoothing removed part of the out-of-band
    phase: band-limited screens with the cubic shifts give 1.76x, so the change is the
    interpolation's, not the aliased spectrum's).  Why not more, measured
    (docs/physics/budget.md, "Spatially filtered SH"): the stop filters the field, and the
    product of the in-band residual and the out-of-band phase lands inside the stop
    (second order, hence the 12.7x at phase x 0.3); and the budget's reference has a floor
    (band-limited turbulence, nothing to alias).  The expected-flux centroid keeps less.
    On high-pass turbulence the stop removes the aliasing
    (``test_spatial_filter_suppresses_high_pass_aliasing``)."""
    for r0, factor in ((1.27, 8.0), (0.3, 1.5)):
        base = apply_overrides(small_cfg, {"run.noise": False, "atmosphere.r0_m": r0,
                                           "stage1.sh.centroid": "cog",
                                           "run.duration_s": 0.12, "run.burn_in_s": 0.04})
        plain = run_budget(base, cache_dir=cache_dir, stages=(1,)).sections["stage1"]
        stop = run_budget(apply_overrides(base, {"stage1.sh.spatial_filter_lambda_d": 1.0}),
                          cache_dir=cache_dir, stages=(1,)).sections["stage1"]
        assert stop["aliasing"].wfe_nm ** 2 < plain["aliasing"].wfe_nm ** 2 / factor, (
            r0, plain["aliasing"].wfe_nm, stop["aliasing"].wfe_nm)
        assert stop["fitting"].wfe_nm == plain["fitting"].wfe_nm       # same turbulence


def test_spatial_filter_suppresses_high_pass_aliasing(small_cfg, monkeypatch, tmp_path):
    """The field stop against theory where theory applies: turbulence holding only the
    frequencies that alias (each layer's power at |fx|, |fy| < 1/(2d) removed), so the
    in-band phase that mixes with it in the stopped field (second order) is only the
    loop's small residual.  First-order theory for an infinite pupil: the stop passes none
    of it.  What leaks is the band within ~1/D above the cutoff, which the finite pupil
    spreads into the stop (open loop: 9x; 44x with that band removed from the screen;
    docs/physics/budget.md).  Required: the aliasing variance falls >= 10x (measured
    54.0 -> 8.3 nm, 42x; noise off, r0 = 0.3 m, CoG, 0.12 s)."""
    import caosweep.optics.atmosphere as atmosphere

    fc = 1 / (2 * small_cfg.telescope.diameter_m / (small_cfg.stage1.n_act - 1))
    original = atmosphere.fft_phase_screen

    def high_pass(n_px, pixel_m, r0_m, L0_m, rng, subharmonics=True):
        s = original(n_px, pixel_m, r0_m, L0_m, rng, subharmonics=subharmonics)
        f = np.abs(np.fft.fftfreq(n_px, pixel_m))
        low = (f[None, :] < fc) & (f[:, None] < fc)
        return np.fft.ifft2(np.where(low, 0, np.fft.fft2(s))).real

    monkeypatch.setattr(atmosphere, "fft_phase_screen", high_pass)
    base = apply_overrides(small_cfg, {"run.noise": False, "atmosphere.r0_m": 0.3,
                                       "stage1.sh.centroid": "cog",
                                       "run.divergence_factor": 100.0,
                                       "run.duration_s": 0.12, "run.burn_in_s": 0.04})
    # a fresh cache: the screens cache does not know about the filter
    plain = run_budget(base, cache_dir=tmp_path, stages=(1,)).sections["stage1"]
    stop = run_budget(apply_overrides(base, {"stage1.sh.spatial_filter_lambda_d": 1.0}),
                      cache_dir=tmp_path, stages=(1,)).sections["stage1"]
    assert stop["aliasing"].wfe_nm ** 2 < plain["aliasing"].wfe_nm ** 2 / 10, (
        plain["aliasing"].wfe_nm, stop["aliasing"].wfe_nm)
