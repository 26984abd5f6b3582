import json

import pytest
from conftest import run_cli

from caosweep.config import ConfigError, SystemConfig, apply_overrides, config_from_dict, r0_at


def test_defaults_are_the_papers_table1():
    c = SystemConfig()
    assert c.atmosphere.L0_m == 25.0 and len(c.atmosphere.fractional_r0) == 9
    assert abs(sum(c.atmosphere.layer_weights) - 1) < 1e-12
    assert c.telescope.diameter_m == 8.0 and c.telescope.obstruction_m == 1.16
    assert (c.stage1.n_subap, c.stage1.n_act, c.stage1.n_modes) == (36, 37, 800)
    assert (c.stage2.n_subap, c.stage2.n_act, c.stage2.n_modes) == (18, 19, 200)
    assert c.stage2.wfs == "pyramid" and c.rate_ratio == 4
    assert c.stage1.ron_e == 0.5 and c.stage1.qe == 0.5 and c.stage1.transmission == 0.2


def test_r0_scales_as_lambda_6_5():
    assert r0_at(0.1, 550e-9) == pytest.approx(0.1)
    assert r0_at(0.1, 1100e-9) == pytest.approx(0.1 * 2 ** 1.2)


@pytest.mark.parametrize("key,value,msg", [
    ("stage2.ron_e", -1, "stage2.ron_e: must be >= 0, got -1"),
    ("atmosphere.r0_m", 0, "atmosphere.r0_m: must be > 0, got 0"),
    ("beam.split", 1.5, "beam.split: must be <= 1, got 1.5"),
    ("stage2.rate_hz", 1500, "stage2.rate_hz: must be an integer multiple"),
    ("beam.mode", "prism", "beam.mode: must be 'grey' or 'dichroic'"),
    ("run.stages", 3, "run.stages: must be <= 2, got 3"),
    ("stage1.n_subap", "many", "stage1.n_subap: must be an integer"),
    ("nope.x", 1, "nope.x: unknown key"),
    ("stage1.nope", 1, "stage1.nope: unknown key"),
])
def test_bad_values_give_one_line_messages(key, value, msg):
    with pytest.raises(ConfigError) as e:
        apply_overrides(SystemConfig(), {key: value})
    assert msg in str(e.value) and "\n" not in str(e.value)


def test_overrides_coerce_strings():
    c = apply_overrides(SystemConfig(), {"stage2.rate_hz": "1000", "run.noise": "false",
                                         "atmosphere.wind_scale": "1.5"})
    assert c.stage2.rate_hz == 1000.0 and c.run.noise is False and c.rate_ratio == 1
    assert c.atmosphere.wind_scale == 1.5


def test_cli_system_json():
    code, out, err = run_cli(["system", "--json"])
    assert code == 0, err
    d = json.loads(out)
    assert d["pupil_px"] == 216
    der = d["derived"]
    assert der["lambda_over_d_mas_science"] == pytest.approx(19.595, rel=1e-3)
    assert der["stage2"]["control_radius_lambda_d"] == 9
    assert der["r0_m"]["I"] > der["r0_m"]["550nm"]


def test_cli_bad_set_is_one_line_exit_2():
    code, _, err = run_cli(["system", "--set", "stage2.ron_e=-1"])
    assert code == 2
    assert err.strip() == "cao-sweep: error: stage2.ron_e: must be >= 0, got -1"


def test_pyramid_fft_grid_option():
    """stage2.pyramid.fft_px: 0 (continuous focal plane) by default, leaving the calibration
    key unchanged; otherwise an even FFT grid holding the four pupil images (>= 4 c)."""
    from caosweep.engine.calibration import _build_wfs, calibration_inputs, calibration_key
    from caosweep.optics.pupil import make_pupil

    base = SystemConfig()
    assert base.stage2.pyramid.fft_px == 0
    assert "fft_px" not in json.dumps(calibration_inputs(base))
    with pytest.raises(ConfigError, match="stage2.pyramid.fft_px.*>= 480"):
        apply_overrides(base, {"stage2.pyramid.fft_px": 478})
    small = apply_overrides(base, {"telescope.pupil_px": 72, "stage1.n_subap": 12,
                                   "stage1.detector_px": 72, "stage2.n_subap": 6,
                                   "stage2.pyramid.fft_px": 192})
    assert calibration_key(small) != calibration_key(
        apply_overrides(small, {"stage2.pyramid.fft_px": 0}))
    wfs, _ = _build_wfs(small, make_pupil(8.0, 1.16, 72), 2)
    assert wfs.fft_px == 192 and wfs.focal_samples_per_lambda_d == pytest.approx(192 / 72)


