"""Modal optical gains of the stage-2 pyramid (caosweep/engine/optical_gains.py) against
theory: 1 without residual, the Strehl law for an uncorrelated Gaussian phase, monotonic in
the residual and in the seeing; the optional compensation of the stage-2 reconstructor."""

import json
import math

import numpy as np
import pytest
from conftest import SMALL_SYSTEM, run_cli

from caosweep.config import SystemConfig, apply_overrides
from caosweep.engine.calibration import calibrate
from caosweep.engine.loop import simulate
from caosweep.engine.optical_gains import (
    COMPENSATION_FLOOR,
    OpticalGains,
    ResidualScreenCollector,
    collect_residuals,
    collect_stage1_residuals,
    compensated_reconstructor,
    estimate_optical_gains,
    optical_gain_arrays,
    optical_gains_for_screens,
)
from caosweep.optics.pyramid import slopes_numpy


@pytest.fixture(scope="module")
def cfg():
    return apply_overrides(SystemConfig(), dict(SMALL_SYSTEM, **{"run.burn_in_s": 0.05}))


@pytest.fixture(scope="module")
def cal(cfg, cache_dir):
    return calibrate(cfg, cache_dir=cache_dir)


@pytest.fixture(scope="module")
def stage1_screens(cfg, cal):
    """Stage-1 residual screens of the reduced system at r0 = 0.157 m."""
    return collect_stage1_residuals(cfg, n_screens=4, spacing_s=0.005, calibration=cal)


def test_flat_wavefront_and_piston_give_unit_gains(cal):
    n = cal.pupil.n_valid
    screens = np.vstack([np.zeros(n), np.full(n, 3e-7)])      # flat, and a pure piston
    og = optical_gains_for_screens(cal, screens)
    np.testing.assert_allclose(og.per_screen, 1.0, atol=1e-5)
    assert og.n_modes == cal.stage2.basis.n_modes and og.n_screens == 2


@pytest.mark.parametrize("sigma_rad", [0.3, 0.6, 1.0])
def test_uncorrelated_gaussian_phase_follows_the_strehl_law(cal, sigma_rad):
    """<E*(x) E(x')> = exp(-sigma^2) for x != x', so the linear response of every mode is
    scaled by the Strehl ratio exp(-sigma^2); the global flux normalisation divides by
    the flux ratio F_phi / F_flat (docs/physics/optical_gains.md)."""
    wfs, pupil = cal.stage2.wfs, cal.pupil
    lam = wfs.wavelength_m
    rng = np.random.default_rng(7)
    screens = rng.normal(0.0, sigma_rad, (12, pupil.n_valid)) * lam / (2 * np.pi)
    og = optical_gains_for_screens(cal, screens)
    opd = np.zeros(pupil.mask.shape)
    flat_flux = slopes_numpy(wfs.images(opd), wfs.valid)[1]
    fluxes = []
    for s in screens:
        opd[pupil.mask] = s
        fluxes.append(slopes_numpy(wfs.images(opd), wfs.valid)[1])
    theory = math.exp(-sigma_rad ** 2) * flat_flux / np.mean(fluxes)
    assert og.mean == pytest.approx(theory, rel=0.02)
    # every mode, not only the mean (a white phase has no preferred scale)
    np.testing.assert_allclose(og.gains, theory, rtol=0.05)


def test_gains_decrease_as_the_residual_grows(cal, stage1_screens):
    means = [optical_gains_for_screens(cal, s * stage1_screens).mean
             for s in (0.0, 0.1, 0.25, 0.5, 1.0)]
    assert means[0] == pytest.approx(1.0, abs=1e-5)
    assert all(a > b for a, b in zip(means, means[1:])), means
    assert means[-1] < 0.5                          # 1.8 rad RMS at 790 nm: strongly reduced


