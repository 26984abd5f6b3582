"""Sec. 2 modal control analysis: transfer functions against their closed forms, the
multi-rate decomposition against exact identities, and the analytic spectra against an
independent time-domain multi-rate simulation."""

import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import run_cli
from scipy import integrate, signal

from caosweep.config import ConfigError
from caosweep.control import loops, multirate, spectra, transfer, tuning
from caosweep.control import timedomain as td

F1, F2 = 1000.0, 4000.0
PAPER = loops.CascadeParams()                       # F1 = 1 kHz, F2 = 4 kHz, g = 0.5, d = 2
PSD = spectra.SchematicZernikePSD()                   # n = 3, fc = 1.5 Hz, variance 3.4


# ---------------------------------------------------------------------------------------
# single-rate transfer functions
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("g", [0.1, 0.3, 0.5, 0.8])
def test_integrator_overshoot_peak_matches_closed_form(g):
    # d = 2: |R|^2 = 2x / (4 g x^2 + (2 - 6g) x + g^2), x = 1 - cos(w), maximal at
    # x = sqrt(g)/2 with |R|max^2 = 2 / (2 - 6 g + 4 g^1.5)  (docs/CONTROL.md)
    f = np.linspace(0.0, F2 / 2, 400001)
    r2 = np.abs(transfer.integrator_rtf(f, F2, g)) ** 2
    k = int(np.argmax(r2))
    assert r2[k] == pytest.approx(2.0 / (2.0 - 6.0 * g + 4.0 * g ** 1.5), rel=1e-8)
    f_peak = F2 * np.arccos(1.0 - np.sqrt(g) / 2.0) / (2 * np.pi)
    assert abs(f[k] - f_peak) < 2 * (f[1] - f[0])
    assert abs(transfer.integrator_rtf(F2 / 2, F2, g)) == pytest.approx(2.0 / (2.0 + g), rel=1e-12)


@pytest.mark.parametrize("g", [0.2, 0.5, 0.9])
def test_integrator_noise_gain_is_the_ar2_variance(g):
    # int |N|^2 df / F = g (1 + g) / ((1 - g)(2 + g)) for d = 2; also = sum of squares of
    # the impulse response of N (Parseval), computed here by recursion.
    f = np.linspace(-F2 / 2, F2 / 2, 200001)
    gain = integrate.trapezoid(np.abs(transfer.integrator_ntf(f, F2, g)) ** 2, f) / F2
    expected = g * (1 + g) / ((1 - g) * (2 + g))
    assert gain == pytest.approx(expected, rel=1e-6)
    imp = np.zeros(20000)
    imp[0] = 1.0
    h = signal.lfilter([0, 0, g], [1, -1, g], imp)
    assert np.sum(h ** 2) == pytest.approx(expected, rel=1e-9)


def test_rejection_plus_noise_transfer_is_one():
    f = np.linspace(-2000, 2000, 1000)           # avoids z = 1, where L is infinite
    r, n = transfer.integrator_rtf(f, F1, 0.4, 3), transfer.integrator_ntf(f, F1, 0.4, 3)
    np.testing.assert_allclose(r + n, 1.0, atol=1e-12)
    rd = transfer.double_integrator_rtf(f, F2, 0.0625, 4.0)
    nd = transfer.double_integrator_ntf(f, F2, 0.0625, 4.0)
    np.testing.assert_allclose(rd + nd, 1.0, atol=1e-12)
    ol = transfer.integrator_open_loop(f[1:], F1, 0.4, 3)
    np.testing.assert_allclose(r[1:], 1.0 / (1.0 + ol), rtol=1e-10)


def test_low_frequency_slopes():
    f = np.array([1e-3, 2e-3])
    r = np.abs(transfer.integrator_rtf(f, F1, 0.5))
    assert r[0] == pytest.approx(2 * np.pi * f[0] / (0.5 * F1), rel=1e-5)
    assert np.log(r[1] / r[0]) / np.log(2) == pytest.approx(1.0, abs=1e-5)   # 20 dB/dec
    rd = np.abs(transfer.double_integrator_rtf(f, F2, 0.0625, 4.0))
    assert rd[0] == pytest.approx((2 * np.pi * f[0] / F2) ** 2 / 0.0625, rel=1e-5)
    assert np.log(rd[1] / rd[0]) / np.log(2) == pytest.approx(2.0, abs=1e-5)  # 40 dB/dec


