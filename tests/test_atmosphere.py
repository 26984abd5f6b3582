"""Tests of caosweep.optics.atmosphere against von Karman / Kolmogorov theory.

Statistical tests use fixed seeds and many independent screens; each compares the
sample mean with (a) the exact expectation of the discrete screen model (within 4
standard errors, estimated from the spread across screens) and (b) the continuum von
Karman theory (within the documented deficit of the FFT method, 10%).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import integrate, ndimage, special

from caosweep.config import AtmosphereConfig, ConfigError, r0_at
from caosweep.optics import atmosphere as atm
from caosweep.optics.atmosphere import (
    OPD_PER_RAD_M,
    FrozenFlowAtmosphere,
    fft_phase_screen,
    fft_screen_structure_function,
    make_atmosphere,
    phase_covariance_von_karman,
    phase_variance_von_karman,
    piston_removed_variance_von_karman,
    structure_function_von_karman,
    von_karman_psd,
)
from caosweep.optics.pupil import make_pupil

R0, L0 = 0.157, 25.0


# ---- analytic statistics ----------------------------------------------------------------

def test_psd_integrates_to_phase_variance():
    # sigma^2 = int Phi d^2k = 2 pi int k Phi(k) dk, done numerically in log k.
    def f(lnk):
        k = math.exp(lnk)
        return 2 * math.pi * k * k * von_karman_psd(k, R0, L0)
    num = sum(integrate.quad(f, a, b, epsrel=1e-12, limit=200)[0]
              for a, b in [(-40, -5), (-5, 0), (0, 5), (5, 30)])
    assert num == pytest.approx(phase_variance_von_karman(R0, L0), rel=1e-8)


def test_psd_value_and_shape():
    # Rounded literature coefficient 0.023; Kolmogorov power law at k >> 1/L0.
    assert atm.VON_KARMAN_PSD_COEFF == pytest.approx(0.023, rel=5e-3)
    k = np.array([[10.0, 20.0]])
    psd = von_karman_psd(k, R0, np.inf)
    assert psd.shape == (1, 2)
    assert psd[0, 0] / psd[0, 1] == pytest.approx(2 ** (11 / 3), rel=1e-12)
    assert isinstance(von_karman_psd(1.0, R0, L0), float)
    # Saturation at k -> 0: Phi(0) = c r0^-5/3 L0^(11/3).
    assert von_karman_psd(0.0, R0, L0) == pytest.approx(
        atm.VON_KARMAN_PSD_COEFF * R0 ** (-5 / 3) * L0 ** (11 / 3), rel=1e-12)


def test_phase_variance_literature_value():
    # sigma^2 = 0.0863 (L0/r0)^(5/3) (e.g. Conan et al. 1995; Sasiela 1994).
    assert phase_variance_von_karman(R0, L0) == pytest.approx(
        0.0863 * (L0 / R0) ** (5 / 3), rel=1e-3)


@pytest.mark.parametrize("r", [0.01, 0.1, 1.0, 8.0, 30.0, 200.0])
def test_structure_function_equals_hankel_transform_of_psd(r):
    # D(r) = 2 int Phi(k) (1 - J0(2 pi k r)) 2 pi k dk: an independent route to the
    # K_{5/6} closed form (checks its constants and the numba power series).
    def f(lnk):
        k = math.exp(lnk)
        return (4 * math.pi * k * k * von_karman_psd(k, R0, L0)
                * (1 - special.j0(2 * math.pi * k * r)))
    edges = np.log(np.geomspace(1e-9, 1e3, 200) / r)
    num = sum(integrate.quad(f, a, b, epsrel=1e-11, limit=200)[0]
              for a, b in itertools.pairwise(edges))
    tail = 4 * math.pi * atm.VON_KARMAN_PSD_COEFF * R0 ** (-5 / 3) * 0.6 * (1e3 / r) ** (-5 / 3)
    assert structure_function_von_karman(r, R0, L0) == pytest.approx(num + tail, rel=1e-6)


def test_structure_function_kolmogorov_limit():
    r = np.array([1e-3, 0.01, 0.1, 1.0])
    kolmo = 6.88 * (r / R0) ** (5 / 3)
    # Very large L0: D -> 6.88 (r/r0)^(5/3) (Fried 1966; 6.88 is 6.8839 rounded).
    assert np.allclose(structure_function_von_karman(r, R0, 1e12) / kolmo, 1.0, atol=1e-3)
    assert np.allclose(structure_function_von_karman(r, R0, np.inf) / kolmo, 1.0, atol=1e-3)
    # Finite L0, r << L0: the literature expansion (e.g. Tokovinin 2002, PASP 114, 1156)
    # D / D_Kolmo = 1 - 1.485 (r/L0)^(1/3) + 5.383 (r/L0)^2 - 6.281 (r/L0)^(7/3).
    r = np.array([1e-6, 1e-4, 1e-2, 0.1, 1.0])
    u = r / L0
    expansion = 1 - 1.485 * u ** (1 / 3) + 5.383 * u ** 2 - 6.281 * u ** (7 / 3)
    ratio = structure_function_von_karman(r, R0, L0) / (2 * atm._FRIED_K * (r / R0) ** (5 / 3))
    assert np.allclose(ratio, expansion, rtol=2e-4)
    assert 2 * atm._FRIED_K == pytest.approx(6.88, rel=1e-3)


def test_structure_function_saturates_at_twice_variance():
    var = phase_variance_von_karman(R0, L0)
    assert structure_function_von_karman(1e4, R0, L0) == pytest.approx(2 * var, rel=1e-12)
    assert structure_function_von_karman(10 * L0, R0, L0) == pytest.approx(2 * var, rel=1e-10)
    d = structure_function_von_karman(np.linspace(0, 5 * L0, 500), R0, L0)
    assert d[0] == 0.0 and np.all(np.diff(d) > 0) and d[-1] < 2 * var


def test_covariance_consistent_with_structure_function():
    r = np.concatenate([np.geomspace(1e-2, 400.0, 300), [0.0]])
    b = phase_covariance_von_karman(r, R0, L0)
    d = structure_function_von_karman(r, R0, L0)
    b0 = phase_covariance_von_karman(0.0, R0, L0)
    assert b0 == pytest.approx(phase_variance_von_karman(R0, L0), rel=1e-14)
    assert np.allclose(2 * (b0 - b), d, rtol=1e-10, atol=1e-12 * b0)
    assert np.all(b > 0) and np.all(np.diff(b[:-1]) < 0)
    # Array shape preserved; negative separations mean |r|.
    grid = np.array([[-1.0, 1.0], [2.0, 3.0]])
    out = phase_covariance_von_karman(grid, R0, L0)
    assert out.shape == (2, 2) and out[0, 0] == out[0, 1]


def test_series_kernel_matches_scipy_kv_reference():
    # Numba power series vs plain scipy K_{5/6}, where the latter is accurate (x >= 1e-2);
    # and on both sides of the series / kv switch at x = 4.
    x = np.concatenate([np.geomspace(1e-2, 6.0, 3000), np.linspace(3.9, 4.1, 101)])
    r = x * L0 / (2 * np.pi)
    g = structure_function_von_karman(r, R0, L0) / (2 * atm._COV_COEFF * (L0 / R0) ** (5 / 3))
    assert np.allclose(g, atm._vk_g_reference(x), rtol=1e-11, atol=0)
    b = phase_covariance_von_karman(r, R0, L0) / (atm._COV_COEFF * (L0 / R0) ** (5 / 3))
    assert np.allclose(b, x ** (5 / 6) * special.kv(5 / 6, x), rtol=1e-11, atol=0)


def test_covariance_is_fast_on_many_separations():
    # The KL builder evaluates ~1e7 separations; 1e6 must be well under a second here.
    import time

    r = np.random.default_rng(0).uniform(0, 12, 10 ** 6)
    phase_covariance_von_karman(r[:10], R0, L0)            # compile / load cache
    t0 = time.perf_counter()
    phase_covariance_von_karman(r, R0, L0)
    assert time.perf_counter() - t0 < 1.0


def _piston_removed_disk_from_structure_function(diameter_m, r0_m):
    # sigma^2 = 1/2 int D(r) T(r) / S^2 d^2r, T = disk overlap area (Kolmogorov).
    def f(u):
        t_over_s = 2 / np.pi * (np.arccos(u) - u * np.sqrt(1 - u * u))
        return 0.5 * 6.8838771822938 * u ** (5 / 3) * t_over_s * 4 / np.pi * 2 * np.pi * u
    return integrate.quad(f, 0, 1, epsrel=1e-12)[0] * (diameter_m / r0_m) ** (5 / 3)


def test_piston_removed_variance_theory():
    # Kolmogorov: 1.0324 (D/r0)^(5/3) from the structure-function route; Noll (1976)
    # quotes 1.0299 (his rounded constants), within 0.3%.
    ref = _piston_removed_disk_from_structure_function(8.0, 0.5)
    val = piston_removed_variance_von_karman(8.0, 0.5, np.inf)
    assert val == pytest.approx(ref, rel=1e-5)
    assert val / (8.0 / 0.5) ** (5 / 3) == pytest.approx(1.0299, rel=3e-3)
    # Outer scale reduces it; an aperture >> L0 sees the whole variance; a tiny
    # obstruction changes nothing.
    vk = piston_removed_variance_von_karman(8.0, R0, L0)
    assert vk < piston_removed_variance_von_karman(8.0, R0, np.inf)
    assert piston_removed_variance_von_karman(2e4, R0, L0) == pytest.approx(
        phase_variance_von_karman(R0, L0), rel=1e-4)
    assert piston_removed_variance_von_karman(8.0, R0, L0, 1e-4) == pytest.approx(vk, rel=1e-6)
    with pytest.raises(ConfigError):
        piston_removed_variance_von_karman(8.0, R0, L0, 8.0)


# ---- FFT screens ------------------------------------------------------------------------

N_SCREEN, PIX = 256, 0.05          # 12.8 m screen, about L0/2: the low orders matter
LAGS_PX = np.array([2, 5, 10, 20, 40, 80])     # 0.1 .. 4 m
N_REAL = 400
PUPIL = make_pupil(4.0, 0.58, 80)               # 4-m annulus, same obstruction ratio as VLT


def _structure_estimate(phase, lags_px):
    """Mean squared difference at each lag, along x and y (no wrap-around pairs)."""
    return np.array([0.5 * (np.mean((phase[:, lag:] - phase[:, :-lag]) ** 2)
                            + np.mean((phase[lag:, :] - phase[:-lag, :]) ** 2))
                     for lag in lags_px])


def _pupil_variances(phase, mask):
    """Piston-removed variance in each of the non-overlapping pupil windows."""
    n = mask.shape[0]
    out = []
    for i in range(phase.shape[0] // n):
        for j in range(phase.shape[1] // n):
            w = phase[i * n:(i + 1) * n, j * n:(j + 1) * n][mask]
            out.append(np.var(w))
    return np.array(out)


def _pupil_variance_model(subharmonics):
    """Exact expectation of the pupil variance for the discrete screen model:
    sum_k P_k (1 - |A_k|^2), A_k the normalised DFT of the sampled pupil."""
    mask = PUPIL.mask
    big = np.zeros((N_SCREEN, N_SCREEN))
    big[:mask.shape[0], :mask.shape[1]] = mask
    a2 = np.abs(np.fft.fft2(big) / mask.sum()) ** 2
    total = np.sum(atm._fft_grid_power(N_SCREEN, PIX, R0, L0) * (1 - a2))
    if subharmonics:
        fx, fy, p = atm._subharmonic_components(N_SCREEN, PIX, R0, L0)
        yy, xx = np.nonzero(mask)
        for fxi, fyi, pi in zip(fx, fy, p, strict=True):
            a = np.mean(np.exp(2j * np.pi * (fxi * xx + fyi * yy) * PIX))
            total += pi * (1 - abs(a) ** 2)
    return total


@pytest.fixture(scope="module")
def screen_stats():
    out = {}
    # Realisation i of both variants uses the seed (2024, i): the FFT part (drawn first)
    # is the same, so on - off isolates the subharmonics (a paired comparison).
    for sub in (True, False):
        d, v = [], []
        for i in range(N_REAL):
            rng = np.random.default_rng([2024, i])
            ph = fft_phase_screen(N_SCREEN, PIX, R0, L0, rng, subharmonics=sub)
            d.append(_structure_estimate(ph, LAGS_PX))
            v.append(_pupil_variances(ph, PUPIL.mask).mean())
        out[sub] = (np.array(d), np.array(v))
    return out


def test_fft_screen_structure_function_matches_von_karman(screen_stats):
    d, _ = screen_stats[True]
    mean = d.mean(0)
    se = d.std(0, ddof=1) / np.sqrt(len(d))
    lags_m = LAGS_PX * PIX
    vk = structure_function_von_karman(lags_m, R0, L0)
    model = fft_screen_structure_function(lags_m, N_SCREEN, PIX, R0, L0, subharmonics=True)
    assert np.all(se / mean < 0.03)                        # the test has statistical power
    assert np.all(np.abs(mean - model) < 4 * se)           # synthesis = its exact model
    assert np.all(np.abs(mean / vk - 1) < 0.10)            # model ~ von Karman
    assert np.all(np.abs(model / vk - 1) < 0.05)


def test_subharmonics_restore_large_scales(screen_stats):
    lags_m = LAGS_PX * PIX
    vk = structure_function_von_karman(lags_m, R0, L0)
    on, _ = screen_stats[True]
    off, _ = screen_stats[False]
    se_off = off.std(0, ddof=1) / np.sqrt(len(off))
    # Without subharmonics the 4-m structure function is clearly too low (~15%) ...
    assert off.mean(0)[-1] < 0.92 * vk[-1]
    assert vk[-1] - off.mean(0)[-1] > 5 * se_off[-1]
    model_off = fft_screen_structure_function(lags_m, N_SCREEN, PIX, R0, L0, False)
    assert np.all(np.abs(off.mean(0) - model_off) < 4 * se_off)
    # ... and the subharmonics add the missing large-scale power (paired difference,
    # same FFT part): significantly positive at every lag >= 1 m and as predicted.
    diff = on - off
    se_diff = diff.std(0, ddof=1) / np.sqrt(len(diff))
    model_on = fft_screen_structure_function(lags_m, N_SCREEN, PIX, R0, L0, True)
    assert np.all(diff.mean(0)[3:] > 4 * se_diff[3:])
    assert np.all(np.abs(diff.mean(0) - (model_on - model_off)) < 4 * se_diff)


def test_fft_screen_pupil_variance(screen_stats):
    theory = piston_removed_variance_von_karman(4.0, R0, L0, 0.58)
    for sub, tol in ((True, 0.10), (False, 0.25)):
        _, v = screen_stats[sub]
        se = v.std(ddof=1) / np.sqrt(len(v))
        model = _pupil_variance_model(sub)
        assert se / v.mean() < 0.04
        assert abs(v.mean() - model) < 4 * se
        assert abs(v.mean() / theory - 1) < tol
    # The sampled annulus model with subharmonics is within 5% of the continuum theory,
    # without them it is low (missing tip-tilt power on this small screen: -8%).
    assert _pupil_variance_model(True) == pytest.approx(theory, rel=0.05)
    assert _pupil_variance_model(False) < 0.95 * theory


def test_fft_screen_determinism_and_shape():
    a = fft_phase_screen(64, 0.1, R0, L0, np.random.default_rng(7))
    b = fft_phase_screen(64, 0.1, R0, L0, np.random.default_rng(7))
    c = fft_phase_screen(64, 0.1, R0, L0, np.random.default_rng(8))
    assert a.shape == (64, 64) and a.dtype == np.float64
    assert np.array_equal(a, b) and not np.allclose(a, c)
    odd = fft_phase_screen(33, 0.1, R0, np.inf, np.random.default_rng(1))
    assert odd.shape == (33, 33) and np.all(np.isfinite(odd))
    with pytest.raises(ConfigError):
        fft_phase_screen(1, 0.1, R0, L0, np.random.default_rng(1))
    with pytest.raises(ConfigError):
        fft_phase_screen(64, 0.1, -1.0, L0, np.random.default_rng(1))


# ---- multi-layer frozen flow ------------------------------------------------------------

def test_layer_r0_combination():
    cfg = AtmosphereConfig(screen_px=64)
    a = make_atmosphere(cfg, 32, 0.05, np.random.default_rng(0))
    assert a.n_layers == 9 and a.r0_m == cfg.r0_m
    assert sum(r ** (-5 / 3) for r in a.layer_r0_m) == pytest.approx(cfg.r0_m ** (-5 / 3))


def test_summed_layers_have_total_r0_structure_function():
    cfg = AtmosphereConfig(screen_px=N_SCREEN)
    lags = LAGS_PX[:4]                       # 0.1 .. 1 m
    n_atm = 40
    d_sum, d_layer, d_790 = [], [], []
    for seed in range(n_atm):
        a = make_atmosphere(cfg, 64, PIX, np.random.default_rng(seed))
        screens = a.screens_opd_m.astype(np.float64)
        d_layer.append([_structure_estimate(s / OPD_PER_RAD_M, lags[:1])[0] for s in screens])
        total = screens.sum(0)
        d_sum.append(_structure_estimate(total / OPD_PER_RAD_M, lags))
        d_790.append(_structure_estimate(2 * np.pi * total / 790e-9, lags))
    d_sum, d_layer, d_790 = np.array(d_sum), np.array(d_layer), np.array(d_790)
    lags_m = lags * PIX
    model = fft_screen_structure_function(lags_m, N_SCREEN, PIX, cfg.r0_m, cfg.L0_m, False)
    se = d_sum.std(0, ddof=1) / np.sqrt(n_atm)
    assert np.all(np.abs(d_sum.mean(0) - model) < 4 * se)
    vk = structure_function_von_karman(lags_m, cfg.r0_m, cfg.L0_m)
    assert np.all(np.abs(d_sum.mean(0) / vk - 1) < 0.10)
    # Each layer carries the fraction w_l of the turbulence: r0_l = r0 w_l^(-3/5).
    frac = d_layer.mean(0) / model[0]
    se_frac = d_layer.std(0, ddof=1) / np.sqrt(n_atm) / model[0]
    assert np.all(np.abs(frac - np.array(cfg.layer_weights)) < 4 * se_frac + 1e-12)
    # OPD convention: the phase at 790 nm has r0(790 nm) = r0 (790/550)^(6/5).
    vk790 = structure_function_von_karman(lags_m, r0_at(cfg.r0_m, 790e-9), cfg.L0_m)
    assert np.all(np.abs(d_790.mean(0) / vk790 - 1) < 0.10)
    assert np.all(np.abs(d_790.mean(0) / d_sum.mean(0) - (550 / 790) ** 2) < 1e-6)


def _one_layer(velocity, n=64, pupil=32, pixel=1 / 16, seed=3):
    s = np.random.default_rng(seed).standard_normal((n, n)) * 1e-7
    return s, FrozenFlowAtmosphere.from_screens(s, pupil, pixel, [velocity])


def test_integer_pixel_shift_is_exact():
    # 8 m/s over 1/64 s at 1/16 m per pixel: 2 pixels.  The pattern moves towards the
    # wind direction: +x (columns) for 0 deg, +y (rows) for 90 deg.
    _, a = _one_layer((8.0, 0.0))
    w0, w1 = a.opd_m(0.0), a.opd_m(1 / 64)
    assert np.array_equal(a.layer_offsets_px(1 / 64), [[2.0, 0.0]])
    assert np.array_equal(w1[:, 2:], w0[:, :-2])
    _, b = _one_layer((0.0, 8.0))
    assert np.array_equal(b.opd_m(1 / 64)[2:, :], b.opd_m(0.0)[:-2, :])
    # Towards -x and -y with the periodic wrap-around.
    _, c = _one_layer((-8.0, -8.0))
    assert np.array_equal(c.opd_m(1 / 64)[:-2, :-2], c.opd_m(0.0)[2:, 2:])


def test_make_atmosphere_wind_direction_and_scale():
    cfg = AtmosphereConfig(screen_px=64, fractional_r0=(1.0,), altitude_m=(0.0,),
                           wind_speed_mps=(10.0,), wind_direction_deg=(90.0,), wind_scale=1.5)
    a = make_atmosphere(cfg, 32, 0.05, np.random.default_rng(0))
    assert np.allclose(a.velocity_mps, [[0.0, 15.0]], atol=1e-12)
    t = 2 * 0.05 / 15.0                      # two pixels along +y (rows)
    assert np.allclose(a.opd_m(t)[2:, :], a.opd_m(0.0)[:-2, :], rtol=0, atol=1e-20)
    assert a.repeat_time_s()[0] == pytest.approx(64 * 0.05 / 15.0)


def test_periodic_wraparound_and_long_runs():
    s, a = _one_layer((8.0, 0.0))
    period = 64 * (1 / 16) / 8.0             # one screen length
    assert np.array_equal(a.opd_m(0.25), a.opd_m(0.25 + period))      # exact shifts
    assert np.allclose(a.opd_m(0.3), a.opd_m(0.3 + period), rtol=0, atol=1e-12 * np.abs(s).max())
    assert np.allclose(a.opd_m(1e4 + 0.3), a.opd_m(0.3), rtol=0, atol=1e-9 * np.abs(s).max())


def test_subpixel_shift_is_cubic_bspline_interpolation():
    """The kernel is the cardinal cubic B-spline through the samples: scipy's
    map_coordinates(order=3, mode="grid-wrap", prefilter=True) is the independent
    reference.  On the float64 samples the two differ by the float32 rounding of the stored
    coefficients (measured 7e-8 of the screen's maximum; required 3e-7); on the samples
    the atmosphere holds (screens_opd_m, rebuilt from those coefficients) to 1e-12."""
    s, b = _one_layer((2.3, -4.1), n=48, pupil=40, pixel=0.05, seed=5)
    held = b.screens_opd_m[0]
    assert np.max(np.abs(held - s)) <= 3e-7 * np.abs(s).max()
    rr, cc = np.mgrid[0:40, 0:40].astype(float)
    for t in (0.0, 0.0137, 0.71, 5.3):
        sx, sy = b.layer_offsets_px(t)[0]
        w = b.opd_m(t)
        for screen, tol in ((s, 3e-7), (held, 1e-12)):
            ref = ndimage.map_coordinates(screen, [rr - sy, cc - sx], order=3,
                                          mode="grid-wrap", prefilter=True)
            assert np.max(np.abs(w - ref)) <= tol * np.abs(s).max()
    # Integer shifts give the samples back (float32 rounding), with the wrap-around.
    s, a = _one_layer((8.0, 0.0))
    w = a.opd_m(1 / 64)                      # 2 px along +x
    assert np.max(np.abs(w - np.roll(s, 2, axis=1)[:32, :32])) <= 3e-7 * np.abs(s).max()


def test_bspline_weights_and_shift_gain():
    for u in (0.0, 0.3, 0.5, 0.99):
        w = atm.bspline_weights(u)
        assert w.sum() == pytest.approx(1.0, abs=1e-15)
        assert np.dot(w, np.arange(4) - 1.0) == pytest.approx(u, abs=1e-15)   # linear exact
    f = np.linspace(0, 0.5, 11) / 0.1
    assert np.allclose(atm.bspline_shift_gain(f, 0.1, 0.0), 1.0, rtol=0, atol=1e-15)
    assert atm.bspline_shift_gain(5.0, 0.1, 0.5) == pytest.approx(0.0, abs=1e-15)  # Nyquist
    # The gain is the magnitude of the interpolated response to a sampled sinusoid.
    n, k, u = 64, 11, 0.37
    x = np.arange(n)
    c = atm.bspline_prefilter(np.cos(2 * np.pi * k * x / n)[None, :].repeat(4, 0))[0]
    w = atm.bspline_weights(u)
    y = sum(w[j] * np.roll(c, 1 - j) for j in range(4))
    amp = np.abs(np.fft.fft(y)[k]) * 2 / n
    assert amp == pytest.approx(atm.bspline_shift_gain(k / n / 0.1, 0.1, u), rel=1e-12)


# ---- the point-sampled (aliased) spectrum and the moving OPD ----------------------------

def test_alias_fold_truncation_error():
    """2 explicit alias orders plus the integral tail against 40 explicit orders: within
    3.4e-3 of each mode's aliased power, 1e-5 of the total aliased power (documented in
    _fft_grid_power)."""
    for n, px, l0 in ((64, 8 / 216, L0), (48, 0.2, np.inf)):
        ref = atm._fft_grid_power(n, px, R0, l0, aliased=True, orders=40)
        band = atm._fft_grid_power(n, px, R0, l0, aliased=False)
        got = atm._fft_grid_power(n, px, R0, l0)
        alias = ref - band
        on = alias > 0
        assert np.max(np.abs(got - ref)[on] / alias[on]) < 3.5e-3
        assert abs((got - ref).sum()) < 1e-5 * alias.sum()
        assert np.all(alias[on] > 0) and on.sum() == n * n - 1


def test_aliased_model_is_point_sampled_von_karman_at_integer_lags():
    """The folded spectrum's covariance at integer-pixel lags is that of the continuum:
    the exact model of the default 2048 x 8/216 m screen is within 2e-4 of von Karman at
    1-24 px; the band-limited (McGlamery) model lacks 9 / 3 / 1.5 % at 1 / 2 / 3 px."""
    px, lags = 8 / 216, np.array([1, 2, 3, 6, 24])
    vk = structure_function_von_karman(lags * px, R0, L0)
    folded = fft_screen_structure_function(lags * px, 2048, px, R0, L0, False)
    band = fft_screen_structure_function(lags * px, 2048, px, R0, L0, False, aliased=False)
    assert np.all(np.abs(folded / vk - 1) < 2e-4), folded / vk
    assert np.all((band / vk)[:3] < [0.92, 0.98, 0.99])


def _old_bilinear_model(lags_px, n, px, u):
    """The previous screens' expected D [rad^2]: band-limited spectrum seen through a
    bilinear shift u (|H|^2 = 1 - 2u(1-u)(1 - cos 2 pi f dx) per axis)."""
    f = np.fft.fftfreq(n, px)
    g = 1 - 2 * u * (1 - u) * (1 - np.cos(2 * np.pi * f * px))
    pk = (atm._fft_grid_power(n, px, R0, L0, aliased=False) * g[None, :] * g[:, None]).sum(0)
    return np.array([2 * np.sum(pk * (1 - np.cos(2 * np.pi * f * lag * px))) for lag in lags_px])


def test_moving_nine_layer_opd_has_the_von_karman_structure_function():
    """The summed 9-layer OPD through the 216-px window (default pixel 8/216 m), each layer
    at an integer or a half-pixel shift in x and y, against von Karman at 1, 2, 3, 6 px.
    12 atmospheres (512-px screens) x 4 random positions each; the standard error is the
    spread over atmospheres (0.6-1.2 % of D here).
    Integer shifts: the point-sampled spectrum gives von Karman, within 4 s.e. beyond the
    512-px grid's computed low-frequency deficit (0.2-0.4 %).  Half-pixel shifts: the
    cubic B-spline's exact model |H_1/2|^2 (bspline_shift_gain) within 4 s.e.; it is
    0.87 / 0.97 / 0.98 / 0.99 of von Karman (the interpolation cannot restore the
    aliased power between samples; averaged over shifts 0.93 / 0.98 / 0.99 / 0.99), and the
    previous screens (band-limited, bilinear: 0.69 / 0.84 / 0.90 / 0.96 at half a pixel)
    are excluded by more than 8 s.e. at 1 and 2 px (26 and 14 s.e. measured).  z-scores
    against the model on the seed sets 0-11, 100-111, 200-211 (offline): |z| <= 1.54."""
    import dataclasses

    n, px, lags = 512, 8 / 216, np.array([1, 2, 3, 6])
    cfg = AtmosphereConfig(screen_px=n)
    vk = structure_function_von_karman(lags * px, cfg.r0_m, cfg.L0_m)
    est = {0.0: [], 0.5: []}
    for seed in range(12):
        a = make_atmosphere(cfg, 216, px, np.random.default_rng([77, seed]))
        rng = np.random.default_rng([78, seed])
        for u in est:
            per = []
            for _ in range(4):
                shift = rng.integers(0, n, size=(9, 2)) + u       # pixels at t = 1 s
                moved = dataclasses.replace(a, velocity_mps=shift * px)
                per.append(_structure_estimate(moved.opd_m(1.0) / OPD_PER_RAD_M, lags))
            est[u].append(np.mean(per, axis=0))
    for u, d in est.items():
        d = np.array(d)
        mean, se = d.mean(0), d.std(0, ddof=1) / np.sqrt(len(d))
        model = fft_screen_structure_function(lags * px, n, px, cfg.r0_m, cfg.L0_m, False,
                                              shift_px=(u, u))
        assert np.all(se / mean < 0.02)                    # the test has power
        assert np.all(np.abs(mean - model) < 4 * se), (u, mean / model)
        if u == 0.0:
            assert np.all(np.abs(model / vk - 1) < 0.005)
            assert np.all(np.abs(mean - vk) < 4 * se + np.abs(model - vk)), mean / vk
        else:
            assert np.all(model / vk > [0.86, 0.96, 0.97, 0.98]), model / vk
            old = _old_bilinear_model(lags, n, px, u)
            assert np.all((mean - old)[:2] > 8 * se[:2]), (mean - old) / se


def test_numba_kernel_equals_numpy_reference():
    cfg = AtmosphereConfig(screen_px=128)
    a = make_atmosphere(cfg, 100, 0.08, np.random.default_rng(11))
    out = np.empty((100, 100))
    for t in (0.0, 2.5e-4, 0.0371, 1.9, 47.123, 3600.0):
        ref = a.opd_m_reference(t)
        got = a.opd_m(t, out=out)
        assert got is out
        assert np.max(np.abs(got - ref)) <= 1e-10 * np.max(np.abs(ref))
    with pytest.raises(ValueError):
        a.opd_m(0.0, out=np.empty((100, 100), dtype=np.float32))


def test_atmosphere_determinism_and_read_only():
    cfg = AtmosphereConfig(screen_px=64)
    a = make_atmosphere(cfg, 32, 0.05, np.random.default_rng(5))
    b = make_atmosphere(cfg, 32, 0.05, np.random.default_rng(5))
    c = make_atmosphere(cfg, 32, 0.05, np.random.default_rng(6))
    assert np.array_equal(a.coeffs_padded_opd_m, b.coeffs_padded_opd_m)
    assert not np.array_equal(a.coeffs_padded_opd_m, c.coeffs_padded_opd_m)
    assert a.coeffs_padded_opd_m.dtype == np.float32
    assert np.array_equal(a.opd_m(0.123), b.opd_m(0.123))
    with pytest.raises(ValueError):
        a.coeffs_padded_opd_m[0, 0, 0] = 1.0
    with pytest.raises(ValueError):
        a.velocity_mps[0, 0] = 1.0
    # The padding is the periodic extension of the coefficients (32 + 3 beyond N).
    n = a.screen_px
    assert a.coeffs_padded_opd_m.shape == (9, n + 35, n + 35)
    assert np.array_equal(a.coeffs_padded_opd_m[:, n:, n:], a.coeffs_padded_opd_m[:, :35, :35])


def test_make_atmosphere_errors():
    with pytest.raises(ConfigError):
        make_atmosphere(AtmosphereConfig(screen_px=64), 128, 0.05, np.random.default_rng(0))
    with pytest.raises(ConfigError):
        make_atmosphere(AtmosphereConfig(screen_px=64), 32, 0.0, np.random.default_rng(0))