def test_better_seeing_gives_larger_gains(cfg, cal):
    good = estimate_optical_gains(apply_overrides(cfg, {"atmosphere.r0_m": 0.157}),
                                  n_screens=4, spacing_s=0.005, calibration=cal,
                                  operating_point="stage1")
    bad = estimate_optical_gains(apply_overrides(cfg, {"atmosphere.r0_m": 0.10}),
                                 n_screens=4, spacing_s=0.005, calibration=cal,
                                 operating_point="stage1")
    assert good.summary()["residual_rms_nm"] < bad.summary()["residual_rms_nm"]
    assert good.mean > bad.mean
    assert np.mean(good.gains > bad.gains) > 0.9
    assert np.all((good.gains > 0) & (good.gains < 1)) and np.all(bad.gains < 1)


def test_collector_spacing_and_count():
    c = ResidualScreenCollector(every_steps=3, max_screens=2)
    for k in range(10, 20):
        c.stage1_residual(k, np.full(4, float(k)))
    np.testing.assert_array_equal(c.array()[:, 0], [10.0, 13.0])


def test_collector_answers_one_hook_only():
    """The loop calls a hook if the observer has it: a stage-2 collector must not also
    collect the stage-1 residual."""
    c2 = ResidualScreenCollector(every_steps=1, max_screens=3, stage=2)
    assert hasattr(c2, "stage2_residual") and not hasattr(c2, "stage1_residual")
    c1 = ResidualScreenCollector(every_steps=1, max_screens=3)
    assert hasattr(c1, "stage1_residual") and not hasattr(c1, "stage2_residual")
    with pytest.raises(ValueError):
        ResidualScreenCollector(1, 1, stage=3)


@pytest.fixture(scope="module")
def good_seeing(cfg):
    """r0 = 0.3 m, no noise: the reduced stage 2 then clearly lowers the residual."""
    return apply_overrides(cfg, {"atmosphere.r0_m": 0.3, "run.noise": False})


def test_cao_screens_are_the_cao_residual(good_seeing, cal):
    """CAO screens have the RMS of the CAO residual of a run of the same configuration
    (same seed), below the stage-1 residual the pyramid would see without DM2."""
    screens = collect_residuals(good_seeing, n_screens=4, spacing_s=0.005, calibration=cal)
    res = simulate(apply_overrides(good_seeing, {"run.stages": 2, "run.duration_s": 0.08,
                                                 "science.psf_every_steps": 100000}),
                   calibration=cal)
    rms = screens.std(axis=1) * 1e9
    assert screens.shape == (4, cal.pupil.n_valid)
    assert rms.mean() == pytest.approx(res.wfe_stage2_nm, rel=0.3)
    s1 = collect_stage1_residuals(good_seeing, n_screens=4, spacing_s=0.005,
                                  calibration=cal)
    assert rms.mean() < 0.97 * (s1.std(axis=1) * 1e9).mean()


def test_cao_operating_point_iterates_with_compensation(good_seeing, cal):
    """Default operating point: CAO residual, iterated until the mean changes by < 2 %;
    a smaller residual than stage 1's gives larger gains (Strehl law)."""
    cao = estimate_optical_gains(good_seeing, n_screens=4, spacing_s=0.005,
                                 calibration=cal)
    s1 = estimate_optical_gains(good_seeing, n_screens=4, spacing_s=0.005,
                                calibration=cal, operating_point="stage1")
    assert cao.operating_point == "cao" and s1.operating_point == "stage1"
    assert s1.iterations == 1 and 2 <= cao.iterations < 6
    m = cao.iteration_means
    assert abs(m[-1] - m[-2]) < 0.02 * m[-2] and cao.mean == m[-1]
    assert cao.mean > s1.mean
    assert cao.summary()["residual_rms_nm"] < s1.summary()["residual_rms_nm"]
    # one run only when asked: the first, uncompensated one
    one = estimate_optical_gains(good_seeing, n_screens=4, spacing_s=0.005,
                                 calibration=cal, max_iterations=1)
    assert one.iterations == 1 and one.mean == pytest.approx(m[0], rel=1e-12)
    with pytest.raises(ValueError):
        estimate_optical_gains(good_seeing, calibration=cal, operating_point="nowhere")
    assert cao.converged and one.converged and cao.summary()["converged"] is True


