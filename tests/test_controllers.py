"""Stage-2 controllers beyond the integrator (issue 22): the general linear controller,
the notch (resonant) integrator, the POL predictor, and their Sec. 2 analysis (each design
a DiscreteController, analysed as CascadeParams.controller2)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from caosweep.control import designs
from caosweep.control import timedomain as td
from caosweep.control.integrator import DelayedIntegrator
from caosweep.control.linear import LinearModalController
from caosweep.control.loops import CascadeParams, DoubleIntegratorParams
from caosweep.control.margins import loop_margins
from caosweep.control.multirate import analyze
from caosweep.control.notch import make_notch_integrator
from caosweep.control.predictive import (
    PredictiveController,
    autocovariance,
    wiener_predictor,
)
from caosweep.control.spectra import SchematicZernikePSD
from caosweep.control.transfer import DiscreteController


def test_linear_controller_is_the_integrator_for_b_g_a_1_minus_z():
    rng = np.random.default_rng(3)
    for d in (1, 2, 3):
        ref = DelayedIntegrator(5, 0.4, d)
        lin = LinearModalController(5, [0.4], [1.0, -1.0], d)
        for _ in range(50):
            m = rng.standard_normal(5)
            np.testing.assert_allclose(lin.step(m), ref.step(m), rtol=0, atol=1e-12)
            np.testing.assert_allclose(lin.applied, ref.applied, rtol=0, atol=1e-12)


def test_linear_controller_filters_per_mode_like_lfilter():
    from scipy import signal
    rng = np.random.default_rng(4)
    b = np.array([[0.3, 0.1, -0.05], [0.2, 0.0, 0.0]])
    a = np.array([[1.0, -0.5, 0.06], [1.0, -0.9, 0.0]])
    ctl = LinearModalController(2, b, a, 1)
    x = rng.standard_normal((200, 2))
    out = np.array([ctl.step(v) for v in x])        # u_{k+1} = c_k = -(B/A) x
    for i in range(2):
        np.testing.assert_allclose(out[:, i], -signal.lfilter(b[i], a[i], x[:, i]),
                                   atol=1e-12)


def test_general_time_domain_equals_the_numba_kernel_for_the_integrator():
    """The runtime-controller loop of simulate_cascade (a stage-2 DiscreteController) with
    the integrator's coefficients equals the numba kernel of the integrator cascade."""
    p = CascadeParams(gain1=0.4, gain2=0.3)
    rng = np.random.default_rng(5)
    phi = rng.standard_normal(8 * 4 * 100)
    w1, w2 = rng.standard_normal(100) * 0.1, rng.standard_normal(400) * 0.1
    ref = td.simulate_cascade(phi, 8, p, w1, w2)
    got = td.simulate_cascade(phi, 8, replace(p, controller2=DiscreteController.integrator(
        0.3)), w1, w2)
    np.testing.assert_allclose(got.residual2, ref.residual2, atol=1e-12)


def _line(x, dt, f0):
    """Complex amplitude of exp(i 2 pi f0 t) in x sampled at dt (whole periods)."""
    t = np.arange(x.size) * dt
    return np.mean(x * np.exp(-2j * np.pi * f0 * t))


