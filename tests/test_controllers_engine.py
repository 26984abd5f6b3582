"""The stage-2 controller choice in the physical loop (issue 22): "integrator" is today's
loop bit for bit, bad values are refused in one line, and no controller diverges on the
(reduced) default system."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from caosweep.config import ConfigError, ConfigWarning, SystemConfig, apply_overrides
from caosweep.control import make_controller
from caosweep.control.integrator import DelayedIntegrator
from caosweep.engine import stage as engine_stage
from caosweep.engine.loop import simulate


def test_integrator_is_the_delayed_integrator():
    cfg = SystemConfig()
    ctl = make_controller(cfg, 2, 7)
    assert type(ctl) is DelayedIntegrator
    assert (ctl.gain, ctl.delay_frames, ctl.n_modes) == (cfg.stage2.gain, 2, 7)


def test_integrator_choice_is_bit_for_bit_the_old_loop(small_cfg, cache_dir, monkeypatch):
    """The loop with the factory equals the loop with the old explicit
    ``DelayedIntegrator(n_modes, stage2.gain, stage2.delay_frames)``, to the last bit."""
    cfg = apply_overrides(small_cfg, {"run.duration_s": 0.03, "run.burn_in_s": 0.01,
                                      "star.mag_I": 8, "stage2.controller": "integrator"})
    a = simulate(cfg, cache_dir=cache_dir, keep_step_series=True)
    monkeypatch.setattr(engine_stage, "make_controller", lambda c, i, n: DelayedIntegrator(
        n, c.stage(i).gain, c.stage(i).delay_frames))
    b = simulate(cfg, cache_dir=cache_dir, keep_step_series=True)
    assert np.array_equal(a.wfe_step_series_nm, b.wfe_step_series_nm)
    assert np.array_equal(a.coronagraphic_psf, b.coronagraphic_psf)


@pytest.mark.parametrize("key,value,start", [
    ("stage2.controller", "hinf", "stage2.controller: must be one of integrator, "
                                  "integrator_notch, predictive, lqg, got 'hinf'"),
    ("stage2.lqg_ar_order", 3, "stage2.lqg_ar_order: must be <= 2"),
    ("stage1.controller", "predictive", "stage1.controller: must be one of integrator,"),
    ("stage2.notch_radius", 1.0, "stage2.notch_radius: must be < 1"),
])
def test_bad_controller_values_are_refused_in_one_line(key, value, start):
    with pytest.raises(ConfigError) as exc:
        apply_overrides(SystemConfig(), {key: value})
    assert str(exc.value).startswith(start) and "\n" not in str(exc.value)


def test_predictor_training_after_burn_in_warns_and_too_short_is_refused():
    with pytest.warns(ConfigWarning, match="predictor_train_s"):
        apply_overrides(SystemConfig(), {"stage2.controller": "predictive",
                                         "run.burn_in_s": 0.05})
    with pytest.raises(ConfigError, match="stage2.predictor_train_s: must hold more than"):
        apply_overrides(SystemConfig(), {"stage2.controller": "predictive",
                                         "stage2.predictor_train_s": 0.001})


@pytest.mark.parametrize("name", ["integrator", "integrator_notch", "predictive", "lqg"])
def test_no_controller_diverges_on_the_default_system(name, small_cfg, cache_dir):
    """Reduced default system (conftest.SMALL_SYSTEM, paper gains, I = 7.41, grey 80/20),
    0.15 s with the predictor frozen at 0.08 s: every controller runs to the end and
    corrects: stage-1 residual below a fifth of the turbulence, and the stage 2 does not
    diverge: CAO residual within 1.25x of stage 1's.  The 6x6 pyramid with 20 modes does not
    beat stage 1 on this reduced system: with the integrator, CAO / stage 1 = 0.96, 1.06,
    1.04 for seeds 1-3 on the band-limited, bilinear screens before issue 16 (so "CAO below
    stage 1" held for seed 1 only), 1.03, 1.12, 1.14 on the current point-sampled screens
    with cubic shifts (1.00, 1.10, 1.11 on band-limited screens with cubic shifts: mostly
    the interpolation's extra pixel-scale power; how it reaches the 6x6 pyramid, e.g. by
    aliasing, is a hypothesis)."""
    cfg = apply_overrides(small_cfg, {"run.duration_s": 0.15, "run.burn_in_s": 0.1,
                                      "stage2.controller": name})
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConfigWarning)
        r = simulate(cfg, cache_dir=cache_dir)
    assert r.status == "ok", r.message
    assert r.wfe_stage1_nm < 0.2 * r.wfe_turbulence_nm
    assert r.wfe_nm < 1.25 * r.wfe_stage1_nm


def test_sweep_axis_controller2_sets_stage2_controller_and_searches_with_the_base():
    from conftest import small_spec_text

    from caosweep.sweep.expand import grid_jobs, search2_jobs
    from caosweep.sweep.spec import SpecError, parse_spec_text
    text = small_spec_text(axes='mag = [7.0]\ngain2_factor = [1.0]\n'
                                'controller2 = ["integrator", "predictive"]')
    spec = parse_spec_text(text)
    assert spec.axes["controller2"] == ["integrator", "predictive"]
    jobs = grid_jobs(spec, {}, {(7.0, spec.base.atmosphere.r0_m, "grey", 0.8): 0.4})
    assert [j.config.stage2.controller for j in jobs] == ["integrator", "predictive"]
    assert [j.params["controller2"] for j in jobs] == ["integrator", "predictive"]
    assert len({j.key for j in jobs}) == 2
    assert {j.config.stage2.controller for j in search2_jobs(spec, 0, {})} == {"integrator"}
    with pytest.raises(SpecError, match=r"axes.controller2: must be a non-empty list of "
                                        r"distinct names among"):
        parse_spec_text(small_spec_text(axes='controller2 = ["hinf"]'))