def test_unconverged_iteration_falls_back_to_the_uncompensated_cao_gains(good_seeing, cal):
    """An iteration that does not meet its tolerance (here an impossible one) is reported
    (converged False, one ConfigWarning) and gives the first, uncompensated run's gains
    instead of the last compensated ones (which run away when noise dominates)."""
    from caosweep.config import ConfigWarning

    with pytest.warns(ConfigWarning, match="did not converge"):
        og = estimate_optical_gains(good_seeing, n_screens=4, spacing_s=0.005,
                                    calibration=cal, tolerance=1e-15, max_iterations=2)
    one = estimate_optical_gains(good_seeing, n_screens=4, spacing_s=0.005,
                                 calibration=cal, max_iterations=1)
    assert not og.converged and og.summary()["converged"] is False
    assert og.iterations == 2 and og.mean == pytest.approx(one.mean, rel=1e-12)
    np.testing.assert_array_equal(og.gains, one.gains)


def test_stage1_screens_are_the_stage1_residual(cfg, cal, stage1_screens):
    """Screens come from the configured operating point: piston-removed RMS equals the
    stage-1 WFE of a run of the same configuration (same seed) within its time scatter."""
    res = simulate(apply_overrides(cfg, {"run.stages": 1, "run.duration_s": 0.08,
                                         "science.psf_every_steps": 100000}),
                   calibration=cal)
    rms = stage1_screens.std(axis=1) * 1e9
    assert rms.mean() == pytest.approx(res.wfe_stage1_nm, rel=0.3)
    assert stage1_screens.shape == (4, cal.pupil.n_valid)


def test_compensated_reconstructor_restores_the_mode_amplitude(cal):
    D, R = cal.stage2.interaction, cal.stage2.reconstructor
    og = np.linspace(0.3, 0.9, D.shape[1])
    # a pyramid seeing each mode with optical gain og_i gives og_i D[:, i]
    seen = D * og[None, :]
    np.testing.assert_allclose(compensated_reconstructor(R, og) @ seen, np.eye(D.shape[1]),
                               atol=1e-6)
    tiny = og.copy()
    tiny[0] = 1e-9
    assert np.allclose(compensated_reconstructor(R, tiny)[0], R[0] / COMPENSATION_FLOOR)
    with pytest.raises(ValueError):
        compensated_reconstructor(R, og[:-1])


def test_loop_records_whether_compensation_was_used(cfg, cal):
    base = apply_overrides(cfg, {"run.stages": 2, "run.duration_s": 0.04,
                                 "run.burn_in_s": 0.01})
    off = simulate(base, calibration=cal)
    assert off.optical_gain_compensation is False and off.stage2_optical_gains is None
    assert off.summary()["optical_gain_compensation"] is False
    og = np.full(cfg.stage2.n_modes, 0.5)
    on_cfg = apply_overrides(base, {"stage2.optical_gain_compensation": True})
    on = simulate(on_cfg, calibration=cal, optical_gains=og)
    assert on.optical_gain_compensation is True
    np.testing.assert_array_equal(on.stage2_optical_gains, og)
    assert on.summary()["stage2_optical_gain_mean"] == pytest.approx(0.5)
    # dividing by OG = 0.5 doubles the stage-2 loop gain: a different stage-2 residual,
    # the same stage-1 residual (stage 1 never sees DM2)
    assert on.wfe_stage1_nm == pytest.approx(off.wfe_stage1_nm, rel=1e-12)
    assert on.wfe_stage2_nm != pytest.approx(off.wfe_stage2_nm, rel=1e-6)
    # stage 1 alone never compensates
    solo = simulate(apply_overrides(on_cfg, {"run.stages": 1}), calibration=cal)
    assert solo.optical_gain_compensation is False


