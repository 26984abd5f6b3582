"""Photometry: zero points from their formula, Pogson's law, the beam-splitting
geometry, the paper's photon counts (sanity check) and the ``photometry`` command."""

import json
import math

import numpy as np
import pytest
from conftest import run_cli

from caosweep.config import BANDS_M, SystemConfig, apply_overrides
from caosweep.optics.photometry import (
    F_LAMBDA_ZERO_W_M2_M,
    ZERO_POINT_PHOTONS_S_M2,
    photon_budget,
    photon_flux,
    photons_per_subap_frame,
    zero_point_photons,
)

H = 6.62607015e-34
C = 299792458.0


def cfg_with(**over):
    return apply_overrides(SystemConfig(), {k.replace("__", "."): v for k, v in over.items()})


# ---- zero points and the magnitude law ----------------------------------------------------

@pytest.mark.parametrize("band", ["I", "J"])
def test_zero_point_is_flambda_times_bandwidth_over_photon_energy(band):
    lam, dlam = BANDS_M[band]
    # Bessell et al. (1998) Table A2 in erg s^-1 cm^-2 A^-1, converted here independently.
    f_cgs = {"I": 112.6e-11, "J": 31.47e-11}[band]
    f_si = f_cgs * 1e-7 / 1e-4 / 1e-10          # W m^-2 m^-1
    assert F_LAMBDA_ZERO_W_M2_M[band] == pytest.approx(f_si, rel=1e-12)
    expected = f_si * dlam / (H * C / lam)
    assert ZERO_POINT_PHOTONS_S_M2[band] == pytest.approx(expected, rel=1e-12)
    # The formula is the integral of F_lambda lambda / (h c) over a flat top-hat band.
    wl = np.linspace(lam - dlam / 2, lam + dlam / 2, 20001)
    integral = np.trapezoid(f_si * wl / (H * C), wl)
    assert zero_point_photons(f_si, lam, dlam) == pytest.approx(integral, rel=1e-9)


@pytest.mark.parametrize("band,phi_lambda,lam_eff_m", [("I", 452.0, 0.798e-6),
                                                       ("J", 193.1, 1.22e-6)])
def test_zero_point_matches_bessell_photon_flux_density(band, phi_lambda, lam_eff_m):
    # Bessell et al. (1998) also tabulate the photon flux density Phi_lambda
    # [photons cm^-2 s^-1 A^-1] at their effective wavelength; times the paper's bandwidth
    # it must agree with our derivation to the lambda_c / lambda_eff ratio (~1 %).
    dlam_a = BANDS_M[band][1] * 1e10
    from_table = phi_lambda * 1e4 * dlam_a * (BANDS_M[band][0] / lam_eff_m)
    assert ZERO_POINT_PHOTONS_S_M2[band] == pytest.approx(from_table, rel=5e-3)


def test_magnitude_law_five_magnitudes_is_a_factor_100():
    for band in ("I", "J"):
        assert photon_flux(0.0, band) == ZERO_POINT_PHOTONS_S_M2[band]
        assert photon_flux(8.0, band) / photon_flux(3.0, band) == pytest.approx(0.01, rel=1e-12)
        assert photon_flux(1.0, band) / photon_flux(0.0, band) == pytest.approx(
            10 ** -0.4, rel=1e-12)


def test_bad_band_and_stage_raise():
    with pytest.raises(ValueError):
        photon_flux(3.0, "K")
    with pytest.raises(ValueError):
        photon_flux(float("nan"), "I")
    with pytest.raises(ValueError):
        photons_per_subap_frame(SystemConfig(), 3)


# ---- photons per subaperture per frame ---------------------------------------------------

def test_photons_per_subap_frame_formula_grey():
    c = cfg_with(star__mag_I=5.0, beam__split=0.65)
    d1 = 8.0 / 36
    expected = photon_flux(5.0, "I") * 0.65 * d1 ** 2 / 1000.0 * 0.2 * 0.5
    assert photons_per_subap_frame(c, 1) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("split", [0.2, 0.35, 0.5, 0.65, 0.8])
@pytest.mark.parametrize("over", [{}, {"stage2.rate_hz": 2000.0},
                                  {"stage2.n_subap": 12, "stage2.n_act": 13,
                                   "stage2.n_modes": 100}])
def test_grey_split_ratio(split, over):
    c = apply_overrides(SystemConfig(), {"beam.split": split, **over})
    d1 = c.telescope.diameter_m / c.stage1.n_subap
    d2 = c.telescope.diameter_m / c.stage2.n_subap
    expected = split / (1 - split) * (d1 ** 2 / c.stage1.rate_hz) / (d2 ** 2 / c.stage2.rate_hz)
    ratio = photons_per_subap_frame(c, 1) / photons_per_subap_frame(c, 2)
    assert ratio == pytest.approx(expected, rel=1e-12)


