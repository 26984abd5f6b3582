"""The analytic tier (caosweep.analytic, issue 18): each term against its closed form, the
one-mode limit against the Sec. 2 analysis, the image of a known PSD, the JobResult."""

import math

import numpy as np
import pytest
from conftest import SMALL_SYSTEM
from scipy import integrate, special

from caosweep.analytic import atmosphere as atm
from caosweep.analytic import noise as nz
from caosweep.analytic import psf as psfm
from caosweep.analytic.aliasing import alias_weights, alias_weights_measured
from caosweep.analytic.model import residual, simulate
from caosweep.analytic.setup import geometry
from caosweep.analytic.temporal import (
    Loops,
    make_tables,
    noise_gains,
    turbulence_line_power,
)
from caosweep.config import SystemConfig, apply_overrides
from caosweep.control.loops import CascadeParams, DoubleIntegratorParams
from caosweep.control.multirate import analyze, cascade_psds, sine_response_lines
from caosweep.control.spectra import SchematicZernikePSD, analysis_frequency_grid, default_grid
from caosweep.control.transfer import integrator_rtf


def small(**over):
    return apply_overrides(SystemConfig(), {**SMALL_SYSTEM, "run.duration_s": 0.3,
                                            "run.burn_in_s": 0.1, **over})


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("analytic-cache")


def _var_nm2(cfg, cache, final=False):
    res = residual(cfg, geometry(cfg, cache))
    return res.variance_m2(res.w_final if final else res.w_stage1) * 1e18


def _region_polar(cfg, stage, theta):
    """(fc / cos theta, KL radius) of the control region along theta in [0, pi/4]."""
    st, tel = cfg.stage(stage), cfg.telescope
    fc = (st.n_act - 1) / (2 * tel.diameter_m)
    rc = atm.kl_radius_lambda_d(st.n_modes, tel.obstruction_m / tel.diameter_m) \
        / tel.diameter_m
    return min(fc / math.cos(theta), rc)


# ---- atmosphere and fitting ------------------------------------------------------------

def test_von_karman_coefficient_is_0_023():
    assert atm.VK_COEFF == pytest.approx(0.02290, abs=2e-5)


def test_square_fitting_coefficient_closed_form():
    """Outside a square band |fx|, |fy| < 1/(2d): sigma^2 = a (d/r0)^(5/3) with
    a = 8 * 0.023 * (3/5) 2^(5/3) int_0^(pi/4) cos^(5/3) = 0.232 (Rigaut et al. 1998)."""
    c, _ = integrate.quad(lambda t: math.cos(t) ** (5 / 3), 0, math.pi / 4)
    a = 8 * atm.VK_COEFF * 0.6 * 2 ** (5 / 3) * c
    assert a == pytest.approx(0.232, abs=0.003)


def test_fitting_term_follows_the_d_over_r0_law(cache):
    """Frozen screens (wind 0), no noise, no aliasing: the stage-1 residual is the
    turbulence outside the control region (square of the DM and disk of the KL modes),
    up to the grid's Nyquist square.  Against the polar integral of the same region, and
    its coefficient a = sigma^2 / (d/r0)^(5/3) between the square's 0.232 and the
    inscribed disk's 0.275."""
    r0 = 0.2
    cfg = small(**{"atmosphere.wind_scale": 0.0, "run.noise": False,
                   "run.anti_aliasing": True, "run.stages": 1,
                   "atmosphere.r0_m": r0, "atmosphere.L0_m": 1e4})
    got = _var_nm2(cfg, cache) * 1e-18
    tel = cfg.telescope
    nyq = 0.5 / tel.pixel_m

    def radial(theta):
        lo, hi = _region_polar(cfg, 1, theta), nyq / math.cos(theta)
        val, _ = integrate.quad(lambda r: atm.von_karman_psd(r, r0, 1e4) * r, lo, hi,
                                limit=200)
        return val
    ref = 8 * integrate.quad(radial, 0, math.pi / 4, limit=200)[0]
    assert got == pytest.approx(ref, rel=0.02)
    d = tel.diameter_m / (cfg.stage1.n_act - 1)
    k2 = (2 * math.pi / 550e-9) ** 2
    # the infinite-band coefficient: add the part beyond the Nyquist square
    beyond = 8 * integrate.quad(lambda t: integrate.quad(
        lambda r: atm.von_karman_psd(r, r0, 1e4) * r, nyq / math.cos(t), np.inf)[0],
        0, math.pi / 4)[0]
    a = (got + beyond) * k2 / (d / r0) ** (5 / 3)
    assert 0.232 < a < 0.275


# ---- servo-lag ---------------------------------------------------------------------------

def test_servo_lag_of_one_frozen_layer(cache):
    """One layer (20 m/s), stage 1 alone single-rate at 250 Hz, g = 0.4, d = 2, no noise
    or aliasing: servo-lag = int_C1 W(f) |R(f . v)|^2 (1 - piston) d^2f (budget.md), by
    polar integration with analysis.integrator_rtf at the effective gain 0.4 x the SH
    centroid gain around the residual."""
    over = {"atmosphere.fractional_r0": [1.0], "atmosphere.altitude_m": [0.0],
            "atmosphere.wind_speed_mps": [20.0], "atmosphere.wind_direction_deg": [30.0],
            "stage1.rate_hz": 250.0, "stage2.rate_hz": 250.0, "stage1.gain": 0.4,
            "run.noise": False, "run.anti_aliasing": True, "run.stages": 1,
            "science.psf_every_steps": 3}
    cfg = small(**over)
    static = small(**over, **{"atmosphere.wind_scale": 0.0})
    got = _var_nm2(cfg, cache) - _var_nm2(static, cache)
    og1 = residual(cfg, geometry(cfg, cache)).sh_optical_gain   # effective gain 0.4 og1
    assert 0.0 < og1 <= 1.0
    a, tel = cfg.atmosphere, cfg.telescope
    v = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))]) * 20.0
    r = np.geomspace(1e-4, 2.0, 3000)
    th = np.linspace(0, 2 * np.pi, 1441)[:-1]
    rr, tt = np.meshgrid(r, th, indexing="ij")
    fx, fy = rr * np.cos(tt), rr * np.sin(tt)
    inside = atm.control_region(fx, fy, cfg, 1)
    rej = np.abs(integrator_rtf(fx * v[0] + fy * v[1], 250.0, 0.4 * og1, 2)) ** 2
    w = atm.von_karman_psd(rr, a.r0_m, a.L0_m) * (1 - atm.piston_filter(
        rr, tel.diameter_m, tel.obstruction_m))
    ref = np.trapezoid(np.trapezoid(np.where(inside, w * rej, 0) * rr, r, axis=0)) \
        * (th[1] - th[0]) * 1e18
    assert got == pytest.approx(ref, rel=0.05)