def test_loop_estimates_gains_when_not_given(cfg, cal):
    on_cfg = apply_overrides(cfg, {"run.stages": 2, "run.duration_s": 0.03,
                                   "run.burn_in_s": 0.01,
                                   "stage2.optical_gain_compensation": True})
    res = simulate(on_cfg, calibration=cal)
    assert res.optical_gain_compensation is True
    g = res.stage2_optical_gains
    assert g.shape == (cfg.stage2.n_modes,) and np.all((g > 0) & (g < 1))


def test_summary_and_arrays():
    per = np.array([[0.8, 0.6], [0.6, 0.4]])
    og = OpticalGains(gains=per.mean(axis=0), per_screen=per,
                      residual_rms_nm=np.array([30.0, 40.0]), wavelength_m=790e-9)
    s = og.summary()
    assert s["optical_gains"] == pytest.approx([0.7, 0.5]) and s["mean"] == pytest.approx(0.6)
    assert s["residual_rms_nm"] == pytest.approx(math.sqrt((900 + 1600) / 2))
    assert s["r0_m"] is None
    json.dumps(s)
    a = optical_gain_arrays(og)
    assert a["optical_gains"].shape == (2,) and float(a["optical_gain_mean"]) == 0.6
    np.testing.assert_allclose(a["optical_gains_standard_error"],
                               per.std(axis=0, ddof=1) / math.sqrt(2))


def test_cli_json_and_plot(tmp_path, cache_dir):
    env = {"CAOSWEEP_CACHE": cache_dir}
    sets = [a for k, v in SMALL_SYSTEM.items() for a in ("--set", f"{k}={v}")]
    png = tmp_path / "og.png"
    res = run_cli(["optical-gains", "--r0", "0.157", "--screens", "2", "--spacing", "0.005",
                   "--burn-in", "0.05", "--json", "--plot", str(png), *sets], env=env)
    assert res.code == 0, res.err
    doc = json.loads(res.out)
    assert len(doc["optical_gains"]) == SMALL_SYSTEM["stage2.n_modes"]
    assert doc["mean"] == pytest.approx(np.mean(doc["optical_gains"]))
    assert doc["r0_m"] == 0.157 and doc["n_screens"] == 2
    assert doc["operating_point"] == "cao" and doc["iterations"] >= 1
    assert len(doc["iteration_means"]) == doc["iterations"]
    assert 0 < doc["stage1_mean"] < 1 and doc["stage1_residual_rms_nm"] > 0
    assert png.stat().st_size > 0
    res = run_cli(["optical-gains", "--r0", "0.157", "--screens", "1", "--burn-in", "0.05",
                   "--operating-point", "stage1", "--json", *sets], env=env)
    assert res.code == 0, res.err
    doc1 = json.loads(res.out)
    assert doc1["operating_point"] == "stage1" and doc1["iterations"] == 1
    assert doc1["stage1_mean"] == doc1["mean"]
    res = run_cli(["optical-gains", "--r0", "0.157", "--screens", "1", "--burn-in", "0.05",
                   *sets], env=env)
    assert res.code == 0 and "mean optical gain over 20 modes" in res.out
    assert "around the stage-1 residual instead" in res.out


def test_cli_rejects_an_unknown_operating_point():
    code, out, err = run_cli(["optical-gains", "--operating-point", "dm2"])
    assert code == 2 and "--operating-point" in err and "Traceback" not in err


@pytest.mark.slow
def test_full_size_gains_between_zero_and_one_and_ordered_by_seeing():
    """Full system (200 modes, 216 px): about 20 s per r0 (calibration from the default
    cache, $CAOSWEEP_CACHE)."""
    cfg = SystemConfig()
    cal = calibrate(cfg)
    g = {r0: estimate_optical_gains(apply_overrides(cfg, {"atmosphere.r0_m": r0}),
                                    calibration=cal, operating_point="stage1")
         for r0 in (0.10, 0.157)}
    assert 0 < g[0.10].mean < g[0.157].mean < 1
    assert g[0.157].gains.shape == (200,)