def test_default_geometry_makes_the_grey_ratio_the_split_ratio():
    # Paper, Sec. 3.1: stage 2 has 4x bigger subapertures but runs 4x faster.
    c = cfg_with(star__mag_I=3.0, beam__split=0.8)
    assert photons_per_subap_frame(c, 1) / photons_per_subap_frame(c, 2) == pytest.approx(4.0)


def test_dichroic_uses_J_with_the_colour_for_stage_1():
    c = cfg_with(star__mag_I=3.0, beam__mode="dichroic")
    d1, d2 = 8.0 / 36, 8.0 / 18
    s1 = photon_flux(3.0 - 2.06, "J") * d1 ** 2 / 1000.0 * 0.1
    s2 = photon_flux(3.0, "I") * d2 ** 2 / 4000.0 * 0.1
    assert photons_per_subap_frame(c, 1) == pytest.approx(s1, rel=1e-12)
    assert photons_per_subap_frame(c, 2) == pytest.approx(s2, rel=1e-12)
    # A redder star (larger I - J) is brighter in J: only stage 1 changes.
    red = cfg_with(star__mag_I=3.0, beam__mode="dichroic", star__color_I_minus_J=3.06)
    assert photons_per_subap_frame(red, 1) / photons_per_subap_frame(c, 1) == pytest.approx(
        10 ** 0.4, rel=1e-12)
    assert photons_per_subap_frame(red, 2) == photons_per_subap_frame(c, 2)
    # The split is ignored with a dichroic; stage 2 gets all the I light.
    grey = cfg_with(star__mag_I=3.0, beam__split=0.8)
    assert photons_per_subap_frame(c, 2) == pytest.approx(
        photons_per_subap_frame(grey, 2) / 0.2, rel=1e-12)


def test_linear_in_transmission_qe_and_frame_time():
    base = photons_per_subap_frame(SystemConfig(), 2)
    c = cfg_with(stage2__transmission=0.4, stage2__qe=0.25)
    assert photons_per_subap_frame(c, 2) == pytest.approx(base, rel=1e-12)
    c = cfg_with(stage2__qe=1.0, stage1__rate_hz=500.0)
    assert photons_per_subap_frame(c, 2) == pytest.approx(2 * base, rel=1e-12)
    c = cfg_with(stage2__rate_hz=2000.0)
    assert photons_per_subap_frame(c, 2) == pytest.approx(2 * base, rel=1e-12)


# Paper, Sec. 3.1.  Sanity check, not a fit: our zero points are Bessell et al. (1998)
# Vega fluxes, while the paper's OOMAO zero points and subaperture counting (photons per
# *valid* subaperture) differ by ~10 % and up to ~20 % respectively -> I band within 30 %.
# The paper derived the J flux of its red star from an M5 template spectrum, which adds a
# colour-dependent term: the J case is allowed 0.5 mag (factor 1.585).  The measured
# departures (ours lower by 19-24 % in I and 34 % in J) are discussed in
# docs/physics/photometry.md.
@pytest.mark.parametrize("mode,stage,paper,band", [
    ("grey", 1, 2199.0, "I"), ("grey", 2, 521.0, "I"),
    ("dichroic", 1, 15710.0, "J"), ("dichroic", 2, 2600.0, "I")])
def test_paper_photon_counts_within_stated_factor(mode, stage, paper, band):
    c = cfg_with(star__mag_I=3.0, beam__mode=mode, beam__split=0.8)
    assert c.beam.band(stage) == band
    ratio = photons_per_subap_frame(c, stage) / paper
    if band == "I":
        assert abs(ratio - 1) < 0.30
    else:
        assert abs(2.5 * math.log10(ratio)) < 0.5


def test_paper_internal_ratios_are_reproduced():
    # Ratios independent of the zero points: dichroic/grey stage 2 = 1/0.2 (paper 2600/521
    # = 4.99) and grey stage1/stage2 = 4 (paper 4.22, see the doc for the 5 %).
    g = photon_budget(cfg_with(star__mag_I=3.0, beam__split=0.8))
    d = photon_budget(cfg_with(star__mag_I=3.0, beam__mode="dichroic"))
    r = d["stage2_photons_per_subap_frame"] / g["stage2_photons_per_subap_frame"]
    assert r == pytest.approx(2600 / 521, rel=0.01)
    r = g["stage1_photons_per_subap_frame"] / g["stage2_photons_per_subap_frame"]
    assert r == pytest.approx(2199 / 521, rel=0.06)