def test_each_sensor_type_has_its_own_section_with_the_papers_defaults():
    c = SystemConfig()
    assert c.stage1.wfs == "shack-hartmann" and c.stage1.pyramid is None
    assert (c.stage1.sh.nyquist, c.stage1.sh.threshold_e, c.stage1.sh.centroid,
            c.stage1.sh.spatial_filter_lambda_d) == (2.0, 0.0, "expected-flux", 0.0)
    assert c.stage2.wfs == "pyramid" and c.stage2.sh is None
    assert (c.stage2.pyramid.gap_px, c.stage2.pyramid.fft_px) == (24, 0)
    d = c.to_dict()
    assert "pyramid" not in d["stage1"] and "sh" not in d["stage2"]
    assert config_from_dict(json.loads(c.to_json())) == c
    # changing the sensor type starts from the new sensor's defaults
    p = apply_overrides(c, {"stage1.wfs": "pyramid", "stage1.pyramid.gap_px": 8})
    assert p.stage1.sh is None and p.stage1.pyramid.gap_px == 8
    assert apply_overrides(c, {"stage1.wfs": "pyramid"}).stage1.pyramid.gap_px == 24


@pytest.mark.parametrize("key,value,msg", [
    ("stage2.sh.nyquist", 3, "stage2.sh.nyquist: only for stage2.wfs = 'shack-hartmann', "
                             "got stage2.wfs = 'pyramid'"),
    ("stage1.pyramid.gap_px", 8, "stage1.pyramid.gap_px: only for stage1.wfs = 'pyramid', "
                                 "got stage1.wfs = 'shack-hartmann'"),
    ("stage1.sh.nyquist", 9, "stage1.sh.nyquist: must be <= 8, got 9"),
    ("stage1.sh.centroid", "mean", "stage1.sh.centroid: must be one of expected-flux, cog"),
    ("stage1.sh.x", 1, "stage1.sh.x: unknown key; stage1.sh has nyquist, threshold_e, "
                       "centroid, spatial_filter_lambda_d"),
    ("fast.search_duration_s", 1, "fast.search_duration_s: not a system setting any more; "
                                  "it is in the sweep spec: [sweep] search_duration_s"),
])
def test_sensor_section_errors_are_one_line(key, value, msg):
    with pytest.raises(ConfigError) as e:
        apply_overrides(SystemConfig(), {key: value})
    assert str(e.value) == msg or str(e.value).startswith(msg)


def test_old_flat_stage_keys_are_read_with_one_warning_line():
    """stage1.sh_nyquist ... (the layout before the sensor sections): --set reads them with a
    one-line warning; a results file's recorded configuration is read silently."""
    import warnings

    from caosweep.config import MOVED_STAGE_KEYS, ConfigWarning

    with pytest.warns(ConfigWarning, match=r"^stage1.sh_centroid: renamed stage1.sh.centroid "
                                           r"\(the old name is read for now\)$"):
        old = apply_overrides(SystemConfig(), {"stage1.sh_centroid": "cog"})
    assert old == apply_overrides(SystemConfig(), {"stage1.sh.centroid": "cog"})
    # the flat layout as recorded in earlier results files (both sensors' keys on a stage)
    flat = SystemConfig().to_dict()
    for i, (sensor, vals) in ((1, ("sh", {"sh_nyquist": 3.0, "sh_threshold_e": 0.0,
                                          "sh_centroid": "cog",
                                          "spatial_filter_lambda_d": 0.0,
                                          "pyramid_gap_px": 24, "pyramid_fft_px": 0})),
                              (2, ("pyramid", {"sh_nyquist": 2.0, "sh_threshold_e": 0.0,
                                               "sh_centroid": "expected-flux",
                                               "spatial_filter_lambda_d": 0.0,
                                               "pyramid_gap_px": 10, "pyramid_fft_px": 0}))):
        del flat[f"stage{i}"][sensor]
        flat[f"stage{i}"].update(vals)
    assert set(vals) == set(MOVED_STAGE_KEYS)
    flat["fast"]["search_duration_s"] = 2.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cfg = config_from_dict(flat)
    assert cfg == apply_overrides(SystemConfig(), {"stage1.sh.nyquist": 3.0,
                                                   "stage1.sh.centroid": "cog",
                                                   "stage2.pyramid.gap_px": 10})
    code, out, err = run_cli(["system", "--json", "--set", "stage2.pyramid_gap_px=10"])
    assert code == 0
    assert err.strip() == ("cao-sweep: warning: stage2.pyramid_gap_px: renamed "
                           "stage2.pyramid.gap_px (the old name is read for now)")
    assert json.loads(out)["config"]["stage2"]["pyramid"]["gap_px"] == 10


def test_integer_overrides_are_exact_for_64_bit_seeds():
    """A job's seed (sweep.expand.job_seed: up to 2^64) reaches the configuration exactly:
    it was once converted through a float, so the seed recorded in /jobs was not the one the
    job ran with."""
    seed = 2443396497392509717
    for value in (seed, str(seed)):
        assert apply_overrides(SystemConfig(), {"run.seed": value}).run.seed == seed
    assert apply_overrides(SystemConfig(), {"stage1.n_subap": 36.0}).stage1.n_subap == 36
    with pytest.raises(ConfigError, match="must be an integer"):
        apply_overrides(SystemConfig(), {"stage1.n_subap": 36.5})
