"""Speckle lifetime (caosweep/engine/speckle.py): the streaming autocorrelation against the
direct computation, the 1/e time of an AR(1) process, frozen-flow speckles against the
pupil-autocorrelation theory, the loop observer, the CLI, and (slow) the paper's run."""

import json
import math

import numpy as np
import pytest
from conftest import SMALL_SYSTEM, run_cli
from scipy.signal import lfilter

from caosweep.config import SystemConfig, apply_overrides
from caosweep.engine.speckle import (
    DECORRELATION_LEVEL,
    SpeckleObserver,
    StreamingAutocorrelation,
    decorrelation_time,
    finite_run_bias,
    frozen_residual_law,
    lowpassed_atmosphere,
    make_speckle_observer,
    run_speckle,
    speckle_arrays,
    speckle_run_config,
    two_component_fit,
)
from caosweep.optics.atmosphere import FrozenFlowAtmosphere
from caosweep.optics.pupil import make_pupil
from caosweep.optics.science import ANNULI_LAMBDA_D, annulus_mask, make_science_camera


def _direct_sums(x, max_lag):
    xm = x - x.mean(axis=1, keepdims=True)
    T = x.shape[1]
    out = np.full((x.shape[0], max_lag + 1), np.nan)
    for t in range(min(max_lag, T - 1) + 1):
        out[:, t] = np.sum(xm[:, :T - t] * xm[:, t:], axis=1)
    return out


@pytest.mark.parametrize("T, max_lag, block", [(1037, 50, 33), (400, 60, 1000), (45, 60, 7),
                                               (300, 0, 16), (256, 64, 64)])