@pytest.mark.parametrize("m", [1, 2])
def test_notch_removes_the_line_at_m_f1_in_the_time_domain(m):
    """A sine at m F1 passes stage 1 untouched (its T1 average is zero) and reaches stage 2
    as a line at m F1: the integrator leaves |R2(m F1)| of it (1.265 and 0.8 for g2 = 0.5),
    the notch design far less; both equal the analytic |R2| of CascadeParams.rejection."""
    p = CascadeParams(gain1=0.5, gain2=0.5)
    s = 4
    f0 = m * p.f1_hz
    n_fine = s * round(p.f2_hz)                       # 1 s, the last quarter analysed
    # (phase 0.7 rad: the T2 averages of a zero-phase cosine at F2/2 vanish)
    phi = td.sine_cell_averages(n_fine, p.t2_s / s, f0, phase_rad=0.7)
    burn = 3 * n_fine // 4
    amp_in = abs(_line(td.simulate_cascade(phi, s, p).residual1_t2[burn // s:], p.t2_s, f0))
    out = {}
    for name in ("integrator", "integrator_notch"):
        pc = replace(p, controller2=designs.design(name, p, notch_gain=0.1,
                                                   notch_radius=0.995))
        ts = td.simulate_cascade(phi, s, pc)
        out[name] = abs(_line(ts.residual2_t2[burn // s:], p.t2_s, f0)) / amp_in
        theory = abs(pc.rejection(2, np.array([f0 - 1e-9]))[0])
        assert out[name] == pytest.approx(theory, rel=1e-3), name
    assert out["integrator"] > 0.79
    assert out["integrator_notch"] < 0.12 * out["integrator"]     # 0.073 and 0.112


def test_make_notch_integrator_zero_notch_gain_is_the_integrator():
    rng = np.random.default_rng(6)
    a = make_notch_integrator(3, 0.5, 0.0, 0.99, 1000.0, 4000.0, 2)
    b = DelayedIntegrator(3, 0.5, 2)
    for _ in range(20):
        m = rng.standard_normal(3)
        np.testing.assert_allclose(a.step(m), b.step(m), atol=1e-12)


def _ar_process(coefs, n, rng, sigma=1.0, burn=2000):
    e = rng.standard_normal(n + burn) * sigma
    x = np.zeros(n + burn)
    for k in range(n + burn):
        x[k] = e[k] + sum(c * x[k - 1 - i] for i, c in enumerate(coefs) if k - 1 - i >= 0)
    return x[burn:]


@pytest.mark.parametrize("coefs,horizon", [((0.9,), 1), ((0.9,), 2), ((1.2, -0.5), 1),
                                           ((1.2, -0.5), 2)])
def test_predictor_error_on_a_known_ar_process_matches_theory(coefs, horizon):
    """Trained on 40000 samples of an AR(p) process, the h-step predictor's error on an
    independent segment is sigma^2 sum_{j<h} psi_j^2 (psi: impulse response of the AR
    filter): 1 for one step, 1 + 0.81 for AR(1) a = 0.9 two steps, 1 + 1.44 for the AR(2)."""
    rng = np.random.default_rng(7)
    x = _ar_process(coefs, 80000, rng)
    train, test = x[:40000], x[40000:]
    h, err_fit = wiener_predictor(autocovariance(train, 6 + horizon), 6, horizon)
    psi = [1.0]
    for j in range(1, horizon):
        psi.append(sum(c * psi[j - 1 - i] for i, c in enumerate(coefs) if j - 1 - i >= 0))
    theory = float(np.sum(np.square(psi)))
    pred = np.array([h[0] @ test[k - np.arange(6)] for k in range(6, test.size - horizon)])
    err = test[6 + horizon:] - pred
    # standard error of a variance estimate from 40000 (correlated for h > 1) samples: ~1 %
    assert np.var(err) == pytest.approx(theory, rel=0.03)
    assert err_fit[0] == pytest.approx(theory, rel=0.03)
    if horizon == 1:                     # the one-step predictor is the AR model itself
        np.testing.assert_allclose(h[0][:len(coefs)], coefs, atol=0.02)
        np.testing.assert_allclose(h[0][len(coefs):], 0.0, atol=0.02)


def test_predictive_controller_pol_reconstruction_and_switch():
    """With a unit-gain WFS the POL sequence is the disturbance; after training, the loop
    residual is the predictor's error: for an AR(1) disturbance with a = 0.95, d = 2, the
    residual variance is 1 + a^2 (theory), below the integrator's."""
    rng = np.random.default_rng(8)
    psi = _ar_process((0.95,), 30000, rng)
    ctl = PredictiveController(1, 0.5, order=4, train_start_frames=500,
                               train_frames=10000, delay_frames=2)
    res = np.empty(psi.size)
    for k, v in enumerate(psi):
        res[k] = v + ctl.applied[0]
        ctl.step(np.array([res[k]]))
    assert ctl.frozen
    np.testing.assert_allclose(ctl.coefficients[0], [0.95 ** 2, 0, 0, 0], atol=0.03)
    assert np.var(res[12000:]) == pytest.approx(1 + 0.95 ** 2, rel=0.05)


def test_analysis_notch_and_predictor_beat_the_integrator_on_the_papers_case():
    """Sec. 2 noise-free case (g1 = g2 = 0.5): the integrator's 1.943e-5 (CONTROL.md) is
    dominated by the inter-sampling lines; resonant terms at F1 and 2 F1 and the model
    predictor remove most of them.  The general formula reproduces the integrator exactly."""
    p = CascadeParams()
    psd = SchematicZernikePSD()
    ref = analyze(p, DoubleIntegratorParams(), psd).var_residual_cao
    def report(c2):
        return designs.analyze_controller(replace(p, controller2=c2), psd)

    integ = report(designs.design("integrator", p))
    assert integ["var_residual"] == pytest.approx(ref, rel=1e-9)
    notch = report(designs.design("integrator_notch", p, notch_gain=0.05, notch_radius=0.99))
    assert notch["var_residual"] < 0.1 * ref
    pred = report(designs.design("predictive", p, psd, order=8))
    assert pred["var_residual"] < 0.01 * ref


def test_margins_of_the_integrator_match_closed_forms():
    """d = 2: stable for 0 < g < 1, so kappa_high = 1/g; phase margin from |L| = 1."""
    m = loop_margins(DiscreteController.integrator(0.5), 2, 4000.0)
    assert m.kappa_high == pytest.approx(2.0, rel=1e-5)
    assert m.gain_margin_db == pytest.approx(20 * np.log10(2), rel=1e-4)
    # |L| = g / |2 sin(w/2)| = 1 at w0 = 2 asin(g/2); PM = 180 - 90 - w0/2 - 2 w0 ... in deg
    w0 = 2 * np.arcsin(0.25)
    pm = 180 + np.degrees(-2 * w0 - (np.pi / 2 - w0 / 2))
    assert m.phase_margin_deg == pytest.approx(pm, abs=0.05)
    assert m.modulus_margin == pytest.approx(1 / 2.197, rel=2e-3)


def test_unstable_design_is_refused_in_one_line():
    from caosweep.config import ConfigError
    p = CascadeParams(gain2=0.5)
    des = designs.design("integrator_notch", p, notch_gain=3.0, notch_radius=0.999)
    with pytest.raises(ConfigError, match="unstable") as exc:
        designs.require_stable(replace(p, controller2=des))
    assert "\n" not in str(exc.value)


def test_cli_analyze_controller_prints_margins_and_refuses_unstable():
    import json

    from conftest import run_cli
    code, out, _ = run_cli(["analyze", "--controller", "integrator_notch", "--json"])
    assert code == 0
    doc = json.loads(out)
    assert doc["controller"] == "integrator_notch" and doc["gain_margin_db"] > 0
    assert doc["var_residual"] < doc["var_integrator_residual"]
    code, out, _ = run_cli(["analyze", "--controller", "predictive"])
    assert code == 0 and "gain margin" in out and "phase margin" in out
    code, _, err = run_cli(["analyze", "--controller", "integrator_notch", "--notch-gain",
                            "3", "--notch-radius", "0.999"])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "unstable" in err