def test_cao_rejects_like_the_matched_double_integrator_at_low_frequency():
    g_di = loops.matched_double_integrator_gain(PAPER)
    assert g_di == pytest.approx(0.0625)
    f = np.geomspace(1e-3, 1.0, 7)
    cao = np.abs(transfer.integrator_rtf(f, F1, 0.5) * transfer.integrator_rtf(f, F2, 0.5))
    di = np.abs(transfer.double_integrator_rtf(f, F2, g_di, 4.0))
    np.testing.assert_allclose(cao / di, 1.0, atol=1e-4)
    slope = np.diff(np.log(cao)) / np.diff(np.log(f))
    np.testing.assert_allclose(slope, 2.0, atol=1e-3)


# ---------------------------------------------------------------------------------------
# stability
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("d,gmax", [(1, 2.0), (2, 1.0), (3, (np.sqrt(5) - 1) / 2)])
def test_integrator_stability_limit(d, gmax):
    assert transfer.integrator_max_stable_gain(d) == pytest.approx(gmax, abs=1e-8)


def test_two_frame_delay_poles_and_time_domain_stability_limit():
    for g in (0.3, 0.6, 0.99):                   # |z|^2 = g for g > 1/4
        poles = np.roots(transfer.integrator_characteristic_polynomial(g, 2))
        np.testing.assert_allclose(np.abs(poles), np.sqrt(g), rtol=1e-10)
    # the simulated stage-2 loop (stage 1 open) on a step input: decays for g < 1,
    # grows for g > 1
    s = 1
    phi = np.ones(4 * 2000)
    for g, grows in ((0.95, False), (1.05, True)):
        ts = td.simulate_cascade(phi, s, loops.CascadeParams(gain1=0.0, gain2=g))
        e = np.abs(ts.residual2_t2)
        late, early = e[-200:].max(), e[200:400].max()
        assert (late > 10 * early) == grows and (late < 0.1 * early) == (not grows)


def test_double_integrator_needs_the_lead_term():
    for g in np.geomspace(1e-4, 0.9, 12):
        assert not loops.double_integrator_is_stable(
            loops.DoubleIntegratorParams(gain=g, alpha=0.0))
        poly = transfer.double_integrator_characteristic_polynomial(g, 0.0, 2)
        np.testing.assert_allclose(np.sort(np.abs(np.roots(poly)))[-1], np.sqrt(1 + g),
                                   rtol=1e-6)
    assert loops.double_integrator_is_stable(loops.DoubleIntegratorParams(gain=0.0625, alpha=4.0))
    assert loops.cascade_is_stable(PAPER)
    assert not loops.cascade_is_stable(loops.CascadeParams(gain2=1.01))


# ---------------------------------------------------------------------------------------
# averaging, upsampling, spectrum
# ---------------------------------------------------------------------------------------
def test_zoh_envelope():
    f = np.linspace(-2000, 2000, 4001)
    total = sum(multirate.zoh_upsampling_envelope(f + m * F1, F1, F2) for m in range(4))
    np.testing.assert_allclose(total, 1.0, atol=1e-12)            # variance is kept
    assert multirate.zoh_upsampling_envelope(0.0, F1, F2) == pytest.approx(1.0)
    assert multirate.zoh_upsampling_envelope(np.array([1000.0, 2000.0, -1000.0]), F1, F2) \
        == pytest.approx(0.0, abs=1e-25)
    x = np.pi * 300.0
    assert multirate.zoh_upsampling_envelope(300.0, F1, F2) == pytest.approx(
        (np.sin(x / F1) / (4 * np.sin(x / F2))) ** 2, rel=1e-12)
    per = multirate.periodize(f, lambda g: np.cos(g / 300.0) ** 2, F1, F2)
    np.testing.assert_allclose(per, np.cos(spectra.wrap_frequency(f, F1) / 300.0) ** 2
                               * multirate.zoh_upsampling_envelope(f, F1, F2), rtol=1e-12)