# ---- aliasing ----------------------------------------------------------------------------

def test_ideal_sh_aliases_fully_along_an_axis():
    """Rigaut et al. (1998): for an ideal mean-gradient SH and f along x, every alias
    (m, 0) comes back with weight exactly 1 (the sinc ratio cancels the gradient ratio)
    and the (m, n != 0) ones with weight 0."""
    d = 0.25
    gx, gy, a = alias_weights("shack-hartmann", np.array([0.3 / d]), np.array([0.0]), d, 3)
    on_axis = np.isclose(gy[:, 0], 0.0)
    assert np.allclose(a[on_axis, 0], 1.0, rtol=1e-12)
    assert np.allclose(a[~on_axis, 0], 0.0, atol=1e-20)


def test_measured_lenslet_response_is_the_gradient_at_low_frequency(cache):
    """The diffractive lenslet's response tends to the mean gradient times the centroid
    gain: K = 2 pi i g sinc(d gx) sinc(d gy) gain / pixel_scale for |g| <= 0.25 / d."""
    cfg = small()
    geo = geometry(cfg, cache)
    d = cfg.telescope.diameter_m / cfg.stage1.n_subap
    for g in (0.125 / d, 0.25 / d):
        kx, _ = geo.sh_response(np.array([g]), np.array([0.0]))
        ideal = 2 * np.pi * g * np.sinc(d * g) * geo.sh_gain / geo.sh_pixel_rad
        assert abs(kx[0].imag) == pytest.approx(ideal, rel=0.05)
        assert abs(kx[0].real) < 1e-6 * abs(kx[0].imag)


def test_sh_centroid_gain_table(cache):
    """The SH centroid gain around a residual, relative to the flat spot's: 1 for no
    residual and falling with the within-lenslet variance (spot broadening)."""
    geo = geometry(small(), cache)
    assert geo.sh_og[0] == pytest.approx(1.0, abs=0.01)
    assert np.all(np.diff(geo.sh_og) < 0.005) and geo.sh_og[-1] < 0.95
    assert geo.sh_optical_gain(0.0) == pytest.approx(geo.sh_og[0])


def test_centroid_noise_moments_closed_form():
    """centroid_noise_moments gives noise.sh_centroid_variance_px2 as a / N + b ron^2 /
    N^2, for both estimators, on a displaced Gaussian spot."""
    from caosweep.analytic.setup import centroid_noise_moments

    x = np.arange(6) - 2.5
    spot = np.exp(-((x[None, :] - 0.7) ** 2 + (x[:, None] + 0.3) ** 2) / 1.7)
    spot = spot / spot.sum() * 0.9
    energy = 0.9
    for est, expected in (("expected-flux", np.array([energy])), ("cog", None)):
        a, b = centroid_noise_moments(spot[None], expected)
        for n, ron in ((30.0, 0.0), (30.0, 1.5), (400.0, 3.0)):
            # the closed form per axis, averaged over x and y (the y axis is the transpose)
            ref = 0.5 * (nz.sh_centroid_variance_px2(spot, n, ron, est, energy)
                         + nz.sh_centroid_variance_px2(spot.T, n, ron, est, energy))
            assert a / n + b * ron ** 2 / n ** 2 == pytest.approx(ref, rel=1e-12)


def test_sh_centroid_noise_table_matches_monte_carlo(cache, rng):
    """The SH centroid noise variance around a residual, relative to the flat spot's
    (setup.sh_gain_table): 1 with no residual, growing with a small one (photons farther
    from the window centre; read-out part unchanged for the expected-flux centroid); and the
    model's factor (model.sh_noise_factor) at the residual of a stage-1 loop against a
    Monte Carlo of the physical SH's noisy minus noise-free slopes around random screens of
    that residual PSD, full lenslets, within 5 %."""
    from caosweep.analytic.model import sh_noise_factor
    from caosweep.analytic.setup import lenslet_variance_m2
    from caosweep.engine.calibration import _build_wfs
    from caosweep.optics.photometry import photons_per_subap_frame
    from caosweep.optics.pupil import make_pupil

    cfg = small(**{"run.stages": 1, "atmosphere.r0_m": 0.10, "stage1.gain": 0.5,
                   "star.mag_I": 6.0})
    geo = geometry(cfg, cache)
    assert geo.sh_nv_photon[0] == pytest.approx(1.0) and geo.sh_nv_ron[0] == pytest.approx(1.0)
    # rises with a small residual; at the largest ones light leaves the field stop (the
    # expected-flux denominator is fixed), so it need not keep rising
    assert geo.sh_nv_photon[1] > 1.05 and geo.sh_nv_photon.max() > 1.2
    assert np.allclose(geo.sh_nv_ron, 1.0)                     # expected-flux: fixed
    res = residual(cfg, geo)
    d = cfg.telescope.diameter_m / cfg.stage1.n_subap
    lv = lenslet_variance_m2(res.w_stage1, geo.freq_cpm, d, res.df_cpm)
    assert res.sh_noise_factor == pytest.approx(sh_noise_factor(cfg, geo, lv), rel=0.02)
    assert res.sh_noise_factor > 1.05
    tel = cfg.telescope
    pupil = make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px)
    sh, _ = _build_wfs(cfg, pupil, 1)
    n, nf = pupil.n, geo.n_fft
    ph, ron = photons_per_subap_frame(cfg, 1), cfg.stage1.ron_e
    full = np.isclose(sh.illumination[np.nonzero(sh.valid)], 1.0)
    full = np.concatenate([full, full])

    def noise_var(opd, k):
        clean = sh.slopes(sh.frame(opd, ph), ph)
        return np.mean([np.mean((sh.slopes(sh.frame(opd, ph, rng, ron), ph) - clean)[full]
                                ** 2) for _ in range(k)])
    flat = noise_var(np.zeros((n, n)), 400)
    around = []
    for _ in range(40):
        c = (rng.standard_normal((nf, nf)) + 1j * rng.standard_normal((nf, nf))) \
            * np.sqrt(res.w_stage1) * res.df_cpm
        around.append(noise_var(np.real(np.fft.ifft2(c))[:n, :n] * nf * nf, 10))
    assert float(np.mean(around)) / flat == pytest.approx(
        sh_noise_factor(cfg, geo, lv), rel=0.05)