def test_streaming_equals_direct_computation(rng, T, max_lag, block):
    x = rng.normal(size=(5, T)).cumsum(axis=1) * 0.1 + 1e4       # offset: no cancellation
    acf = StreamingAutocorrelation(5, max_lag, block=block)
    i = 0
    while i < T:                                                  # uneven pushes
        k = int(rng.integers(1, 25))
        acf.push(x[:, i:i + k] if k > 1 else x[:, i])
        i += k
    got, counts = acf.autocovariance_sums()
    ref = _direct_sums(x, max_lag)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    ok = ~np.isnan(ref)
    np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-9, atol=1e-9 * np.abs(ref[ok]).max())
    np.testing.assert_array_equal(counts, np.maximum(T - np.arange(max_lag + 1), 0))
    assert acf.n_frames == T
    # reading the result mid-stream and pushing more gives the same final result
    acf2 = StreamingAutocorrelation(5, max_lag, block=block)
    acf2.push(x[:, :T // 2])
    acf2.autocovariance_sums()
    acf2.push(x[:, T // 2:])
    np.testing.assert_allclose(acf2.autocovariance_sums()[0][ok], ref[ok], rtol=1e-9,
                               atol=1e-9 * np.abs(ref[ok]).max())


def test_ar1_process_recovers_its_1_over_e_time(rng):
    """x_t = a x_(t-1) + e_t has rho(tau) = a^tau: rho = 1/e at tau = -1/ln(a) frames."""
    tau_frames = 20.0
    a = math.exp(-1.0 / tau_frames)
    x = lfilter([1.0], [1.0, -a], rng.normal(size=(16, 50000)), axis=1)
    acf = StreamingAutocorrelation(16, 80)
    for j in range(0, x.shape[1], 999):
        acf.push(x[:, j:j + 999])
    rho = acf.mean_correlation()
    np.testing.assert_allclose(rho, a ** np.arange(81), atol=0.02)
    dt = 2.5e-4
    assert decorrelation_time(np.arange(81) * dt, rho) == pytest.approx(tau_frames * dt,
                                                                        rel=0.04)
    # white noise decorrelates within one frame
    w = StreamingAutocorrelation(16, 10)
    w.push(rng.normal(size=(16, 20000)))
    assert decorrelation_time(np.arange(11) * dt, w.mean_correlation()) < dt


def test_decorrelation_time_interpolates_and_reports_no_crossing():
    lag = np.arange(11) * 0.1
    assert decorrelation_time(lag, 1 - lag) == pytest.approx(1 - DECORRELATION_LEVEL)
    assert math.isnan(decorrelation_time(lag, np.ones(11)))
    assert math.isnan(decorrelation_time(lag, np.full(11, np.nan)))
    assert decorrelation_time(lag, np.exp(-lag / 0.3)) == pytest.approx(0.3, rel=0.02)


def test_constant_pixels_are_excluded():
    acf = StreamingAutocorrelation(3, 5)
    x = np.vstack([np.ones(100), np.sin(np.arange(100)), np.cos(0.3 * np.arange(100))])
    acf.push(x)
    rho, ok = acf.correlation()
    np.testing.assert_array_equal(ok, [False, True, True])
    assert np.isnan(rho[0]).all()
    np.testing.assert_allclose(acf.mean_correlation(), rho[1:].mean(axis=0))


def _frozen_flow_curves(v_px_per_frame, n_frames, seed, max_lag):
    """Coronagraphic frames of a small white (flat-spectrum) phase screen crossing the
    72-px pupil at an integer number of pixels per frame (exact shifts)."""
    n, lam, dt = 72, 760e-9, 1e-3
    px = 8.0 / n
    pupil = make_pupil(8.0, 1.16, n)
    cam = make_science_camera(pupil, lam, 2.0, 16.0)
    rng = np.random.default_rng(seed)
    screen = rng.normal(0.0, 0.1 * lam / (2 * np.pi), (2048, 2048))   # 0.1 rad RMS
    atm = FrozenFlowAtmosphere.from_screens(screen, n, px, [[v_px_per_frame * px / dt, 0.0]])
    obs = SpeckleObserver(cam.radius_lambda_d, dt, max_lag * dt)
    out = np.empty((n, n))
    for k in range(n_frames):
        psf, coro = cam.images(atm.opd_m(k * dt, out=out))
        obs.science_frame(k, psf, coro)
    return obs.result(), pupil.amplitude


def test_frozen_flow_speckles_decorrelate_as_the_squared_pupil_autocorrelation():
    """Small phase, flat spatial spectrum, frozen flow at v: the focal field at f is
    a(t) = sum_x A(x) phi(x - v t) e^(-2 pi i f x), so <a(t) a*(t + tau)> is proportional
    to the pupil autocorrelation gamma(v tau) and, a(t) being circular Gaussian, the
    intensity correlation is gamma(v tau)^2 at every separation (Goodman, *Statistical
    Optics*, Sec. 3.8 for |a|^2 of a circular Gaussian).  The sample-mean estimator is
    biased by -S/T (1 - rho), S = sum over all lags of rho (Priestley 1981, Sec. 5.3).
    The pooled (variance-weighted) curve follows that; the paper's per-pixel average is
    biased a few per cent lower still (ratio bias for exponential speckle statistics,
    docs/physics/speckle.md)."""
    n_frames, max_lag = 2000, 60
    curves, amp = _frozen_flow_curves(1, n_frames, seed=2, max_lag=max_lag)
    lags = np.arange(max_lag + 1)
    gamma = np.array([1.0] + [(amp[:, :-s] * amp[:, s:]).sum() / (amp * amp).sum()
                              for s in range(1, amp.shape[0])])
    s_sum = 1 + 2 * np.sum(gamma[1:] ** 2)
    theory = (gamma[lags] ** 2 - s_sum / n_frames) / (1 - s_sum / n_frames)
    t_theory = decorrelation_time(curves.lag_s, theory)
    assert 0.015 < t_theory < 0.025                       # ~0.28 D / v with v = 111 m/s
    for name in ANNULI_LAMBDA_D:
        pooled = curves.decorrelation_time_pooled_s[name]
        assert pooled == pytest.approx(t_theory, rel=0.07), name
        np.testing.assert_allclose(curves.correlation_pooled[name], theory, atol=0.04)
        paper = curves.decorrelation_time_s[name]
        assert 0.85 * t_theory < paper < 1.03 * pooled, name
        np.testing.assert_allclose(curves.correlation[name], theory, atol=0.06)


def test_speckle_lifetime_scales_as_one_over_wind_speed():
    slow, _ = _frozen_flow_curves(1, 1500, seed=3, max_lag=60)
    fast, _ = _frozen_flow_curves(2, 1500, seed=3, max_lag=60)
    for name in ANNULI_LAMBDA_D:
        ratio = slow.decorrelation_time_pooled_s[name] / fast.decorrelation_time_pooled_s[name]
        assert ratio == pytest.approx(2.0, rel=0.1), name
        ratio = slow.decorrelation_time_s[name] / fast.decorrelation_time_s[name]
        assert ratio == pytest.approx(2.0, rel=0.15), name


def test_two_crossing_layers_boil_faster_at_larger_separation():
    """Two white layers of equal weight crossing the pupil along +x and +y at v: the focal
    field is a sum of two terms whose phases rotate at f.v_l, so the intensity correlation
    at separation f is |gamma(v tau) (e^(2 pi i f_x v tau) + e^(2 pi i f_y v tau)) / 2|^2:
    speckles "boil" on 1 / (f |v_1 - v_2|), faster than the single-layer D / v and faster
    further out (the reason multi-layer runs give short lifetimes, docs/physics/speckle.md).
    """
    n, lam, dt = 72, 760e-9, 1e-3
    px = 8.0 / n
    pupil = make_pupil(8.0, 1.16, n)
    amp = pupil.amplitude
    cam = make_science_camera(pupil, lam, 2.0, 16.0)
    rng = np.random.default_rng(4)
    screens = rng.normal(0.0, 0.07 * lam / (2 * np.pi), (2, 2048, 2048))
    atm = FrozenFlowAtmosphere.from_screens(screens, n, px, [[px / dt, 0.0], [0.0, px / dt]])
    max_lag = 60
    obs = SpeckleObserver(cam.radius_lambda_d, dt, max_lag * dt)
    out = np.empty((n, n))
    for k in range(2000):
        psf, coro = cam.images(atm.opd_m(k * dt, out=out))
        obs.science_frame(k, psf, coro)
    curves = obs.result()
    lags = np.arange(max_lag + 1)
    gamma = np.array([1.0] + [(amp[:, :-s] * amp[:, s:]).sum() / (amp * amp).sum()
                              for s in range(1, max_lag + 1)])
    k = np.arange(-cam.half_width_px, cam.half_width_px + 1) / cam.px_per_lambda_d
    fx, fy = np.meshgrid(k, k)                                  # lambda/D; x = columns
    times = {}
    for name, (a, b) in ANNULI_LAMBDA_D.items():
        m = annulus_mask(cam.radius_lambda_d, a, b)
        shift = lags[None, :] * px / 8.0                         # v tau / D
        field = gamma[None, :] * (np.exp(2j * np.pi * fx[m][:, None] * shift)
                                  + np.exp(2j * np.pi * fy[m][:, None] * shift)) / 2
        theory = (np.abs(field) ** 2).mean(axis=0)
        t_theory = decorrelation_time(curves.lag_s, theory)
        times[name] = curves.decorrelation_time_pooled_s[name]
        assert times[name] == pytest.approx(t_theory, rel=0.07), name
        np.testing.assert_allclose(curves.correlation_pooled[name], theory, atol=0.05)
    single_layer = decorrelation_time(curves.lag_s, gamma ** 2)     # 20.7 ms
    assert times["A3"] < times["A2"] < times["A1"] < 0.5 * single_layer


@pytest.fixture(scope="module")
def small():
    return apply_overrides(SystemConfig(), dict(SMALL_SYSTEM, **{"run.burn_in_s": 0.02}))


def test_observer_in_the_loop_sees_every_science_frame(small, cache_dir):
    cfg = speckle_run_config(small, stages=2, duration_s=0.05, every_steps=2)
    assert cfg.atmosphere.r0_m == 0.157 and cfg.atmosphere.wind_scale == 1.5
    assert cfg.run.duration_s == pytest.approx(0.07) and cfg.science.psf_every_steps == 2
    curves, res = run_speckle(cfg, max_lag_s=0.005, cache_dir=cache_dir)
    assert curves.n_frames == res.n_psf == 100                      # 0.05 s at 2 kHz
    assert curves.frame_interval_s == pytest.approx(2 / 4000)
    assert curves.lag_s.size == 11 and curves.lag_s[-1] == pytest.approx(0.005)
    r = make_science_camera(make_pupil(8.0, 1.16, 72), 760e-9, 2.0, 20.0).radius_lambda_d
    for name, (a, b) in ANNULI_LAMBDA_D.items():
        assert curves.n_pixels[name] == annulus_mask(r, a, b).sum()
        assert curves.correlation[name][0] == pytest.approx(1.0)
        assert np.all(np.abs(curves.correlation[name]) <= 1 + 1e-9)
    arrays = speckle_arrays(curves)
    assert arrays["speckle_corr"].shape == (3, 11)
    assert list(arrays["speckle_annuli"]) == ["A1", "A2", "A3"]
    np.testing.assert_array_equal(arrays["speckle_annuli_lambda_d"],
                                  [[2, 5], [5, 8], [12, 15]])
    assert arrays["decorrelation_time_s"].shape == (3,)


def test_make_speckle_observer_uses_the_configured_cadence(small):
    cfg = apply_overrides(small, {"science.psf_every_steps": 4})
    obs = make_speckle_observer(cfg, max_lag_s=0.1)
    assert obs.frame_interval_s == pytest.approx(1e-3) and obs.max_lag == 100
    with pytest.raises(ValueError):
        SpeckleObserver(np.zeros((5, 5)), 1e-3, 0.01, annuli={"far": (30.0, 40.0)})


def test_cli_json_and_plot(tmp_path, cache_dir):
    env = {"CAOSWEEP_CACHE": cache_dir}
    sets = [a for k, v in SMALL_SYSTEM.items() for a in ("--set", f"{k}={v}")]
    res = run_cli(["speckle", "--duration", "0.02", "--max-lag", "0.004", "--json", "--plot",
                   str(tmp_path), *sets], env=env)
    assert res.code == 0, res.err
    doc = json.loads(res.out)
    assert set(doc["decorrelation_time_s"]) == {"stage1", "cao"}
    for run in ("stage1", "cao"):
        assert set(doc["decorrelation_time_s"][run]) == {"A1", "A2", "A3"}
        assert len(doc["correlation"][run]["A1"]) == len(doc["lag_s"]) == 17
    assert doc["n_frames"] == 80
    for run in ("stage1", "cao"):                   # the two-component description
        for name in ("A1", "A2", "A3"):
            fit = doc["two_component"][run][name]
            assert 0.0 <= fit["fast_fraction"] <= 1.0 and fit["slow_time_s"] > 0
    assert (tmp_path / "CORRCOEFF.png").stat().st_size > 0
    bad = run_cli(["speckle", "--stages", "3", *sets], env=env)
    assert bad.code == 2 and "--stages" in bad.err and "Traceback" not in bad.err


@pytest.mark.slow
def test_paper_run_cao_shortens_the_speckle_lifetime_inside_the_control_radius():
    """The paper's run at full size (2.5 s, r0 = 0.157 m, wind x 1.5, 4 kHz frames):
    about 2.5 min of CPU.  The CAO shortens the lifetime in A1 and A2 (inside the
    stage-2 control radius, 9 lambda/D) at least twofold, and not in A3 (outside it)."""
    base = SystemConfig()
    out = {}
    for st in (1, 2):
        curves, _ = run_speckle(speckle_run_config(base, st))
        out[st] = curves.decorrelation_time_s
    for name in ("A1", "A2"):
        assert out[2][name] < 0.5 * out[1][name], (name, out)
    assert 2 / 3 < out[2]["A3"] / out[1]["A3"] < 1.5, out


# ---- two-component description and the frozen-residual law (issue 15, part 4) ----------

@pytest.mark.parametrize("frac, t_fast, t_slow", [(0.3, 2e-3, 0.15), (0.9, 1e-3, 0.05),
                                                  (0.6, 1.5e-3, 0.08)])
def test_two_component_fit_recovers_a_sum_of_two_exponentials(frac, t_fast, t_slow):
    lag = np.arange(2001) * 2.5e-4
    rho = frac * np.exp(-lag / t_fast) + (1 - frac) * np.exp(-lag / t_slow)
    fit = two_component_fit(lag, rho)
    assert fit.fast_fraction == pytest.approx(frac, abs=1e-3)
    assert fit.fast_time_s == pytest.approx(t_fast, rel=1e-3)
    assert fit.slow_time_s == pytest.approx(t_slow, rel=1e-3)
    # a single exponential is one (slow) component
    one = two_component_fit(lag, np.exp(-lag / 0.02))
    assert one.fast_fraction == 0.0 and one.slow_time_s == pytest.approx(0.02, rel=1e-3)
    assert math.isnan(two_component_fit(lag[:3], rho[:3]).slow_time_s)


def test_two_component_fit_of_frozen_speckles_plus_a_white_field(rng):
    """Focal field = a frozen-flow part (variance s) + an independent part redrawn every
    frame (variance w), both circular Gaussian: the intensity covariance is
    |s gamma(v tau) + w delta(tau)|^2, so rho(tau >= 1) = p^2 gamma^2 with p = s / (s + w):
    the fast fraction is 1 - p^2 and the slow part is the frozen-flow curve."""
    n, lam, dt = 72, 760e-9, 1e-3
    px = 8.0 / n
    pupil = make_pupil(8.0, 1.16, n)
    cam = make_science_camera(pupil, lam, 2.0, 16.0)
    sig = 0.1 * lam / (2 * np.pi)
    screen = np.random.default_rng(5).normal(0.0, sig, (2048, 2048))
    atm = FrozenFlowAtmosphere.from_screens(screen, n, px, [[2 * px / dt, 0.0]])
    frozen = SpeckleObserver(cam.radius_lambda_d, dt, 40 * dt)
    mixed = SpeckleObserver(cam.radius_lambda_d, dt, 40 * dt)
    p = 0.7
    w_sig = sig * math.sqrt((1 - p) / p)
    out = np.empty((n, n))
    for k in range(1500):
        opd = atm.opd_m(k * dt, out=out)
        frozen.science_frame(k, *cam.images(opd))
        mixed.science_frame(k, *cam.images(opd + rng.normal(0.0, w_sig, (n, n))))
    slow = frozen.result().two_component()["A1"]
    fit = mixed.result().two_component()["A1"]
    assert fit.fast_fraction == pytest.approx(1 - p ** 2, abs=0.06)
    assert fit.fast_time_s < 1.5 * dt
    assert fit.slow_time_s == pytest.approx(slow.slow_time_s, rel=0.15)


def _pupil_gamma_along_x(amp):
    return np.array([1.0] + [(amp[:, :-s] * amp[:, s:]).sum() / (amp * amp).sum()
                             for s in range(1, amp.shape[0])])


def test_frozen_residual_law_is_the_squared_pupil_autocorrelation_for_a_flat_spectrum():
    n = 72
    px = 8.0 / n
    amp = make_pupil(8.0, 1.16, n).amplitude
    lag = np.arange(40) * 1e-3
    v = px / 1e-3                                  # one pixel per lag
    law = frozen_residual_law(amp, px, lambda kx, ky: np.ones_like(kx), (v, 0.0), lag,
                              oversample=2)
    gamma2 = _pupil_gamma_along_x(amp)[:40] ** 2
    for name in ANNULI_LAMBDA_D:
        np.testing.assert_allclose(law[name][0], gamma2, atol=2e-3)
        np.testing.assert_allclose(law[name][1], gamma2, atol=2e-3)
    # a servo-lag-like spectrum, ~ (k.v)^2 (zero across the wind), decorrelates faster
    def servo_like(kx, ky):
        k2 = kx ** 2 + ky ** 2
        return kx ** 2 * (k2 + 1.0 / 25.0 ** 2) ** (-11 / 6)

    deriv = frozen_residual_law(amp, px, servo_like, (v, 0.0), lag, oversample=2)
    assert decorrelation_time(lag, deriv["A1"][0]) < 0.95 * decorrelation_time(lag, gamma2)


def test_finite_run_bias_matches_the_streaming_estimator(rng):
    """AR(1) with a long correlation (T / tau = 25): the estimator's curve follows
    (rho - S/T) / (1 - S/T)."""
    a = math.exp(-1.0 / 40.0)
    T = 1000
    x = lfilter([1.0], [1.0, -a], rng.normal(size=(400, T + 2000)), axis=1)[:, 2000:]
    acf = StreamingAutocorrelation(400, 300)
    acf.push(x)
    rho = a ** np.arange(301)
    np.testing.assert_allclose(acf.pooled_correlation()[:150],
                               finite_run_bias(rho, T)[:150], atol=0.03)
    assert np.max(np.abs(acf.pooled_correlation()[:150] - rho[:150])) > 0.05


def _one_layer_run(base, cache_dir, duration_s, max_lag_s, lowpass, direction_deg=38.0,
                   speed_mps=15.0, anti_aliasing=False, every_steps=5):
    """Stage 1 alone, noise off, one frozen layer of ``speed_mps`` x 1.5 towards
    ``direction_deg``, frames every ``every_steps`` steps (5: 800 Hz, co-prime with
    F2/F1 = 4; 4: 1 kHz, always the last sub-step of a stage-1 frame);
    ``lowpass``: the screen band-limited to the SH
    Nyquist square |k_x|, |k_y| < 1/(2d) (no aliasing possible); ``anti_aliasing``: the
    loop's perfect anti-aliasing filter on the WFS input instead (``run.anti_aliasing``,
    the science path keeps the fitting error).  Returns the curves, the
    velocity (v_x, v_y) [m/s] and the configuration."""
    from caosweep.engine.calibration import calibrate
    from caosweep.engine.loop import job_seeds, simulate
    from caosweep.optics.atmosphere import make_atmosphere

    cfg = speckle_run_config(apply_overrides(base, {
        "atmosphere.fractional_r0": [100.0], "atmosphere.altitude_m": [0.0],
        "atmosphere.wind_speed_mps": [speed_mps],
        "atmosphere.wind_direction_deg": [direction_deg],
        "run.noise": False, "run.anti_aliasing": anti_aliasing}), stages=1,
        duration_s=duration_s, every_steps=every_steps)
    cal = calibrate(cfg, cache_dir=cache_dir)
    atm = make_atmosphere(cfg.atmosphere, cal.pupil.n, cal.pupil.pixel_m,
                          np.random.default_rng(job_seeds(cfg.run.seed)[0]))
    if lowpass:
        atm = lowpassed_atmosphere(atm, cfg.stage1.n_subap / (2 * cfg.telescope.diameter_m))
    buf = np.empty((cal.pupil.n, cal.pupil.n))
    obs = make_speckle_observer(cfg, max_lag_s)
    res = simulate(cfg, calibration=cal, observer=obs, disturbance=lambda t: atm.opd_m(t, buf))
    assert res.status == "ok"
    return obs.result(), atm.velocity_mps[0], cfg


def test_aliasing_makes_single_layer_speckles_recur_at_d_over_v(small, cache_dir):
    """One frozen layer along +x, noise off: the SH aliases k + m/d onto k, and the aliased
    part of the speckle field rotates at m v / d relative to the rest, so the A1 curve
    falls within a few ms and comes back at lag d / v (29.6 ms for d = 8/12 m and
    v = 22.5 m/s).  Without aliasing (screen band-limited to the SH Nyquist square) the
    same run's A1 lifetime is at least 3x longer (measured 4.4x: with 12 subapertures A1
    reaches the 6 lambda/D cut-off, where the fixed actuator and lenslet grids still act on
    the band-limited screen; 10x on the 24x24 SH of the next test)."""
    curves, vel, cfg = _one_layer_run(small, cache_dir, 0.5, 0.06, lowpass=False,
                                      direction_deg=0.0)
    d_over_v = cfg.telescope.diameter_m / cfg.stage1.n_subap / vel[0]
    lag, c = curves.lag_s, curves.correlation["A1"]
    window = (lag > 0.5 * d_over_v) & (lag < 1.5 * d_over_v)
    peak = lag[window][np.argmax(c[window])]
    assert peak == pytest.approx(d_over_v, abs=2.5e-3)
    aliased = curves.decorrelation_time_s["A1"]
    assert aliased < 0.3 * d_over_v
    clean, _, _ = _one_layer_run(small, cache_dir, 0.5, 0.2, lowpass=True, direction_deg=0.0)
    assert clean.decorrelation_time_s["A1"] > 3 * aliased


def _servo_lag_law(cfg, vel, lag_s, n_frames, lag_step=1):
    """A1 curve of :func:`frozen_residual_law` for the servo-lag spectrum
    |R(k.v)|^2 Phi(k) of ``cfg``'s stage-1 integrator, band-limited to the SH Nyquist
    square, with the bias of ``n_frames`` frames (``lag_s`` sampled every ``lag_step``
    frames): (paper's estimator, pooled)."""
    from caosweep.control.transfer import integrator_rtf
    from caosweep.optics.atmosphere import von_karman_psd

    atm, s1 = cfg.atmosphere, cfg.stage1
    cut = s1.n_subap / (2 * cfg.telescope.diameter_m)

    def servo_lag(kx, ky):
        k = np.hypot(kx, ky)
        return ((np.abs(kx) < cut) & (np.abs(ky) < cut) & (k > 0)) \
            * von_karman_psd(np.where(k > 0, k, 1.0), atm.r0_m, atm.L0_m) \
            * np.abs(integrator_rtf(kx * vel[0] + ky * vel[1], s1.rate_hz, s1.gain,
                                    s1.delay_frames)) ** 2

    pupil = make_pupil(cfg.telescope.diameter_m, cfg.telescope.obstruction_m,
                       cfg.telescope.pupil_px)
    law = frozen_residual_law(pupil.amplitude, pupil.pixel_m, servo_lag, vel, lag_s,
                              oversample=2)["A1"]
    return tuple(decorrelation_time(lag_s, finite_run_bias(c, n_frames // lag_step))
                 for c in law)


#: A 24x24 SH on a 96-px pupil: A1 (2-5 lambda/D) well inside the 12 lambda/D cut-off.
MEDIUM_SYSTEM = dict(SMALL_SYSTEM, **{
    "telescope.pupil_px": 96, "stage1.n_subap": 24, "stage1.n_act": 25,
    "stage1.n_modes": 300, "stage1.detector_px": 96, "stage2.detector_px": 96,
    "atmosphere.screen_px": 1024, "run.burn_in_s": 0.02})


#: The law is that of the residual at one sub-step of each stage-1 frame (the DM is held
#: for the frame while the layer moves: sampling every sub-step adds that 1-kHz sawtooth,
#: which shortens the full-size A1 time from 59 to 47 ms, docs/physics/speckle.md).
_FRAME_SYNCHRONOUS = pytest.mark.filterwarnings("ignore:science.psf_every_steps")


@_FRAME_SYNCHRONOUS
def test_single_frozen_layer_without_aliasing_obeys_the_frozen_residual_law_fast(cache_dir):
    """24x24 SH, one frozen layer of 40 m/s x 1.5 = 60 m/s (D/v = 0.133 s), noise off, no
    aliasing (screen band-limited to the SH Nyquist square), 1 s at 1 kHz: the A1 lifetime
    is that of the frozen servo-lag residual (:func:`frozen_residual_law`, 29.6 ms with
    the run's bias; measured 28.9 / 29.3 / 29.5 ms for seeds 1 / 2 / 3; with
    aliasing the same run gives 2.9 ms).  About 15 s, most of it the calibration."""
    base = apply_overrides(SystemConfig(), MEDIUM_SYSTEM)
    curves, vel, cfg = _one_layer_run(base, cache_dir, 1.0, 0.2, lowpass=True, speed_mps=40.0,
                                      every_steps=4)
    t_law, t_law_pooled = _servo_lag_law(cfg, vel, curves.lag_s, curves.n_frames)
    assert t_law == pytest.approx(0.0296, rel=0.03)
    assert curves.decorrelation_time_s["A1"] == pytest.approx(t_law, rel=0.15)
    assert curves.decorrelation_time_pooled_s["A1"] == pytest.approx(t_law_pooled, rel=0.2)


@pytest.mark.slow
@_FRAME_SYNCHRONOUS
@pytest.mark.parametrize("how", ["band-limited screen", "run.anti_aliasing"])
def test_single_frozen_layer_without_aliasing_obeys_the_frozen_residual_law(how):
    """Full size, one frozen layer (22.5 m/s towards 38 deg), noise off, no aliasing
    (screen band-limited to the SH Nyquist square, or the WFS-input filter
    ``run.anti_aliasing``), 2.5 s: the A1 lifetime (paper's
    estimator) is within 30 % of the frozen-residual law for this pupil
    (:func:`frozen_residual_law` with the servo-lag spectrum |R(k.v)|^2 Phi(k) of the
    stage-1 integrator, and the finite-run bias of 2500 frames): 78 ms, 0.22 D/v
    (docs/physics/speckle.md; measured at 1 kHz, seed 1: 59 ms band-limited (69 and 69 ms
    for seeds 2, 3), 66 ms with run.anti_aliasing).  About 2 min of CPU each."""
    aa = how == "run.anti_aliasing"
    curves, vel, cfg = _one_layer_run(SystemConfig(), None, 2.5, 0.5, lowpass=not aa,
                                      anti_aliasing=aa, every_steps=4)
    t_law, _ = _servo_lag_law(cfg, vel, curves.lag_s[::2], curves.n_frames, lag_step=2)
    assert t_law == pytest.approx(0.078, rel=0.05)
    assert curves.decorrelation_time_s["A1"] == pytest.approx(t_law, rel=0.3)