def test_frame_averaged_psd_keeps_the_averaged_variance():
    psd = spectra.SchematicZernikePSD(wind_speed_mps=1000.0)        # fc = 150 Hz: real aliasing
    frame = 1.0 / F1
    f = np.linspace(-F1 / 2, F1 / 2, 20001)
    lhs = integrate.trapezoid(spectra.frame_averaged_psd(f, psd, frame), f)
    rhs = 2 * sum(integrate.quad(lambda x: np.sinc(x * frame) ** 2 * psd(x), a, b,
                                 limit=400)[0] for a, b in ((0, 150), (150, 3e4), (3e4, 1e7)))
    assert lhs == pytest.approx(rhs, rel=1e-4)


def test_schematic_psd():
    assert PSD.cutoff_hz == pytest.approx(1.5)
    assert spectra.SchematicZernikePSD(radial_order=7).cutoff_hz == pytest.approx(3.0)
    tot = 2 * (integrate.quad(PSD, 0, 1.5)[0] + integrate.quad(PSD, 1.5, 2000, limit=200)[0])
    assert tot == pytest.approx(3.4, rel=1e-8)
    assert PSD(0.3) == PSD(1.4) == PSD.plateau
    assert PSD(30.0) / PSD(15.0) == pytest.approx(2 ** (-17 / 3))
    with pytest.raises(ConfigError):
        spectra.SchematicZernikePSD(radial_order=0)
    with pytest.raises(ConfigError):
        loops.CascadeParams(f2_hz=1500.0)


def test_intersampling_variance_matches_its_small_frame_expansion():
    # 1 - sinc^2(pi f T) ~ (pi f T)^2 / 3 for f T << 1, so with the schematic spectrum
    # Var = (pi T)^2 / 3 * 2 A fc^3 (1/3 + 3/8) up to O((fc T)^2) corrections
    v = spectra.intersampling_variance_sinc(PSD, 1e-3)
    approx = (np.pi * 1e-3) ** 2 / 3 * 2 * PSD.plateau * 1.5 ** 3 * (1 / 3 + 3 / 8)
    assert v == pytest.approx(approx, rel=1e-3)


# ---------------------------------------------------------------------------------------
# multi-rate decomposition
# ---------------------------------------------------------------------------------------
def test_decomposition_identities():
    s = multirate.analyze(PAPER, loops.DoubleIntegratorParams(), PSD)
    # T2 frames see Eq. (4) with T1 minus the stage-2 inter-sampling part, Eq. (4) with T2
    assert s.var_intersampling_decomposition + s.var_intersampling_stage2 == pytest.approx(
        s.var_intersampling, rel=1e-4)
    # phi_is has zero mean over every T1 frame: no lag-0 cross term in the stage-2 input
    assert s.var_stage2_input == pytest.approx(
        s.var_intersampling_decomposition + s.var_residual_stage1, rel=1e-5)
    assert s.var_input == pytest.approx(3.4, rel=1e-4)


def test_exact_residual_reduces_to_known_cases():
    f = spectra.default_grid(F1, F2, PSD, 800)
    # stage 2 open: the residual variance is exactly Var(is) + Var(stage-1 residual)
    c = multirate.cascade_psds(f, loops.CascadeParams(gain2=0.0), PSD)
    assert c.variance("residual") == pytest.approx(c.variance("residual_decomposition"),
                                                   rel=1e-5)
    # stage 1 open: a single LTI loop at F2
    c = multirate.cascade_psds(f, loops.CascadeParams(gain1=0.0), PSD)
    ref = (np.abs(transfer.integrator_rtf(f, F2, 0.5)) ** 2
           * spectra.frame_averaged_psd(f, PSD, 1 / F2))
    np.testing.assert_allclose(c.residual, ref, rtol=1e-10, atol=1e-30)
    # equal rates: two LTI loops in series
    c = multirate.cascade_psds(f / 4, loops.CascadeParams(f2_hz=F1), PSD)
    r = transfer.integrator_rtf(f / 4, F1, 0.5)
    ref = np.abs(r ** 2 * r ** 2) * spectra.frame_averaged_psd(f / 4, PSD, 1 / F1)
    np.testing.assert_allclose(c.residual, ref, rtol=1e-10, atol=1e-30)
    np.testing.assert_allclose(c.intersampling, 0.0, atol=1e-30)