def test_pyramid_optical_gain_table(cache):
    """The pyramid's optical gain around a residual, measured on the physical pyramid
    against the phase variances inside and outside stage 1's band: 1 for no residual,
    the coherent energy exp(-sigma^2) for a small in-band one (the theory of
    engine.optical_gains, Gaussian phase), far above it for a large one (the residual PSF
    modulates the pyramid), falling monotonically along both variances, also beyond the
    table."""
    geo = geometry(small(), cache)
    v, u, g = geo.pyr_og_var_rad2, geo.pyr_og_high_rad2, geo.pyr_og
    assert g.shape == (v.size, u.size) and v[0] == 0.0 and u[0] == 0.0
    assert g[0, 0] == pytest.approx(1.0, abs=1e-6)
    assert np.all(np.diff(g[:, 0]) < 0) and np.all(np.diff(g[0]) < 0)
    assert np.all(np.diff(g, axis=0) < 0.02) and np.all(np.diff(g, axis=1) < 0.02)  # 3 screens
    assert np.all(g > 0)
    i = int(np.flatnonzero(v == 0.25)[0])
    assert g[i, 0] == pytest.approx(math.exp(-0.25), rel=0.05)
    big = v >= 4.0
    assert np.all(g[big, 0] > 5 * np.exp(-v[big]))
    assert geo.pyramid_optical_gain(v[i], 0.0) == pytest.approx(g[i, 0])
    assert 0 < geo.pyramid_optical_gain(4 * v[-1]) < geo.pyramid_optical_gain(2 * v[-1]) \
        < g[-1, 0]
    assert 0 < geo.pyramid_optical_gain(1.0, 2 * u[-1]) < geo.pyramid_optical_gain(1.0, u[-1])


def _beat_amplitude(e, x, k_cpm):
    """Amplitude of the component ``cos / sin(2 pi k x)`` of the pupil vector ``e``."""
    c, s = np.cos(2 * np.pi * k_cpm * x), np.sin(2 * np.pi * k_cpm * x)
    return math.hypot(np.dot(e, c) / np.dot(c, c), np.dot(e, s) / np.dot(s, s))


def test_pyramid_even_error_is_second_order(cache):
    """The non-linear term's measurement, on the physical stage 2 (pyramid, modal
    reconstructor, DM): the even part of the signal of a residual beyond stage 2's
    control region (two sinusoids, 4 and 3 cycles per pupil; region radius 2.9) is second
    order in its amplitude (doubled: the low-order error x4, within 10 % at 0.05-0.1
    rad), where the odd part, the linear response, doubles.  (On this 6 x 6 pyramid a
    single sinusoid also gives a low-order even error, so the beat of the pair at 1 cycle
    per pupil is not isolated here; docs/ANALYTIC.md.)"""
    from caosweep.analytic.setup import pyramid_even_error_m
    from caosweep.engine.calibration import calibrate

    cfg = small()
    cal = calibrate(cfg, cache)
    st, pupil = cal.stage2, cal.pupil
    d = cfg.telescope.diameter_m
    n = pupil.n
    x1 = (np.arange(n) - (n - 1) / 2.0) * pupil.pixel_m
    xx = np.broadcast_to(x1[None, :], (n, n))[pupil.mask]
    shape = st.wavelength_m / (2 * np.pi) * (np.cos(2 * np.pi * 4 / d * xx)
                                             + np.cos(2 * np.pi * 3 / d * xx + 0.3))

    def odd(opd):
        s = 0.5 * (st.wfs.measure(opd, 1.0) - st.wfs.measure(-opd, 1.0))
        return st.dm.surface_m(st.commands(st.reconstruct(s)))
    for k in (1.0, 2.0):
        e1 = _beat_amplitude(pyramid_even_error_m(st, 0.05 * shape), xx, k / d)
        e2 = _beat_amplitude(pyramid_even_error_m(st, 0.1 * shape), xx, k / d)
        assert e2 / e1 == pytest.approx(4.0, rel=0.1)
        o1 = _beat_amplitude(odd(0.05 * shape), xx, k / d)
        o2 = _beat_amplitude(odd(0.1 * shape), xx, k / d)
        assert o2 / o1 == pytest.approx(2.0, rel=0.05)


def test_pyramid_nonlinear_table_and_term(cache):
    """The even-error table (measured on the physical stage 2 around screens of the
    residual beyond stage 2's region): positive and finite; normalised by the squared
    variance it is nearly constant at small variances (second order) and falls at large
    ones (saturation), so the error itself grows with the variance; nothing without a
    residual.  In the model the term raises the CAO residual inside stage 2's region only
    (the stage-1 residual and the rest unchanged)."""
    import caosweep.analytic.model as mdl

    cfg = small(**{"run.stages": 2, "stage1.gain": 0.5, "stage2.gain": 0.5})
    geo = geometry(cfg, cache)
    t, vb, vo = geo.pyr_nl, geo.pyr_nl_between_rad2, geo.pyr_nl_out_rad2
    assert t.shape == (vb.size, vo.size, geo.pyr_nl_cpm.size)
    assert np.all(np.isfinite(t)) and np.all(t > 0)
    low = t[:2, :2].mean(axis=(0, 1))
    assert np.all(np.abs(np.log(t[0, 0] / t[1, 1])) < np.log(2.0))
    assert np.all(t[-1, -1] < low)
    f = geo.pyr_nl_cpm[:2]
    e = [geo.pyramid_nonlinear_psd(v, v, f) for v in (0.05, 0.2, 0.8)]
    assert np.all(e[0] < e[1]) and np.all(e[1] < e[2])
    assert np.all(geo.pyramid_nonlinear_psd(0.0, 0.0, f) == 0)
    with_nl = residual(cfg, geo)
    try:
        mdl.PYRAMID_NONLINEAR = False
        without = residual(cfg, geo)
    finally:
        mdl.PYRAMID_NONLINEAR = True
    assert "nonlinear2" in with_nl.terms and "nonlinear2" not in without.terms
    np.testing.assert_array_equal(with_nl.w_stage1, without.w_stage1)
    nl = with_nl.terms["nonlinear2"]
    assert np.all(nl >= 0) and nl.max() > 0
    h, df = with_nl.half_width_px, with_nl.df_cpm
    k = np.arange(-h, h + 1) * df
    fy, fx = np.meshgrid(k, k, indexing="ij")
    near = np.zeros(fx.shape, bool)              # a corner of the cell in stage 2's region
    for sx in (-0.5, 0.5):
        for sy in (-0.5, 0.5):
            near |= atm.control_region(fx + sx * df, fy + sy * df, cfg, 2)
    assert np.all(nl[~near] == 0) and np.all(nl[near] >= 0)
    idx = np.arange(-h, h + 1) % geo.n_fft
    crop = np.ix_(idx, idx)
    np.testing.assert_array_equal(with_nl.w_final[crop][~near], without.w_final[crop][~near])
    assert with_nl.variance_m2(with_nl.w_final) > without.variance_m2(without.w_final)


