"""The objects of one job (engine.stage, engine.divergence, engine.job, control's factory)
and the import order of the engine (no cycle between the loop and the optical gains)."""

import subprocess
import sys

import numpy as np
import pytest

from caosweep.config import apply_overrides
from caosweep.control import make_controller
from caosweep.control.base import Controller
from caosweep.engine.divergence import DIVERGENCE_MIN_FRAMES, DivergenceMonitor


def test_make_controller_is_the_configured_delayed_integrator(small_cfg):
    cfg = apply_overrides(small_cfg, {"stage2.gain": 0.37, "stage2.delay_frames": 3})
    c = make_controller(cfg, 2, 20)
    assert isinstance(c, Controller)
    assert (c.n_modes, c.delay_frames, c.gain) == (20, 3, 0.37)
    m = np.ones(20)
    outs = [c.step(m).copy() for _ in range(4)]       # c_k = -g k m, applied d frames late
    np.testing.assert_allclose([o[0] for o in outs], [0, 0, -0.37, -0.74])


def test_divergence_monitor_finite_blowup_and_window():
    n = 4
    mon = DivergenceMonitor(n, 2.5e-4, 1.0, turbulence=True)
    turb = np.full(400, 100e-9)
    good = np.full(400, 30e-9)
    for j in range(DIVERGENCE_MIN_FRAMES + 5):          # corrected: never stops
        assert mon.check(n * j + n - 1, turb, good, good)
    assert mon.status == "ok"
    bad = good.copy()
    k = n * 30 + n - 1
    bad[k] = 400e-9                                       # > 3 x the turbulence
    assert not mon.check(k, turb, good, bad)
    assert mon.status == "diverged" and "exceeded 3 x" in mon.message
    assert mon.steps_done == k + 1 and mon.diverged_at_s == pytest.approx((k + 1) * 2.5e-4)
    nan = DivergenceMonitor(n, 2.5e-4, 1.0, turbulence=False)
    s1 = good.copy()
    s1[3] = np.nan
    assert not nan.check(3, turb, s1, None) and "not finite" in nan.message
    flat = DivergenceMonitor(n, 2.5e-4, 1.0, turbulence=True)
    same = 1.01 * turb                                    # no correction at all
    results = [flat.check(n * j + n - 1, turb, same, None) for j in range(25)]
    assert results.index(False) == DIVERGENCE_MIN_FRAMES and "no correction" in flat.message


def test_optical_gains_and_the_lockstep_loop_do_not_import_the_public_loop():
    code = ("import sys, caosweep.engine.optical_gains, caosweep.engine.lockstep; "
            "print('caosweep.engine.loop' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_run_job_is_simulate_with_its_outputs(small_cfg, cache_dir):
    from caosweep.engine.job import run_job, run_jobs
    from caosweep.engine.loop import simulate

    cfg = apply_overrides(small_cfg, {"run.stages": 2, "run.duration_s": 0.04,
                                      "run.burn_in_s": 0.01})
    ref = simulate(cfg, cache_dir=cache_dir)
    out = run_job(cfg, ("speckle",), cache_dir)
    assert out.result.wfe_nm == ref.wfe_nm and out.result.contrast_40mas == ref.contrast_40mas
    np.testing.assert_array_equal(out.result.coronagraphic_psf, ref.coronagraphic_psf)
    assert out.speckle["speckle_corr"].shape[0] == 3 and out.optical_gains is None
    one = apply_overrides(cfg, {"run.stages": 1})
    both = run_jobs([one, cfg], (), cache_dir)         # a batch: the same numbers
    assert both[1].result.wfe_nm == ref.wfe_nm and both[1].speckle is None
    assert both[0].result.wfe_nm == simulate(one, cache_dir=cache_dir).wfe_nm