# ---------------------------------------------------------------------------------------
# time-domain simulation
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("d,s,g1,g2", [(2, 3, 0.5, 0.5), (1, 2, 0.9, 0.3), (3, 4, 0.2, 0.6)])
def test_numba_kernel_matches_numpy_reference(d, s, g1, g2, rng):
    p = loops.CascadeParams(gain1=g1, gain2=g2, delay_frames=d)
    n_fine = 4 * s * 500
    phi = np.cumsum(rng.standard_normal(n_fine)) * 0.01
    w1, w2 = rng.standard_normal(500) * 0.02, rng.standard_normal(2000) * 0.02
    a = td.simulate_cascade(phi, s, p, w1, w2)
    b = td.simulate_cascade_reference(phi, s, p, w1, w2)
    np.testing.assert_allclose(a.residual1, b.residual1, atol=1e-11)
    np.testing.assert_allclose(a.residual2, b.residual2, atol=1e-11)
    with pytest.raises(ConfigError):
        td.simulate_cascade(phi[:-1], s, p)


@pytest.mark.parametrize("f0", [40.0, 940.0])
def test_sine_leaves_lines_at_pm_f0_plus_m_f1(f0):
    s = 4
    dt = PAPER.t2_s / s
    burn_s, win = 0.25, 4000                     # 0.25 s transient, 1 s = 1 Hz bins
    phi = td.sine_cell_averages(int((burn_s + 1.0) * F2 * s), dt, f0, phase_rad=0.3)
    e = td.simulate_cascade(phi, s, PAPER).residual2_t2[-win:]
    x = np.fft.fft(e) / win
    fk = np.fft.fftfreq(win, 1 / F2)
    lf, lc = multirate.sine_response_lines(f0, PAPER, phase_rad=0.3)
    support = {round(float(spectra.wrap_frequency(sg * f0 + m * F1, F2)), 6)
               for sg in (1, -1) for m in range(-4, 5)}
    assert set(np.round(lf, 6)) == support and len(lf) == 8
    on = np.isin(np.round(fk, 6), lf)
    assert np.sum(np.abs(x[~on]) ** 2) < 1e-24 * np.sum(np.abs(x) ** 2)
    for f, c in zip(lf, lc):
        k = int(np.argmin(np.abs(fk - f)))
        t0 = burn_s                               # the window starts at t = 0.25 s
        assert x[k] == pytest.approx(c * np.exp(2j * np.pi * f * t0), rel=1e-8, abs=1e-14)


def _periodic_runs(params, psd, n_fine, s, n_real, seed):
    """Mean squares (second period of a twice-repeated periodic input = steady state)."""
    rng = np.random.default_rng(seed)
    dt = params.t2_s / s
    n1, n2 = n_fine // (s * params.ratio), n_fine // s
    rows, periodograms = [], []
    for _ in range(n_real):
        phi = td.stationary_process(psd, n_fine, dt, rng, gaussian=False)
        w1 = rng.standard_normal(n1) * np.sqrt(params.noise_var1)
        w2 = rng.standard_normal(n2) * np.sqrt(params.noise_var2)
        ts = td.simulate_cascade(np.tile(phi, 2), s, params, np.tile(w1, 2), np.tile(w2, 2))
        e2 = ts.residual2_t2[n2:]
        rows.append([np.mean(ts.intersampling[n_fine:] ** 2),
                     np.mean(ts.intersampling_t2[n2:] ** 2),
                     np.mean(ts.residual1_t2[n2:] ** 2), np.mean(e2 ** 2)])
        periodograms.append(td.periodogram(e2, params.t2_s))
    return np.array(rows), periodograms