def test_pyramid_optical_gain_per_frequency(cache):
    """The per-frequency OG table (the same probes per frequency): 1 at every probe for no
    residual (the small-signal limit of the flat calibration); around a large in-band
    residual it is lowest at the lowest probe frequency and highest at the highest (the
    residual PSF modulates the pyramid, which lowers the low orders most: Chambouleyron et
    al. 2020); the mean over the probes
    is the scalar table."""
    geo = geometry(small(), cache)
    gf = geo.pyr_og_f
    assert gf.shape == geo.pyr_og.shape + (geo.pyr_og_f_cpm.size,)
    np.testing.assert_allclose(gf[0, 0], 1.0, atol=1e-6)
    np.testing.assert_allclose(gf.mean(axis=2), geo.pyr_og, rtol=1e-12)
    i = int(np.flatnonzero(geo.pyr_og_var_rad2 >= 2.0)[0])
    row = gf[i, 0]                 # 3 screens on a 6 x 6 pyramid: not monotonic between
    assert np.argmin(row) == 0 and np.argmax(row) == row.size - 1
    bands = geo.pyramid_optical_gain_bands(geo.pyr_og_var_rad2[i], 0.0)
    np.testing.assert_allclose(bands, gf[i, 0], rtol=1e-12)


def test_banded_stage2_with_equal_gains_is_the_scalar_model(cache, monkeypatch):
    """The stage-2 loop per frequency band, every band given the scalar OG, is the
    one-OG model (the bands' assembly loses nothing); with the measured per-band OG the
    low-order band has the lowest OG."""
    import caosweep.analytic.model as mdl
    from caosweep.analytic.setup import Geometry

    cfg = small(**{"run.stages": 2, "stage1.gain": 0.5, "stage2.gain": 0.5})
    geo = geometry(cfg, cache)
    banded = residual(cfg, geo)
    assert banded.optical_gain_bands is not None and banded.optical_gain_bands.size > 1
    assert np.argmin(banded.optical_gain_bands) == 0
    monkeypatch.setattr(Geometry, "pyramid_optical_gain_bands",
                        lambda self, a, b=0.0: np.full(self.pyr_og_f.shape[2],
                                                       self.pyramid_optical_gain(a, b)))
    equal = residual(cfg, geo)
    monkeypatch.setattr(mdl, "PER_FREQUENCY_OG", False)
    scalar = residual(cfg, geo)
    assert scalar.optical_gain_bands is None
    assert equal.optical_gain == pytest.approx(scalar.optical_gain, rel=1e-9)
    np.testing.assert_allclose(equal.w_final, scalar.w_final, rtol=1e-9,
                               atol=1e-12 * scalar.w_final.max())


def test_faint_star_cao_has_a_finite_optical_gain_fixed_point(cache):
    """At a faint star the CAO residual exceeds 2 rad RMS at the pyramid wavelength, where
    exp(-sigma^2) < 1e-2 (the old model had no fixed point there): the job is "ok", finite,
    and its optical gain is the table's value at its own final residual (fixed point)."""
    from caosweep.config import BANDS_M

    cfg = small(**{"star.mag_I": 12.0, "run.stages": 2, "stage1.gain": 0.1,
                   "stage2.gain": 0.05})
    geo = geometry(cfg, cache)
    res = residual(cfg, geo)
    from caosweep.analytic.setup import stage1_band

    k = (2 * np.pi / BANDS_M[cfg.beam.band(2)][0]) ** 2 * res.df_cpm ** 2
    wp = res.w_final * res.piston_weight
    band = stage1_band(cfg, geo.freq_cpm)
    v_in, v_out = float(np.sum(wp[band])) * k, float(np.sum(wp[~band])) * k
    assert math.exp(-(v_in + v_out)) < 1e-2
    assert res.optical_gain == pytest.approx(geo.pyramid_optical_gain(v_in, v_out), rel=0.03)
    r = simulate(cfg, cache)
    assert r.status == "ok" and math.isfinite(r.wfe_nm) and r.wfe_nm > 0


@pytest.mark.slow
def test_faint_star_cao_matches_a_short_physical_run():
    """Full system, r0 0.157, I = 10, grey 80/20, gains 0.1 / 0.05 (the analytic optima):
    the analytic CAO WFE is finite and within 15 % of a 0.3-s physical run (seed 1; measured
    296 / 326 nm) and so is stage 1's (309 / 299 nm).  About 20 s with the calibration and
    the analytic set-up in the default cache ($CAOSWEEP_CACHE)."""
    from caosweep.engine.loop import simulate as physical

    cfg = apply_overrides(SystemConfig(), {
        "atmosphere.r0_m": 0.157, "star.mag_I": 10.0, "beam.mode": "grey", "beam.split": 0.8,
        "stage1.gain": 0.1, "stage2.gain": 0.05, "run.duration_s": 0.3, "run.burn_in_s": 0.1,
        "run.seed": 1})
    a, p = simulate(cfg), physical(cfg)
    assert a.status == p.status == "ok" and math.isfinite(a.wfe_nm)
    assert a.wfe_nm == pytest.approx(p.wfe_nm, rel=0.15)
    assert a.wfe_stage1_nm == pytest.approx(p.wfe_stage1_nm, rel=0.15)


def test_no_correction_is_reported_diverged(cache):
    """A residual no better than run.divergence_factor x the turbulence is "diverged", as
    the physical path's "no correction" test."""
    cfg = small(**{"star.mag_I": 7.0, "run.divergence_factor": 0.05})
    r = simulate(cfg, cache)
    assert r.status == "diverged" and "no correction" in r.message


