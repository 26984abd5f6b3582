"""The two-stage loop: null, timing (step response), divergence, determinism, caching,
and the physics the paper reports (slow tests at full size)."""


import numpy as np
import pytest

from caosweep.config import SystemConfig, apply_overrides
from caosweep.engine.calibration import calibrate
from caosweep.engine.loop import simulate


def test_no_turbulence_no_noise_gives_zero_residual(small_cfg, cache_dir):
    cfg = apply_overrides(small_cfg, {"run.noise": False, "run.stages": 2})
    r = simulate(cfg, cache_dir=cache_dir, turbulence=False)
    assert r.status == "ok"
    assert r.wfe_nm < 1e-6 and r.wfe_stage1_nm < 1e-6
    assert np.nanmax(r.contrast) < 1e-20


def _static_mode_disturbance(cal, stage, mode, amp_m):
    pupil = cal.pupil
    st = cal.stage(stage)
    shape = np.zeros(pupil.mask.shape)
    shape[pupil.mask] = amp_m * st.dm.surface_m(st.basis.commands[:, mode])
    shape[pupil.mask] -= shape[pupil.mask].mean()
    return lambda t: shape


def test_stage1_step_response_two_frame_delay(small_cfg, cache_dir):
    """A step in a stage-1 mode at t = 0: frames 0 and 1 see it whole; the first
    correction acts from frame 2 on: residual (1 - g), then (1 - 2g), ..."""
    g = 0.3
    cfg = apply_overrides(small_cfg, {"run.noise": False, "run.stages": 1, "stage1.gain": g,
                                      "run.burn_in_s": 0.0, "run.duration_s": 0.008})
    cal = calibrate(cfg, cache_dir=cache_dir)
    amp = 2e-9
    r = simulate(cfg, cal, disturbance=_static_mode_disturbance(cal, 1, 3, amp),
                 keep_step_series=True)
    n = cfg.rate_ratio
    per_frame = r.wfe_step_series_nm[::n, 1] / (amp * 1e9)    # stage-1 residual / step
    expected = [1, 1, 1 - g, 1 - 2 * g, 1 - g * (3 - g)]
    assert per_frame[:5] == pytest.approx(expected, abs=0.01)
    # the DM is held within a stage-1 frame: all n sub-steps of a frame are equal
    s = r.wfe_step_series_nm[:, 1].reshape(-1, n)
    assert np.allclose(s, s[:, :1], rtol=1e-9)


def test_stage2_step_response_sees_stage1_residual(small_cfg, cache_dir):
    """Stage 2 acts on the stage-1 residual at F2 with its own two-step delay."""
    g2 = 0.4
    cfg = apply_overrides(small_cfg, {"run.noise": False, "run.stages": 2, "stage1.gain": 0.0,
                                      "stage2.gain": g2, "run.burn_in_s": 0.0,
                                      "run.duration_s": 0.004})
    cal = calibrate(cfg, cache_dir=cache_dir)
    amp = 1e-9
    r = simulate(cfg, cal, disturbance=_static_mode_disturbance(cal, 2, 1, amp),
                 keep_step_series=True)
    res2 = r.wfe_step_series_nm[:6, 2] / (amp * 1e9)
    # residual u_k = 1 + c_{k-2}, c_k = c_{k-1} - g2 u_k; the WFE is its absolute value
    expected = np.abs([1, 1, 1 - g2, 1 - 2 * g2, 1 - g2 * (3 - g2), 1 - g2 * (4 - 3 * g2)])
    assert res2 == pytest.approx(expected, abs=0.02)
    # stage 1 (gain 0) never sees DM2
    assert np.allclose(r.wfe_step_series_nm[:, 1], amp * 1e9, rtol=1e-6)


def test_gain_above_stability_limit_is_reported_diverged(small_cfg, cache_dir):
    # the CoG: the expected-flux centroid's response saturates once the spot leaves its
    # window, and at gain 1.6 this loop then settles in a limit cycle (543 nm RMS) below
    # the turbulence (1091 nm), which the divergence criterion does not flag
    cfg = apply_overrides(small_cfg, {"run.stages": 1, "stage1.gain": 1.6,
                                      "stage1.sh.centroid": "cog", "run.duration_s": 0.2})
    r = simulate(cfg, cache_dir=cache_dir)
    assert r.status == "diverged"
    assert 0 < r.diverged_at_s < 0.2
    assert "no correction" in r.message or "exceeded" in r.message
    assert np.isnan(r.contrast_40mas)


def test_same_seed_same_numbers_other_seed_other_numbers(small_cfg, cache_dir):
    cfg = apply_overrides(small_cfg, {"run.duration_s": 0.03, "run.burn_in_s": 0.01,
                                      "star.mag_I": 8})
    a = simulate(cfg, cache_dir=cache_dir)
    b = simulate(cfg, cache_dir=cache_dir)
    c = simulate(apply_overrides(cfg, {"run.seed": 2}), cache_dir=cache_dir)
    assert a.wfe_nm == b.wfe_nm and np.array_equal(a.contrast, b.contrast)
    assert a.wfe_nm != c.wfe_nm