@pytest.mark.parametrize("noise,g1,g2", [(0.0, 0.5, 0.5), (4e-4, 0.13, 0.10)])
def test_random_process_variances_and_spectra_agree_with_theory(noise, g1, g2):
    p = loops.CascadeParams(gain1=g1, gain2=g2, noise_var1=noise, noise_var2=noise)
    s, n_fine = 4, 2 ** 18                       # 16.4 s per realisation
    rows, periodograms = _periodic_runs(p, PSD, n_fine, s, 6, seed=7)
    mean = rows.mean(axis=0)
    sem = rows.std(axis=0, ddof=1) / np.sqrt(len(rows))
    # theory on the FFT grid of the periodic T2 sequence (Riemann sum of the PSD)
    fk = np.fft.fftfreq(n_fine // s, p.t2_s)
    df = fk[1]
    c = multirate.cascade_psds(fk, p, PSD)
    # fine-grid inter-sampling phi_i - mean of the M = 16 samples of its T1 frame:
    # 1 - |Dirichlet_M|^2 instead of 1 - sinc^2; -> Eq. (4)(T1) - Eq. (4)(dt) for M >> 1
    dt, m_fine = p.t2_s / s, 4 * s
    ff = np.fft.fftfreq(n_fine, dt)
    dir2 = np.ones_like(ff)
    nz = ff != 0
    dir2[nz] = (np.sin(np.pi * ff[nz] * m_fine * dt)
                / (m_fine * np.sin(np.pi * ff[nz] * dt))) ** 2
    is_fine = np.sum((1 - dir2) * PSD(ff)) / (n_fine * dt)
    assert is_fine == pytest.approx(spectra.intersampling_variance_sinc(PSD, p.t1_s)
                                    - spectra.intersampling_variance_sinc(PSD, dt), rel=2e-3)
    theory = [is_fine, np.sum(c.intersampling) * df, np.sum(c.stage2_input) * df,
              np.sum(c.residual) * df]
    for m, e, t in zip(mean, sem, theory):
        assert abs(m - t) < 4 * e + 1e-4 * t, (m, e, t)
    assert sem[3] < 0.02 * mean[3]                # the check has teeth
    # integrated analytic variance equals the Riemann sum (fine grid, smooth PSD)
    summary = multirate.analyze(p, loops.DoubleIntegratorParams(), PSD)
    assert summary.var_residual_cao == pytest.approx(theory[3], rel=2e-3)
    # spectra: periodogram band powers against the analytic PSD
    f_per = periodograms[0][0]
    s_th = multirate.cascade_psds(f_per, p, PSD).residual
    bands = [(0, 20), (20, 200), (200, 900), (900, 1100), (1100, 1900), (1900, 2001)]
    for lo, hi in bands:
        sel = (np.abs(f_per) >= lo) & (np.abs(f_per) < hi)
        meas = np.array([np.sum(sp[1][sel]) * df for sp in periodograms])
        th = np.sum(s_th[sel]) * df
        assert abs(meas.mean() - th) < 4 * meas.std(ddof=1) / np.sqrt(len(meas)) + 1e-4 * th, \
            (lo, hi, meas.mean(), th)


def test_gaussian_synthesis_has_the_requested_spectrum():
    psd = spectra.SchematicZernikePSD(wind_speed_mps=2000.0, band_hz=500.0)   # fc = 300 Hz
    rng = np.random.default_rng(3)
    n, dt = 1024, 1e-3
    ms = np.array([np.mean(td.stationary_process(psd, n, dt, rng) ** 2) for _ in range(400)])
    expected = np.sum(psd(np.fft.fftfreq(n, dt))) / (n * dt)
    assert abs(ms.mean() - expected) < 4 * ms.std(ddof=1) / np.sqrt(ms.size)
    x = td.stationary_process(psd, n, dt, rng, gaussian=False)
    assert np.mean(x ** 2) == pytest.approx(expected, rel=1e-10)


# ---------------------------------------------------------------------------------------
# tuning
# ---------------------------------------------------------------------------------------
def test_tuned_gains_are_a_local_minimum():
    noisy = loops.CascadeParams(noise_var1=4e-4, noise_var2=4e-4)
    tc = tuning.tune_cascade_gains(noisy, PSD)
    v = tc.variance
    assert v < multirate.cascade_residual_variance(noisy, PSD)
    g1, g2 = tc.params.gain1, tc.params.gain2
    for dg1, dg2 in ((0.01, 0), (-0.01, 0), (0, 0.01), (0, -0.01)):
        trial = loops.CascadeParams(gain1=g1 + dg1, gain2=g2 + dg2, noise_var1=4e-4,
                                 noise_var2=4e-4)
        assert multirate.cascade_residual_variance(trial, PSD) > v
    di = loops.DoubleIntegratorParams(noise_var=4e-4)
    tdi = tuning.tune_double_integrator(di, PSD)
    assert loops.double_integrator_is_stable(tdi.params)
    assert tdi.variance < multirate.double_integrator_residual_variance(di, PSD)
    g, a = tdi.params.gain, tdi.params.alpha
    for fg, da in ((1.03, 0), (0.97, 0), (1, 0.3), (1, -0.3)):
        trial = loops.DoubleIntegratorParams(gain=g * fg, alpha=a + da, noise_var=4e-4)
        assert multirate.double_integrator_residual_variance(trial, PSD) > tdi.variance


# ---------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------
def _cli(args):
    code, out, err = run_cli(["analyze", *args])
    assert code == 0, err
    return out


def test_cli_json_defaults_are_the_papers_case():
    doc = json.loads(_cli(["--json"]))
    s = multirate.analyze(PAPER, loops.DoubleIntegratorParams(), PSD)
    for key in ("var_intersampling", "var_residual_cao", "var_residual_double_integrator"):
        assert doc[key] == pytest.approx(getattr(s, key), rel=1e-12)
    assert (doc["gain1"], doc["gain2"], doc["di_gain"], doc["di_alpha"]) == (0.5, 0.5,
                                                                            0.0625, 4.0)
    assert doc["cascade"]["noise_var1"] == 0.0 and doc["tuned"] is False


def test_cli_tune_with_noise_reports_the_tuned_gains():
    doc = json.loads(_cli(["--tune", "--noise-var", "4e-4", "--json"]))
    assert doc["tuned"] is True
    assert doc["var_residual_cao"] < doc["untuned"]["var_residual_cao"]
    assert doc["var_residual_double_integrator"] < doc["untuned"][
        "var_residual_double_integrator"]
    assert 0 < doc["gain1"] < 1 and 0 < doc["gain2"] < 1 and doc["di_gain"] > 0
    assert "Var(CAO residual), exact" in _cli(["--tune", "--noise-var", "4e-4"])


def test_cli_plot_writes_the_five_figures(tmp_path):
    out = tmp_path / "figs"
    doc = json.loads(_cli(["--plot", str(out), "--json"]))
    for name in ("sinus", "RTFs", "PSDs", "NRTFs", "PSDsNoise"):
        data = (out / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10000
    assert len(doc["figures"]) == 5


@pytest.mark.parametrize("args,msg", [
    (["--gain1", "1.2"], "gain1: the integrator loop with a 2-frame delay is stable for"),
    (["--f2", "1500"], "f2_hz: must be an integer multiple of f1_hz"),
    (["--order", "0"], "radial_order: must be >= 1"),
    (["--di-alpha", "0"], "di-gain: the double integrator"),
])
def test_cli_user_errors_are_one_line(args, msg):
    code, _, err = run_cli(["analyze", *args])
    assert code == 2
    assert msg in err and err.count("\n") == 1


# ---- a general controller in the multi-rate analysis ------------------------------------

def test_discrete_controller_reproduces_the_integrator_and_the_double_integrator():
    """C = B/A with the integrator's and the double integrator's coefficients gives their
    closed-form R, N and characteristic polynomials (to rounding)."""
    f = np.linspace(-F2 / 2, F2 / 2, 2001)
    f = f[f != 0]                                        # the integrator's 0/0 at z = 1
    for g, d in ((0.5, 2), (0.3, 1), (0.4, 3)):
        c = transfer.DiscreteController.integrator(g)
        np.testing.assert_allclose(c.rtf(f, F2, d), transfer.integrator_rtf(f, F2, g, d),
                                   rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(c.ntf(f, F2, d), transfer.integrator_ntf(f, F2, g, d),
                                   rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(c.open_loop(f, F2, d),
                                   transfer.integrator_open_loop(f, F2, g, d), rtol=1e-12)
        np.testing.assert_array_equal(c.characteristic_polynomial(d),
                                      transfer.integrator_characteristic_polynomial(g, d))
    c = transfer.DiscreteController.double_integrator(0.06, 4.0)
    np.testing.assert_allclose(c.rtf(f, F2, 2),
                               transfer.double_integrator_rtf(f, F2, 0.06, 4.0, 2),
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(c.ntf(f, F2, 2),
                               transfer.double_integrator_ntf(f, F2, 0.06, 4.0, 2),
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(c.characteristic_polynomial(2),
                               transfer.double_integrator_characteristic_polynomial(0.06, 4.0),
                               rtol=1e-15)


def test_cascade_with_controllers_given_as_transfer_functions():
    """Integrators given as DiscreteController: the same cascade PSDs and stability as the
    default gains; a stage-2 double integrator changes the residual as its R2 says (the
    exact residual is |R2|^2 times the stage-2 input plus the stage-2 noise), and an
    unstable controller makes the cascade unstable."""
    f = spectra.default_grid(F1, F2, PSD, 800)
    base = loops.CascadeParams(gain1=0.4, gain2=0.6, noise_var1=1e-3, noise_var2=2e-3)
    given = replace(base, controller1=transfer.DiscreteController.integrator(0.4),
                    controller2=transfer.DiscreteController.integrator(0.6))
    a, b = multirate.cascade_psds(f, base, PSD), multirate.cascade_psds(f, given, PSD)
    for name in ("residual", "stage2_input", "stage1_residual", "residual_decomposition"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-9, atol=1e-30)
    assert loops.cascade_is_stable(given)
    di = transfer.DiscreteController.double_integrator(0.05, 4.0)
    p = replace(base, controller2=di)
    c = multirate.cascade_psds(f, p, PSD)
    np.testing.assert_allclose(c.stage2_input, a.stage2_input, rtol=1e-12)   # stage 1 same
    r2 = np.abs(di.rtf(f, F2, 2)) ** 2
    n2 = np.abs(di.ntf(f, F2, 2)) ** 2 * base.noise_var2 / F2
    np.testing.assert_allclose(c.residual, r2 * c.stage2_input + n2, rtol=1e-9, atol=1e-30)
    assert abs(c.variance("residual") / a.variance("residual") - 1) > 1e-3
    assert loops.cascade_is_stable(p)
    assert not loops.cascade_is_stable(
        replace(base, controller2=transfer.DiscreteController.double_integrator(0.05, 0.0)))
    with pytest.raises(ConfigError, match="integrator gains"):
        tuning.tune_cascade_gains(p, PSD)
    with pytest.raises(ConfigError, match="controller1 / controller2 must be None"):
        td.simulate_cascade_reference(np.zeros(64), 4, p)
    with pytest.raises(ConfigError, match="controller1 must be None"):   # stage 2 only
        td.simulate_cascade(np.zeros(64), 4, replace(base, controller1=di))
    with pytest.raises(ConfigError, match="a_0 must not be 0"):
        transfer.DiscreteController((1.0,), (0.0, 1.0))
    with pytest.raises(ConfigError, match="controller2"):
        loops.CascadeParams(controller2=(1.0, 2.0))
    # the JSON document of `analyze` has no controller keys by default
    s = multirate.analyze(base, loops.DoubleIntegratorParams(), PSD, f_hz=f).to_dict()
    assert not any(k.startswith("controller") for k in s["cascade"])