@pytest.mark.parametrize("shift", [(1, 0), (-1, 0), (1, 1)])
def test_sh_aliasing_weight_matches_the_diffractive_sensor(shift, cache):
    """A small sinusoid at g = f + (m, n)/d through the full physical Shack-Hartmann, its
    slopes fitted by least squares with the in-band response at f: the recovered power is
    the weight a_mn(f) = |K(f)* . K(g)|^2 / |K(f)|^4 of aliasing.alias_weights_measured
    (the lenslet response measured once on a 4 x 4 SH; within 10 %: edge lenslets and
    interpolation).  The geometric model (Rigaut et al.) would give 0.72, 0.57, 0.013."""
    from caosweep.engine.calibration import _build_wfs
    from caosweep.optics.pupil import make_pupil

    cfg = small()
    geo = geometry(cfg, cache)
    tel = cfg.telescope
    pupil = make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px)
    sh, lam = _build_wfs(cfg, pupil, 1)
    d = sh.subap_m
    f = np.array([0.23 / d, 0.11 / d])
    g = f + np.array(shift) / d
    n = pupil.n
    x = (np.arange(n) - (n - 1) / 2) * pupil.pixel_m
    xx, yy = np.meshgrid(x, x)
    amp_m = 0.02 * lam / (2 * np.pi)
    opd = amp_m * np.cos(2 * np.pi * (g[0] * xx + g[1] * yy))
    slopes = sh.slopes(sh.frame(opd, 1.0), 1.0)
    iy, ix = np.nonzero(sh.valid)
    full = np.isclose(sh.illumination[iy, ix], 1.0)
    xc = (ix - (sh.n_subap - 1) / 2) * d
    yc = (iy - (sh.n_subap - 1) / 2) * d
    ph = 2 * np.pi * (f[0] * xc + f[1] * yc)
    kx, ky = geo.sh_response(f[:1], f[1:])
    cols = []
    for z in (np.exp(1j * ph), -1j * np.exp(1j * ph)):      # cos and sin at f
        cols.append(np.concatenate([(kx[0] * z).real[full], (ky[0] * z).real[full]]))
    nv = sh.n_valid
    y = np.concatenate([slopes[:nv][full], slopes[nv:][full]])
    coef, *_ = np.linalg.lstsq(np.stack(cols, 1), y, rcond=None)
    measured = float(np.sum(coef ** 2)) / amp_m ** 2
    gx, gy, a = alias_weights_measured(geo.sh_response, f[:1], f[1:], d, order=1)
    k = int(np.argmin(np.hypot(gx[:, 0] - g[0], gy[:, 0] - g[1])))
    assert measured == pytest.approx(float(a[k, 0]), rel=0.10)


def test_pyramid_alias_weight_is_bounded_by_the_pixel_sinc():
    """For the flat (sign) pyramid response the weight is the pixel-sinc ratio squared
    times a sign factor in [0, 1] (Verinaud 2004): never above the SH's for the same g
    direction when f and g share signs."""
    d = 0.5
    f = np.array([0.3 / d]), np.array([0.2 / d])
    gx, gy, a = alias_weights("pyramid", *f, d, order=1)
    ratio = (np.sinc(d * gx) * np.sinc(d * gy) / (np.sinc(d * f[0]) * np.sinc(d * f[1]))) ** 2
    assert np.all(a <= ratio + 1e-12)
    assert np.all(a >= 0)


# ---- noise -------------------------------------------------------------------------------

def test_sh_centroid_noise_matches_monte_carlo(rng):
    """Photon + read noise of the expected-flux centroid on the physical SH frames (flat
    wavefront, full lenslets) against noise.sh_centroid_variance_px2."""
    from caosweep.analytic.setup import _sh_constants
    from caosweep.engine.calibration import _build_wfs
    from caosweep.optics.pupil import make_pupil

    cfg = small()
    tel = cfg.telescope
    pupil = make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px)
    sh, _ = _build_wfs(cfg, pupil, 1)
    spot, energy, _ = _sh_constants(sh, pupil)
    full = np.isclose(sh.frame(np.zeros((pupil.n,) * 2), 1.0).sum(axis=(1, 2)), spot.sum())
    photons, ron = 40.0, 0.5
    s = np.array([sh.slopes(sh.frame(np.zeros((pupil.n,) * 2), photons, rng, ron), photons)
                  for _ in range(60)])
    nv = sh.n_valid
    sx = s[:, :nv][:, full]
    got = float(np.var(sx))
    pred = nz.sh_centroid_variance_px2(spot, photons, ron, "expected-flux", energy)
    assert got == pytest.approx(pred, rel=0.06)


def test_pyramid_signal_noise_matches_monte_carlo(rng):
    from caosweep.engine.calibration import _build_wfs
    from caosweep.optics.pupil import make_pupil

    cfg = small()
    tel = cfg.telescope
    pupil = make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px)
    pyr, _ = _build_wfs(cfg, pupil, 2)
    t = float(pyr.images(np.zeros((pupil.n,) * 2)).sum(axis=0)[pyr.valid].mean())
    photons, ron = 30.0, 0.5
    s = np.array([pyr.measure(np.zeros(pupil.n_valid), photons, rng, ron)
                  for _ in range(1500)])
    got = float(np.var(s, axis=0).mean())
    assert got == pytest.approx(nz.pyramid_signal_variance(photons, ron, t), rel=0.06)


def test_noise_gains_closed_forms():
    """int |N|^2 df / F = g (1 + g) / ((1 - g)(2 + g)) for d = 2 (both stages), and the
    stage-1 noise through the cascade equals analysis.cascade_psds' term."""
    loops = Loops(1000.0, 4000.0, 0.4, 0.6, 2, 2)
    alone, cao, two = noise_gains(loops)
    assert alone == pytest.approx(0.4 * 1.4 / (0.6 * 2.4), rel=1e-3)
    assert two == pytest.approx(0.6 * 1.6 / (0.4 * 2.6), rel=1e-3)
    p = CascadeParams(gain1=0.4, gain2=0.6, noise_var1=1.0)
    c = cascade_psds(analysis_frequency_grid(1000.0, 4000.0, 3000), p,
                        lambda f: np.zeros_like(np.asarray(f, float)))
    assert cao == pytest.approx(c.variance("residual"), rel=2e-3)


def test_sh_noise_term_in_the_pipeline(cache):
    """Stage 1 alone, static screens, no aliasing: the noise term is
    sigma_c^2 d^2 ng1 int_C1 d^2f / |K(f)|^2 (Rigaut et al. 1998 with the measured lenslet
    response K; sigma_c the centroid noise around the residual (the flat spot's times the
    noise factor) over the SH centroid gain og1 around the residual,
    ng1 at the gain 0.4 og1) with the piston filter, by polar integration (the piston cell
    excluded)."""
    from caosweep.analytic.model import _sh_sigma_px

    base = {"atmosphere.wind_scale": 0.0, "run.anti_aliasing": True, "run.stages": 1,
            "star.mag_I": 9.0, "stage1.gain": 0.4}
    cfg = small(**base)
    got = _var_nm2(cfg, cache) - _var_nm2(small(**base, **{"run.noise": False}), cache)
    geo = geometry(cfg, cache)
    res = residual(cfg, geo)
    og1 = res.sh_optical_gain
    sig = _sh_sigma_px(cfg, geo) * math.sqrt(res.sh_noise_factor) / og1
    ng = noise_gains(Loops(1000.0, 4000.0, 0.4 * og1, 0.5, 2, 2, stages=1))[0]
    d = cfg.telescope.diameter_m / cfg.stage1.n_subap
    df = float(geo.freq_cpm[1])
    tel = cfg.telescope

    def radial(theta):
        def f(r):
            kx, ky = geo.sh_response(np.array([r * math.cos(theta)]),
                                     np.array([r * math.sin(theta)]))
            pw = 1 - atm.piston_filter(r, tel.diameter_m, tel.obstruction_m)
            return pw * r / float(np.abs(kx[0]) ** 2 + np.abs(ky[0]) ** 2)
        val, _ = integrate.quad(f, df / math.sqrt(math.pi), _region_polar(cfg, 1, theta),
                                limit=200)
        return val
    ref = 8 * integrate.quad(radial, 0, math.pi / 4, limit=100)[0] * sig ** 2 * d ** 2 \
        * ng * 1e18
    assert got == pytest.approx(ref, rel=0.06)


