"""Issue 22: the LQG stage-2 controller (caosweep/control/lqg.py): steady-state Kalman
predictor of an AR + white-noise model, its transfer function, identification from POL
data, the runtime controller and the Sec. 2 analysis with margins."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import lfilter

from caosweep.control import designs, lqg
from caosweep.control.linear import LinearModalController
from caosweep.control.loops import CascadeParams
from caosweep.control.predictive import autocovariance
from caosweep.control.spectra import SchematicZernikePSD

AR2 = lqg.ARNoiseModel((1.2, -0.5), 1.0, 0.5)


def _ar_with_noise(model, n, seed):
    rng = np.random.default_rng(seed)
    psi = lfilter([1.0], np.concatenate([[1.0], -np.asarray(model.ar)]),
                  rng.normal(0, np.sqrt(model.innovation_var), n))
    return psi, psi + rng.normal(0, np.sqrt(model.noise_var), n)


def _run_predictor(design, pol):
    """y_k = psi_{k+d|k} and s_k = x_{k|k-1} of the state-space predictor on ``pol``."""
    a_s, b_s, c_s, d_s = design.state_space()
    s = np.zeros(a_s.shape[0])
    y, s_hist = np.empty(pol.size), np.empty((pol.size, s.size))
    for k, p in enumerate(pol):
        s_hist[k] = s
        y[k] = c_s @ s + d_s * p
        s = a_s @ s + b_s * p
    return y, s_hist


@pytest.mark.parametrize("model", [AR2, lqg.ARNoiseModel((0.95,), 1.0, 2.0)])
def test_kalman_errors_match_the_riccati_solution(model):
    """On 200000 samples of an AR process + white noise the one-step error of the
    steady-state Kalman filter is P_00 of the DARE and the two-step prediction error
    (the frozen loop's residual) is ``H (F^2 P_f F^2' + Q + F Q F') H'`` (2 %)."""
    psi, pol = _ar_with_noise(model, 200_000, 1)
    dz = lqg.LQGDesign.from_model(model, delay_frames=2)
    y, s = _run_predictor(dz, pol)
    burn = 1000
    e1 = np.var(psi[burn:] - s[burn:, 0])
    e2 = np.var(psi[burn + 2:] - y[burn:-2])
    assert e1 == pytest.approx(dz.one_step_error_var, rel=0.02)
    assert e2 == pytest.approx(dz.residual_var, rel=0.02)
    # the Kalman predictor beats the naive one (the last POL sample) and cannot beat
    # the noise-free innovation floor (1 + a_1^2) sigma_e^2 of a 2-step prediction
    assert dz.residual_var < np.var(psi[2:] - pol[:-2])
    assert dz.residual_var > model.innovation_var * (1 + model.ar[0] ** 2)


def test_transfer_function_is_the_state_space_predictor_and_closes_the_loop():
    """H_K = N/D of :meth:`prediction_filter` gives the state-space output sample for
    sample; the DiscreteController ``C = H_K / (1 - z^-2 H_K)`` run by the general linear
    controller in a unit-gain loop (m = psi + u + w) leaves the Riccati residual (3 %)."""
    dz = lqg.LQGDesign.from_model(AR2, 2)
    psi, pol = _ar_with_noise(AR2, 60_000, 2)
    num, den = dz.prediction_filter()
    assert den[0] == 1.0
    y, _ = _run_predictor(dz, pol)
    assert np.allclose(lfilter(num, den, pol), y, rtol=1e-9, atol=1e-9)
    ctl = LinearModalController.from_transfer(1, dz.transfer(), 2)
    w = pol - psi
    res = np.empty(psi.size)
    for k in range(psi.size):
        res[k] = psi[k] + ctl.applied[0]
        ctl.step(np.array([res[k] + w[k]]))
    assert np.var(res[1000:]) == pytest.approx(dz.residual_var, rel=0.03)


@pytest.mark.parametrize("model,tol_a", [(lqg.ARNoiseModel((0.95,), 1.0, 2.0), 0.02),
                                         (AR2, 0.05)])
def test_identification_recovers_the_ar_model_and_the_noise(model, tol_a):
    """Modified Yule-Walker on the POL autocovariance of 100000 samples: the AR
    coefficients to ``tol_a``, the noise and disturbance variances to 2 % of the POL
    variance r_0 (the estimator rests on two or three lags, so its spread is that of
    r_1..r_4), the innovation variance to 10 %."""
    _, pol = _ar_with_noise(model, 100_000, 3)
    r = autocovariance(pol, 8)[0]
    fit = lqg.fit_ar_noise(r, len(model.ar), 4)
    assert np.allclose(fit.ar, model.ar, atol=tol_a)
    assert abs(fit.noise_var - model.noise_var) < 0.02 * r[0]
    assert abs(fit.disturbance_var - model.disturbance_var) < 0.02 * r[0]
    assert fit.innovation_var == pytest.approx(model.innovation_var, rel=0.1)


def test_nonstationary_fit_is_pulled_inside_the_unit_circle():
    r = np.ones(5)                     # a random walk's lags: a = 1 would be fitted
    fit = lqg.fit_ar_noise(r, 1, 4)
    assert abs(fit.ar[0]) <= lqg.MAX_POLE + 1e-12
    assert fit.noise_var > 0


def test_runtime_controller_trains_then_leaves_the_riccati_residual():
    """Unit-gain loop, two modes (AR(2) + noise and AR(1) + noise), integrator (g = 0.3)
    during 4000 training frames, then the identified Kalman predictor: the residual
    variance after the switch is the Riccati value of the true model (6 %)."""
    models = [AR2, lqg.ARNoiseModel((0.95,), 1.0, 2.0)]
    n, train = 44_000, 4000
    data = [_ar_with_noise(m, n, 10 + i) for i, m in enumerate(models)]
    psi = np.stack([d[0] for d in data])
    w = np.stack([d[1] - d[0] for d in data])
    ctl = lqg.LQGController(2, 0.3, 2, 100, train, 2)
    res = np.empty_like(psi)
    for k in range(n):
        res[:, k] = psi[:, k] + ctl.applied
        ctl.step(res[:, k] + w[:, k])
    assert ctl.frozen
    after = res[:, 100 + train + 500:]
    for i, m in enumerate(models):
        true = lqg.LQGDesign.from_model(lqg.ARNoiseModel(
            tuple(m.ar) + (0.0,) * (2 - len(m.ar)), m.innovation_var, m.noise_var), 2)
        assert np.var(after[i]) == pytest.approx(true.residual_var, rel=0.06)


def test_lqg_design_in_the_cascade_analysis_is_stable_with_margins():
    """The Sec. 2 model design (schematic n = 3, paper noise 4e-4): a stable loop with
    finite margins and the noise variance of the model recovered by the identification
    (the estimator the loop uses) to 5 %."""
    psd = SchematicZernikePSD(radial_order=3)
    p = CascadeParams(gain1=0.13, gain2=0.10, noise_var1=4e-4, noise_var2=4e-4)
    c = designs.design("lqg", p, psd)
    assert c.name == "lqg"
    assert c.parameters["noise_var"] == pytest.approx(4e-4, rel=0.05)
    doc = designs.analyze_controller(replace(p, controller2=c), psd)
    assert doc["spectral_radius"] < 1
    assert doc["kappa_high"] > 2 and doc["kappa_low"] == 0
    assert 30 < doc["phase_margin_deg"] < 180 and doc["modulus_margin"] > 0.5
    assert np.isfinite(doc["var_residual"])


def test_cli_analyze_controller_lqg_prints_margins():
    from typer.testing import CliRunner

    from caosweep.cli import app
    out = CliRunner().invoke(app, ["analyze", "--controller", "lqg", "--noise-var", "4e-4",
                                   "--lqg-ar-order", "1"])
    assert out.exit_code == 0, out.output
    assert "stage-2 controller lqg" in out.output and "gain margin" in out.output


def test_kolmogorov_bound_of_known_processes_and_of_the_kalman_design():
    """The d-step bound from the log spectrum: AR(1) without noise ``s_e^2 (1 + a^2)``
    (d = 2) and ``s_e^2`` (d = 1); for AR(2) + white noise it is the Kalman predictor's
    Riccati residual plus sigma_w^2 (the Kalman filter is the optimal linear predictor
    of a Gaussian ARMA sequence), to 1e-6."""
    n = 4096
    w = 2 * np.pi * np.arange(n) / n
    s_ar1 = 1.0 / np.abs(1 - 0.9 * np.exp(-1j * w)) ** 2
    assert lqg.kolmogorov_prediction_error(np.log(s_ar1), 2)[0] == pytest.approx(1.81)
    assert lqg.kolmogorov_prediction_error(np.log(s_ar1), 1)[0] == pytest.approx(1.0)
    m = AR2
    s = m.innovation_var / np.abs(1 - 1.2 * np.exp(-1j * w) + 0.5 * np.exp(-2j * w)) ** 2
    bound = lqg.kolmogorov_prediction_error(np.log(s + m.noise_var), 2)[0] - m.noise_var
    assert bound == pytest.approx(lqg.LQGDesign.from_model(m, 2).residual_var, rel=1e-6)


def test_identify_picks_a_design_no_worse_than_the_true_model_on_fresh_data():
    """:func:`identify` on 20000 samples of AR(2) + noise, evaluated on an independent
    segment: its residual (prediction error minus sigma_w^2) is within 3 % of the true
    model's Riccati residual, and the loop is stable for optical gains in [0.3, 1]."""
    _, train = _ar_with_noise(AR2, 20_000, 21)
    psi, test = _ar_with_noise(AR2, 100_000, 22)
    dz, factor = lqg.identify(train, 2, 2, 0.3)
    assert lqg.loop_is_robust(dz, 0.3)
    res = lqg.prediction_error(dz, test) - AR2.noise_var
    assert res == pytest.approx(lqg.LQGDesign.from_model(AR2, 2).residual_var, rel=0.03)


def test_robust_design_inflates_the_noise_until_low_optical_gains_are_stable():
    """A near-double-integrator model with almost no noise: its nominal Kalman loop is
    unstable with a WFS gain of 0.3 (``1 - 0.7 z^-2 H_K`` has a root outside); the robust
    design inflates the noise and is stable for every gain in [0.3, 1]."""
    m = lqg.ARNoiseModel((1.99, -0.9901), 1e-4, 1e-4)
    nominal = lqg.LQGDesign.from_model(m, 2)
    assert not lqg.loop_is_robust(nominal, 0.3)
    dz, factor = lqg.robust_design(m, 2, 0.3)
    assert factor > 1 and lqg.loop_is_robust(dz, 0.3)