def test_photon_budget_is_json_ready_and_consistent():
    c = cfg_with(star__mag_I=7.41)
    b = json.loads(json.dumps(photon_budget(c)))
    for key in ("stage1_photons_per_subap_frame", "stage2_photons_per_subap_frame",
                "beam_mode", "split", "mag_I", "mag_J", "zero_points_photons_s_m2",
                "bands_m", "stage1", "stage2"):
        assert key in b
    assert b["stage1"]["band"] == "I" and b["stage2"]["rate_hz"] == 4000.0
    assert b["stage1"]["subaperture_m"] == pytest.approx(8 / 36)
    assert b["stage1_photons_per_subap_frame"] == pytest.approx(photons_per_subap_frame(c, 1))
    assert b["mag_J"] == pytest.approx(7.41 - 2.06)
    # Whole-pupil count = per-subaperture count x annular area / d^2.
    area = math.pi / 4 * (8.0 ** 2 - 1.16 ** 2)
    assert b["stage2"]["photons_per_frame_pupil"] == pytest.approx(
        b["stage2_photons_per_subap_frame"] * area / (8 / 18) ** 2)


# ---- command line ----------------------------------------------------------------------

def photometry_cli(*args):
    return run_cli(["photometry", *args])


def test_cli_json_keys_and_values():
    p = photometry_cli("--mag", "3", "--split", "0.8", "--json")
    assert p.code == 0, p.err
    d = json.loads(p.out)
    assert d["beam_mode"] == "grey" and d["split"] == 0.8 and d["mag_I"] == 3.0
    c = cfg_with(star__mag_I=3.0, beam__split=0.8)
    assert d["stage1_photons_per_subap_frame"] == pytest.approx(photons_per_subap_frame(c, 1))
    assert d["stage2_photons_per_subap_frame"] == pytest.approx(photons_per_subap_frame(c, 2))
    p = photometry_cli("--mag", "3", "--dichroic", "--json", "--set", "star.color_I_minus_J=1.0")
    d = json.loads(p.out)
    assert d["beam_mode"] == "dichroic" and d["stage1"]["band"] == "J"
    assert d["mag_J"] == pytest.approx(2.0)


def test_cli_table():
    p = photometry_cli("--mag", "3")
    assert p.code == 0, p.err
    assert "photons/subap/frame" in p.out and "stage 2" in p.out


@pytest.mark.parametrize("args,msg", [
    (("--split", "0.5", "--dichroic"), "--split and --dichroic are exclusive"),
    (("--split", "1.5"), "beam.split: must be <= 1, got 1.5"),
    (("--mag", "40"), "star.mag_I: must be <= 25, got 40"),
    (("--set", "beam.nope=1"), "beam.nope: unknown key"),
])
def test_cli_bad_input_is_one_line_exit_2(args, msg):
    p = photometry_cli(*args)
    assert p.code == 2
    lines = p.err.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0]


# ---- zero-point scales and the paper's counts (issue 16) ---------------------------------

def test_zero_point_scale_multiplies_one_band_only():
    base = cfg_with(star__mag_I=4.0, beam__mode="dichroic")
    s = apply_overrides(base, {"photometry.zero_point_scale_I": 1.5})
    # stage 2 sees I, stage 1 sees J (dichroic)
    assert photons_per_subap_frame(s, 2) == pytest.approx(
        1.5 * photons_per_subap_frame(base, 2), rel=1e-12)
    assert photons_per_subap_frame(s, 1) == photons_per_subap_frame(base, 1)
    s = apply_overrides(base, {"photometry.zero_point_scale_J": 0.5})
    assert photons_per_subap_frame(s, 1) == pytest.approx(
        0.5 * photons_per_subap_frame(base, 1), rel=1e-12)
    b = photon_budget(s)
    assert b["zero_point_scales"] == {"I": 1.0, "J": 0.5}
    assert b["zero_points_photons_s_m2"]["J"] == pytest.approx(
        0.5 * ZERO_POINT_PHOTONS_S_M2["J"], rel=1e-12)
    # the default keeps the physical zero points
    assert SystemConfig().photometry.scale("I") == SystemConfig().photometry.scale("J") == 1.0
    with pytest.raises(ValueError, match="photometry.zero_point_scale_I"):
        apply_overrides(base, {"photometry.zero_point_scale_I": 0})


def test_paper_photometry_preset_reproduces_the_papers_counts():
    from pathlib import Path

    from caosweep.sweep.spec import parse_spec_text

    path = Path(__file__).parent.parent / "sweeps" / "presets" / "paper-photometry.toml"
    base = parse_spec_text(path.read_text(), str(path)).base
    grey = apply_overrides(base, {"star.mag_I": 3.0, "beam.split": 0.8})
    dich = apply_overrides(base, {"star.mag_I": 3.0, "beam.mode": "dichroic"})
    assert dich.star.mag_J == pytest.approx(0.94)
    # Sec. 3.1 of the paper: 2199 / 521 (grey 80/20), 15710 / 2600 (dichroic)
    for cfg, stage, paper in ((grey, 1, 2199), (grey, 2, 521), (dich, 1, 15710),
                              (dich, 2, 2600)):
        assert photons_per_subap_frame(cfg, stage) == pytest.approx(paper, rel=0.05)