# ---- the one-mode limit: the Sec. 2 analysis ---------------------------------------------

@pytest.mark.parametrize("f0", [40.0, 940.0, 1700.0])
def test_line_power_equals_the_sec2_sine_response(f0):
    """A cosine a cos(2 pi f0 t): residual power sum |c|^2 of analysis.sine_response_lines
    = (H(f0) + H(-f0)) / 4 with the T2 average (the Sec. 2 convention)."""
    p = CascadeParams(gain1=0.5, gain2=0.5)
    _, c = sine_response_lines(f0, p)
    loops = Loops(1000.0, 4000.0, 0.5, 0.5, 2, 2)
    h = turbulence_line_power(np.array([f0, -f0]), loops, t2_average=True)
    assert h.sum() / 4 == pytest.approx(float(np.sum(np.abs(c) ** 2)), rel=1e-10)


def test_mode_variance_equals_the_sec2_analysis():
    """For the radial-order-3 schematic PSD with noise 4e-4 per stage: int S H_cao df +
    s1 ng1_cao + s2 ng2 = analysis.analyze().var_residual_cao (the exact LPTV residual),
    and int S H_stage1 = the stage-2 input variance (inter-sampling lines included)."""
    psd = SchematicZernikePSD()
    p = CascadeParams(gain1=0.5, gain2=0.5, noise_var1=4e-4, noise_var2=4e-4)
    s = analyze(p, DoubleIntegratorParams(), psd)
    loops = Loops(1000.0, 4000.0, 0.5, 0.5, 2, 2)

    def var(with2):
        def f(x):
            return psd(x) * turbulence_line_power(np.array([x]), loops, True, with2)[0]
        edges = [0, psd.cutoff_hz, 10, 100, 1000, 2000, 6000, 20000, 50000]
        return 2 * sum(integrate.quad(f, a, b, limit=400, epsrel=1e-9)[0]
                       for a, b in zip(edges[:-1], edges[1:]))
    _, cao, two = noise_gains(loops)
    total = var(True) + 4e-4 * cao + 4e-4 * two
    assert total == pytest.approx(s.var_residual_cao, rel=2e-3)
    c = cascade_psds(default_grid(1000.0, 4000.0, psd),
                        CascadeParams(gain1=0.5, gain2=0.5), psd)
    assert var(False) == pytest.approx(c.variance("stage2_input"), rel=2e-3)


def test_tables_interpolate_the_direct_evaluation():
    loops = Loops(1000.0, 4000.0, 0.45, 0.35, 2, 3)
    tab = make_tables(loops, 600.0)
    f = np.random.default_rng(3).uniform(-600, 600, 200)
    direct = turbulence_line_power(f, loops)
    assert np.allclose(tab("h_cao", f), direct, rtol=2e-3, atol=1e-6 * direct.max())


def test_kept_responses_are_the_control_transfer_functions_bit_for_bit():
    """The tables' kept z^-1 / hold responses (temporal._ntf, _rtf, _hold) give exactly the
    numbers of control.transfer and control.multirate, on a first and a repeated call."""
    from caosweep.analytic import temporal as tm
    from caosweep.control.multirate import hold_response
    from caosweep.control.transfer import integrator_ntf

    f = np.linspace(-1700.0, 1700.0, 801)
    for _ in range(2):
        for g, d in ((0.0, 2), (0.4, 2), (0.7, 3)):
            assert np.array_equal(tm._ntf(f, 1000.0, g, d), integrator_ntf(f, 1000.0, g, d))
            assert np.array_equal(tm._rtf(f, 4000.0, g, d), integrator_rtf(f, 4000.0, g, d))
        assert np.array_equal(tm._hold(f - 1000.0, 1000.0, 4000.0),
                              hold_response(f - 1000.0, 1000.0, 4000.0))


def test_kept_lines_follow_the_table():
    """model._kept_lines (results kept with the table they interpolated) equals the direct
    interpolation bit for bit, and a table of other values (another gain) is not served
    the kept result."""
    from caosweep.analytic import model
    from caosweep.analytic.kernels import interp_lines

    rng = np.random.default_rng(5)
    fx, fy = rng.uniform(-30, 30, (2, 500))
    vel = np.array([[10.0, 3.0], [-5.0, 12.0]])
    wl = np.array([0.7, 0.3])
    key = ("test_kept_lines", rng.random())
    for gain2 in (0.3, 0.5, 0.3):
        tab = make_tables(Loops(1000.0, 4000.0, 0.4, gain2, 2, 2), 800.0)
        for name in ("h_cao", "q2", "m1"):
            kept = model._kept_lines(key, tab, name, fx, fy, vel, wl)
            assert np.array_equal(kept, interp_lines(tab.f_hz, getattr(tab, name), fx, fy,
                                                     vel, wl))


def test_a_result_does_not_depend_on_what_ran_before(cache):
    """The values kept between configurations (model._MEMO, _LINES, _STAGE1_MEMO,
    temporal._KEPT) change no number: a CAO job run first in a fresh state and after other
    jobs (other gains, r0, flux, stage 1 alone) gives the same result."""
    from caosweep.analytic import model
    from caosweep.analytic import temporal as tm

    def fresh():
        for d in (model._MEMO, model._LINES, model._STAGE1_MEMO, tm._KEPT):
            d.clear()

    cfg = small(**{"run.stages": 2, "star.mag_I": 8.0, "stage1.gain": 0.4,
                   "stage2.gain": 0.3})
    fresh()
    first = simulate(cfg, cache_dir=cache)
    fresh()                              # the others first, then cfg
    for over in ({"stage2.gain": 0.6}, {"atmosphere.r0_m": 0.1}, {"run.stages": 1},
                 {"star.mag_I": 5.0}, {"stage1.gain": 0.2}):
        simulate(apply_overrides(cfg, over), cache_dir=cache)
    after = simulate(cfg, cache_dir=cache)
    assert first.status == after.status == "ok"
    for name in ("wfe_stage1_nm", "wfe_nm", "strehl", "contrast_40mas"):
        assert getattr(after, name) == pytest.approx(getattr(first, name), rel=1e-12)
    np.testing.assert_allclose(after.coronagraphic_psf, first.coronagraphic_psf, rtol=0,
                               atol=1e-12 * first.coronagraphic_psf.max())