def test_calibration_cache_reload_is_identical(small_cfg, tmp_path):
    # the reload's speed is measured, not asserted: benchmarks/run.py ("calibration: cold
    # .. s, cached .. s")
    cold = calibrate(small_cfg, cache_dir=tmp_path)
    warm = calibrate(small_cfg, cache_dir=tmp_path)
    assert warm.loaded_from_cache and not cold.loaded_from_cache
    assert np.array_equal(cold.stage1.reconstructor, warm.stage1.reconstructor)
    # a corrupted cache file is rebuilt, not fatal
    (next(tmp_path.glob("calib-*.npz"))).write_bytes(b"garbage")
    again = calibrate(small_cfg, cache_dir=tmp_path)
    assert not again.loaded_from_cache
    assert np.allclose(again.stage1.reconstructor, cold.stage1.reconstructor)


def test_modal_basis_reconstructs_controlled_modes(small_cfg, cache_dir):
    cal = calibrate(small_cfg, cache_dir=cache_dir)
    for st in (cal.stage1, cal.stage2):
        rd = st.reconstructor @ st.interaction
        assert np.allclose(rd, np.eye(rd.shape[0]), atol=1e-6)


def test_faint_is_worse_and_stage1_never_sees_dm2(small_cfg, cache_dir):
    base = apply_overrides(small_cfg, {"run.duration_s": 0.15, "run.burn_in_s": 0.05,
                                       "stage1.gain": 0.4, "stage2.gain": 0.4})
    s1 = simulate(apply_overrides(base, {"run.stages": 1, "star.mag_I": 5}),
                  cache_dir=cache_dir)
    cao = simulate(apply_overrides(base, {"run.stages": 2, "star.mag_I": 5}),
                   cache_dir=cache_dir)
    faint = simulate(apply_overrides(base, {"run.stages": 1, "star.mag_I": 12}),
                     cache_dir=cache_dir)
    assert faint.wfe_nm > s1.wfe_nm
    assert cao.stage2_photons_per_subap_frame > 0
    assert cao.wfe_stage1_nm == pytest.approx(s1.wfe_stage1_nm)   # stage 1 never sees DM2


# ---- full-size physics (slow) --------------------------------------------------------

@pytest.fixture(scope="module")
def full_runs(tmp_path_factory):
    cache = tmp_path_factory.mktemp("full-cache")
    base = apply_overrides(SystemConfig(), {"run.duration_s": 0.3, "run.burn_in_s": 0.1,
                                            "stage1.gain": 0.5, "stage2.gain": 0.5})
    out = {}
    for name, o in {"s1_bright": {"run.stages": 1, "star.mag_I": 3},
                    "cao_bright": {"run.stages": 2, "star.mag_I": 3},
                    "cao_medium": {"run.stages": 2, "star.mag_I": 7},
                    "s1_medium": {"run.stages": 1, "star.mag_I": 7},
                    "cao_dichroic": {"run.stages": 2, "star.mag_I": 7, "beam.mode": "dichroic"},
                    }.items():
        out[name] = simulate(apply_overrides(base, o), cache_dir=cache)
    return out


@pytest.mark.slow
def test_full_size_cao_beats_stage1_and_contrast_inside_control_radius(full_runs):
    r = full_runs
    for mag in ("bright", "medium"):
        assert r[f"cao_{mag}"].wfe_nm < r[f"s1_{mag}"].wfe_nm
    sep = r["cao_bright"].separation_lambda_d
    inside = (sep > 2) & (sep < 8)
    outside = (sep > 11) & (sep < 16)
    gain_in = np.median(r["s1_bright"].contrast[inside] / r["cao_bright"].contrast[inside])
    gain_out = np.median(r["s1_bright"].contrast[outside] / r["cao_bright"].contrast[outside])
    assert gain_in > 3 * gain_out and gain_in > 3


@pytest.mark.slow
def test_full_size_dichroic_beats_grey(full_runs):
    assert full_runs["cao_dichroic"].wfe_nm < full_runs["cao_medium"].wfe_nm


@pytest.mark.slow
def test_full_size_bright_stage1_budget():
    """Noise-free, bright star, stage 1 alone: the residual is the fitting + temporal +
    aliasing budget; Sec. 3.2 of the paper quotes aliasing ~30 nm and temporal ~50 nm for
    r0 = 0.157 m (about 100 nm in quadrature with ~60 nm of fitting)."""
    cfg = apply_overrides(SystemConfig(), {"run.duration_s": 0.3, "run.burn_in_s": 0.1,
                                           "run.stages": 1, "run.noise": False,
                                           "stage1.gain": 0.5})
    r = simulate(cfg)
    assert 60 < r.wfe_stage1_nm < 160


def test_cached_screens_give_identical_results(small_cfg, tmp_path, monkeypatch):
    cfg = apply_overrides(small_cfg, {"run.duration_s": 0.02, "run.burn_in_s": 0.005})
    first = simulate(cfg, cache_dir=tmp_path)                   # draws and caches screens
    assert list((tmp_path / "screens").glob("screens-*.npy"))
    second = simulate(cfg, cache_dir=tmp_path)                  # loads them
    monkeypatch.setenv("CAOSWEEP_SCREEN_CACHE", "0")
    fresh = simulate(cfg, cache_dir=tmp_path)
    assert first.wfe_nm == second.wfe_nm == fresh.wfe_nm
    assert np.array_equal(first.contrast, second.contrast)