# ---- image --------------------------------------------------------------------------------

def test_single_sinusoid_gives_two_speckles(cache):
    """OPD a cos(2 pi f0 x), f0 = 5 cycles per pupil, phase amplitude 0.1 rad: two
    speckles at +-5 lambda/D of height J1(0.1)^2 (to 0.5 %: the Gaussian model gives
    exp(-phi^2/2) I1(phi^2/2)), PSF peak J0(0.1)^2, on axis only the second order."""
    cfg = small()
    geo = geometry(cfg, cache)
    df = float(geo.freq_cpm[1])
    n = geo.n_fft
    lam = cfg.science.wavelength_m
    phi = 0.1
    a = phi * lam / (2 * np.pi)
    k0 = round(5.0 / cfg.telescope.diameter_m / df)
    w = np.zeros((n, n))
    w[0, k0] = w[0, -k0] = a ** 2 / 4 / df ** 2
    psf, coro, s2 = psfm.images(w, df, lam, geo)
    h = geo.half_width_px
    assert s2 == pytest.approx(phi ** 2 / 2, rel=1e-9)
    iy, ix = np.unravel_index(np.argmax(coro), coro.shape)
    assert iy == h and abs(ix - h) == k0
    sep = geo.radius_lambda_d[iy, ix]
    assert sep == pytest.approx(5.0)
    assert coro[h, h + k0] == pytest.approx(special.j1(phi) ** 2, rel=5e-3)
    assert coro[h, h - k0] == pytest.approx(coro[h, h + k0], rel=1e-9)
    assert psf.max() == pytest.approx(special.j0(phi) ** 2, rel=5e-3)
    assert coro[h, h] < 1.1 * (phi ** 2 / 4) ** 2      # second order only


# ---- the job ------------------------------------------------------------------------------

def test_coronagraph_matches_a_monte_carlo_of_the_physical_camera(cache):
    """psf.images' perfect coronagraph (the per-frame projection of Cavarroc et al. 2006,
    exact for Gaussian phase) against the mean of the physical camera's
    (optics.science.reference_images) coronagraphic images of 400 random screens of the same
    discrete PSD (a steep ``|f|^-11/3`` one, 0.3 rad^2): within 4 % at 2-8 lambda/D, where
    the mean-field subtraction ``DFT[acorr (G - exp(-B(0)))]`` is 30-40 % high at 4-6."""
    from caosweep.optics.pupil import make_pupil
    from caosweep.optics.science import contrast_curve, make_science_camera

    cfg = small()
    geo = geometry(cfg, cache)
    tel, sci = cfg.telescope, cfg.science
    pupil = make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px)
    cam = make_science_camera(pupil, sci.wavelength_m, sci.sampling_px_per_lambda_d,
                              sci.field_lambda_d)
    nf, n, f = geo.n_fft, pupil.n, geo.freq_cpm
    df = float(f[1])
    fy, fx = np.meshgrid(f, f, indexing="ij")
    r = np.hypot(fx, fy)
    k2 = (2 * np.pi / sci.wavelength_m) ** 2
    shape = np.where(r > 0, np.where(r > 0, r, 1.0) ** (-11 / 3), 0.0)
    w = shape / (shape.sum() * df ** 2 * k2) * 0.3
    _, coro, b0 = psfm.images(w, df, sci.wavelength_m, geo)
    assert b0 == pytest.approx(0.3, rel=1e-9)
    rng = np.random.default_rng(2)
    acc = 0.0
    for _ in range(400):
        c = (rng.standard_normal((nf, nf)) + 1j * rng.standard_normal((nf, nf))) \
            * np.sqrt(w) * df
        acc = acc + cam.reference_images(np.real(np.fft.ifft2(c))[:n, :n] * nf * nf)[1]
    seps = (2.0, 3.0, 4.0, 6.0, 8.0)

    def curve(img):
        sep, _, mean = contrast_curve(img, 1.0, geo.radius_lambda_d,
                                      width_lambda_d=sci.annulus_width_lambda_d,
                                      r_max_lambda_d=sci.field_lambda_d)
        return np.interp(seps, sep, mean)
    mc = curve(acc / 400)
    assert np.allclose(curve(coro) / mc, 1.0, atol=0.04)
    b = np.fft.ifft2(w).real * nf * nf * df * df * k2
    h = geo.half_width_px
    idx = np.arange(-h, h + 1) % nf
    mean_field = (np.fft.fft2(geo.acorr * (np.exp(b - b0) - np.exp(-b0))).real
                  / geo.n_valid ** 2)[np.ix_(idx, idx)]
    assert np.max(curve(mean_field) / mc) > 1.25


def test_simulate_returns_the_physical_json_keys(cache):
    from caosweep.engine.result import JobResult

    cfg1, cfg2 = small(**{"run.stages": 1}), small()
    r1, r2 = simulate(cfg1, cache), simulate(cfg2, cache)
    assert isinstance(r2, JobResult) and r2.status == "ok"
    keys = set(r2.summary())
    assert {"wfe_nm", "wfe_stage1_nm", "wfe_stage2_nm", "strehl", "contrast",
            "contrast_mean", "contrast_40mas", "annulus_mean_contrast",
            "separation_lambda_d"} <= keys
    assert r2.wfe_stage1_nm == pytest.approx(r1.wfe_nm, rel=1e-12)
    assert r2.wfe_nm < r1.wfe_nm < r1.wfe_turbulence_nm
    assert r2.contrast_mean[3] < r1.contrast_mean[3]        # 2 lambda/D
    assert np.all(r2.contrast > 0) and 0 < r2.strehl < 1
    assert set(r2.annulus_mean_contrast) == {"A1", "A2", "A3"}


def test_unstable_gain_is_reported_diverged(cache):
    r = simulate(small(**{"stage1.gain": 1.2}), cache)
    assert r.status == "diverged" and math.isnan(r.wfe_nm)


# ---- interfaces ---------------------------------------------------------------------------

def test_cli_simulate_fidelity_analytic_json_keys(cache, monkeypatch):
    """``cao-sweep simulate --fidelity analytic --json`` prints the physical path's keys."""
    import json

    from conftest import run_cli

    from caosweep.engine.result import JobResult

    monkeypatch.setenv("CAOSWEEP_CACHE", str(cache))
    sets = [a for k, v in SMALL_SYSTEM.items() for a in ("--set", f"{k}={v}")]
    code, out, err = run_cli(["simulate", "--fidelity", "analytic", "--mag", "6",
                              "--duration", "0.3", "--json", *sets])
    assert code == 0, err
    doc = json.loads(out)
    expected = set(JobResult(**{f: None for f in ("status", "message", "diverged_at_s",
                                                  "stages", "seed", "wfe_turbulence_nm",
                                                  "wfe_stage1_nm", "wfe_stage2_nm",
                                                  "wfe_nm",
                                                  "stage1_photons_per_subap_frame",
                                                  "stage2_photons_per_subap_frame",
                                                  "gain1", "gain2", "contrast",
                                                  "contrast_mean", "contrast_40mas")},
                             separation_lambda_d=np.zeros(0)).summary())
    assert set(doc) == expected
    assert doc["status"] == "ok" and doc["wfe_nm"] > 0 and len(doc["contrast_mean"]) > 10
    code, _, err = run_cli(["simulate", "--fidelity", "slow", "--json", *sets])
    assert code != 0 and "run.fidelity" in err


def test_sweep_with_analytic_fidelity_and_gain_searches(tmp_path, cache, monkeypatch):
    """``[sweep] fidelity = "analytic"``: the gain searches and the grid run through the
    analytic tier; every job is ok and the grid uses the searched optima."""
    from conftest import small_spec_text

    from caosweep.store import hdf5
    from caosweep.sweep.executor import SweepRunner
    from caosweep.sweep.spec import parse_spec_text

    monkeypatch.setenv("CAOSWEEP_CACHE", str(cache))
    text = small_spec_text(axes="mag = [5.0, 9.0]\nstages = [1, 2]\ngain1_factor = [1.0]\n"
                                "gain2_factor = [1.0]", duration=0.3,
                           extra_sweep='fidelity = "analytic"\ngain_search1 = [0.1, 0.3, 0.5]'
                                       '\ngain_search2 = [0.1, 0.3, 0.5]')
    spec = parse_spec_text(text, "s.toml")
    out = tmp_path / "a.h5"
    SweepRunner(spec, out, n_jobs=1, cache_dir=str(cache)).run()
    table = hdf5.read_table(out)
    assert len(table) >= 4 + 6 and set(table["status"]) == {"ok"}
    from caosweep.store.heatmaps import _fresh
    with hdf5.open_read(out) as f:      # /heatmaps written at the end (not every record)
        assert "heatmaps" in f and _fresh(f)
    grid = table[table["kind"] == "grid"]
    searched1 = table[table["kind"] == "search1"]
    for mag in (5.0, 9.0):
        s = searched1[searched1["mag"] == mag]
        best = s.loc[s["wfe_nm"].idxmin(), "gain1"]
        assert set(grid[grid["mag"] == mag]["gain1"]) == {best}


def test_cli_run_fidelity_analytic(tmp_path, cache):
    """``cao-sweep run SPEC --fidelity analytic`` overrides a physical spec end to end: the
    gain searches and the grid are analytic jobs (ok, finite, milliseconds of loop), the
    results file records the fidelity, and outputs the analytic tier cannot give are
    refused with a one-line error naming the key (not computed by the physical path)."""
    from conftest import run_cli, small_spec_text

    from caosweep.store import hdf5

    spec = tmp_path / "s.toml"
    spec.write_text(small_spec_text(
        axes="mag = [5.0, 10.0]\nstages = [1, 2]\ngain1_factor = [1.0]\ngain2_factor = [1.0]",
        duration=0.3, extra_sweep="gain_search1 = [0.1, 0.5]\ngain_search2 = [0.05, 0.5]"))
    out = tmp_path / "a.h5"
    env = {"CAOSWEEP_CACHE": cache}
    code, stdout, err = run_cli(["run", spec, "--fidelity", "analytic", "--out", out,
                                 "--backend", "sequential", "-q"], env=env)
    assert code == 0, err
    assert hdf5.read_attrs(out)["fidelity"] == "analytic"
    table = hdf5.read_table(out)
    assert set(table["kind"]) == {"grid", "search1", "search2"}
    assert set(table["status"]) == {"ok"} and np.all(np.isfinite(table["wfe_nm"]))
    assert np.all(table["loop_wall_s"] == 0.0)               # no closed loop ran
    for o in ("speckle", "optical_gains", "budget"):
        bad = tmp_path / f"{o}.toml"
        bad.write_text(spec.read_text().replace("gain_search1", f'outputs = ["{o}"]\n'
                                                "gain_search1"))
        code, _, err = run_cli(["run", bad, "--fidelity", "analytic", "--out",
                                tmp_path / f"{o}.h5", "--dry-run"], env=env)
        assert code != 0 and "sweep.outputs" in err and repr(o) in err
        assert len(err.strip().splitlines()) == 1


def test_report_overlays_two_fidelities(tmp_path, cache):
    """``cao-sweep report A.h5 --compare B.h5``: the same tiny sweep run physical (A) and
    analytic (B) gives the figure "fidelity overlay" (PNG + CSV holding both fidelities'
    WFE against magnitude and contrast_mean curves); without --compare it is listed as not
    drawn; a missing --compare file is a one-line error."""
    import pandas as pd
    from conftest import run_cli, small_spec_text

    spec = tmp_path / "s.toml"
    spec.write_text(small_spec_text(axes="mag = [5.0, 8.0]\nstages = [1, 2]", duration=0.03))
    env = {"CAOSWEEP_CACHE": cache}
    a, b = tmp_path / "phys.h5", tmp_path / "ana.h5"
    for out, extra in ((a, []), (b, ["--fidelity", "analytic"])):
        code, _, err = run_cli(["run", spec, "--out", out, "--backend", "sequential", "-q",
                                *extra], env=env)
        assert code == 0, err
    code, stdout, err = run_cli(["report", a, "--compare", b, "--out", tmp_path / "rep"])
    assert code == 0, err
    df = pd.read_csv(tmp_path / "rep" / "fidelity_overlay.csv")
    assert (tmp_path / "rep" / "fidelity_overlay.png").exists()
    assert set(df["fidelity"]) == {"physical", "analytic"}
    for fid in ("physical", "analytic"):
        part = df[df["fidelity"] == fid]
        assert part["wfe_nm"].notna().sum() == 4          # 2 magnitudes x stage 1 / CAO
        assert (part["contrast_mean"] > 0).sum() > 10
    code, _, err = run_cli(["report", a, "--out", tmp_path / "rep2"])
    assert code == 0 and "fidelity overlay: not drawn" in err
    code, _, err = run_cli(["report", a, "--compare", tmp_path / "nope.h5", "--out",
                            tmp_path / "rep3"])
    assert code != 0 and "nope.h5" in err and len(err.strip().splitlines()) == 1
