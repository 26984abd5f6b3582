"""Photometry: photons per wavefront-sensor subaperture and frame for a guide star.

The photometric system is the paper's (Table 1: I = 790 nm / 150 nm, J = 1215 nm /
260 nm, ``caosweep.config.BANDS_M``).  The zero points are *photon* fluxes of a
magnitude-0 (Vega-system) star integrated over each band, derived from the absolute
flux densities of Bessell, Castelli & Plez (1998, A&A 333, 231, Table A2):

    N0 = F_lambda,0 * Delta_lambda / (h c / lambda_c)          [photons / s / m^2]

which is exact for a spectrum flat in F_lambda across a top-hat band (the mean of
``lambda / (h c)`` over a band symmetric about ``lambda_c`` is ``lambda_c / (h c)``).
See ``docs/physics/photometry.md`` for the derivation, the comparison with the numbers
the paper quotes and why they differ.
"""

from __future__ import annotations

import math
from typing import Any

from caosweep.config import BANDS_M, SystemConfig

#: Planck constant [J s] (exact, SI 2019).
PLANCK_J_S = 6.62607015e-34
#: Speed of light [m / s] (exact).
SPEED_OF_LIGHT_M_S = 299792458.0

#: 1 erg / (s cm^2 Angstrom) expressed in W / (m^2 m): 1e-7 J * 1e4 cm^2/m^2 * 1e10 A/m.
_ERG_S_CM2_A_TO_W_M2_M = 1e7

#: Flux density of a magnitude-0 star [W m^-2 m^-1]: Bessell, Castelli & Plez (1998),
#: Table A2, f_lambda = 112.6e-11 (Cousins I) and 31.47e-11 (Bessell & Brett J)
#: erg s^-1 cm^-2 A^-1 (Vega system, effective wavelengths 0.798 and 1.22 um).
F_LAMBDA_ZERO_W_M2_M: dict[str, float] = {
    "I": 112.6e-11 * _ERG_S_CM2_A_TO_W_M2_M,
    "J": 31.47e-11 * _ERG_S_CM2_A_TO_W_M2_M,
}


def zero_point_photons(f_lambda_w_m2_m: float, wavelength_m: float,
                       bandwidth_m: float) -> float:
    """Photon flux of a magnitude-0 star in a top-hat band [photons s^-1 m^-2].

    Implements ``N0 = F_lambda,0 * Delta_lambda * lambda_c / (h c)``: the energy flux in
    the band, ``F_lambda,0 * Delta_lambda`` [W m^-2], divided by the energy of one photon
    at the band centre, ``h c / lambda_c`` [J].  For ``F_lambda`` constant over
    ``[lambda_c - Delta_lambda/2, lambda_c + Delta_lambda/2]`` this equals the exact
    integral ``int F_lambda lambda / (h c) d lambda``.

    Parameters
    ----------
    f_lambda_w_m2_m : zero-magnitude flux density [W m^-2 m^-1].
    wavelength_m, bandwidth_m : band centre and full width [m].
    """
    if f_lambda_w_m2_m <= 0 or wavelength_m <= 0 or bandwidth_m <= 0:
        raise ValueError("zero_point_photons: all arguments must be > 0")
    photon_energy_j = PLANCK_J_S * SPEED_OF_LIGHT_M_S / wavelength_m
    return f_lambda_w_m2_m * bandwidth_m / photon_energy_j


#: Zero points [photons s^-1 m^-2 for magnitude 0 in the band], derived above from
#: Bessell et al. (1998) and the paper's band centres and widths (config.BANDS_M):
#: I ~ 6.72e9, J ~ 5.00e9.
ZERO_POINT_PHOTONS_S_M2: dict[str, float] = {
    band: zero_point_photons(F_LAMBDA_ZERO_W_M2_M[band], *BANDS_M[band])
    for band in ("I", "J")
}


def _check_band(band: str) -> None:
    if band not in ZERO_POINT_PHOTONS_S_M2:
        raise ValueError(f"unknown band {band!r}; bands are "
                         f"{', '.join(sorted(ZERO_POINT_PHOTONS_S_M2))}")


def photon_flux(mag: float, band: str) -> float:
    """Photon flux of a star of magnitude ``mag`` in ``band`` [photons s^-1 m^-2].

    Pogson's law: ``N = N0(band) * 10^(-0.4 mag)`` (5 magnitudes = a factor 100), with
    ``N0 = ZERO_POINT_PHOTONS_S_M2[band]`` (Bessell et al. 1998 zero points).
    """
    _check_band(band)
    if not math.isfinite(mag):
        raise ValueError(f"photon_flux: magnitude must be finite, got {mag!r}")
    return ZERO_POINT_PHOTONS_S_M2[band] * 10.0 ** (-0.4 * mag)


def star_magnitude(cfg: SystemConfig, band: str) -> float:
    """Guide-star magnitude in ``band``: ``mag_I``, or ``mag_J = mag_I - (I - J)``."""
    _check_band(band)
    return cfg.star.mag_I if band == "I" else cfg.star.mag_J


def photons_per_subap_frame(cfg: SystemConfig, stage: int) -> float:
    """Detected photo-electrons per full subaperture per frame on the WFS of ``stage``.

    ``N = photon_flux(m_band, band) * f_beam * d^2 * (1 / F) * T * QE`` with
    ``band = cfg.beam.band(stage)`` (J for stage 1 with a dichroic, I otherwise),
    ``m_band`` the star's magnitude in that band (``mag_J = mag_I - colour``), the photon
    flux times ``cfg.photometry.scale(band)`` (1 by default: the physical zero points),
    ``f_beam = cfg.beam.fraction(stage)`` the beam-splitter fraction, ``d = D / n_subap``
    the subaperture side [m], ``F`` the frame rate [Hz], ``T`` the transmission to the
    detector and ``QE`` the quantum efficiency (paper, Sec. 3 and Table 1).  A
    subaperture is a full ``d x d`` square; partially illuminated ones receive
    proportionally less (handled by the WFS models).

    Parameters
    ----------
    cfg : the system configuration.
    stage : 1 (Shack-Hartmann) or 2 (pyramid).
    """
    if stage not in (1, 2):
        raise ValueError(f"stage must be 1 or 2, got {stage!r}")
    st = cfg.stage(stage)
    band = cfg.beam.band(stage)
    flux = photon_flux(star_magnitude(cfg, band), band) * cfg.photometry.scale(band)
    subap_m = cfg.telescope.diameter_m / st.n_subap
    return (flux * cfg.beam.fraction(stage) * subap_m ** 2 / st.rate_hz
            * st.transmission * st.qe)


def photon_budget(cfg: SystemConfig) -> dict[str, Any]:
    """The photon budget of both wavefront sensors as a plain JSON-ready dict.

    Keys: ``stage1_photons_per_subap_frame``, ``stage2_photons_per_subap_frame``,
    ``beam_mode``, ``split``, ``mag_I``, ``mag_J``, ``color_I_minus_J``,
    ``zero_points_photons_s_m2`` (scaled by ``photometry.zero_point_scale_*``),
    ``zero_point_scales``, ``zero_point_source``, ``bands_m`` and, per stage
    (``stage1``, ``stage2``): band, wavelength and bandwidth [m], magnitude, light
    fraction, photon flux at the telescope [photons s^-1 m^-2], rate [Hz], subaperture
    side [m], transmission, QE, photons per subaperture per frame and detected photons
    per frame over the whole (annular) pupil ``pi/4 (D^2 - D_obs^2)``.
    """
    tel = cfg.telescope
    pupil_area_m2 = math.pi / 4 * (tel.diameter_m ** 2 - tel.obstruction_m ** 2)
    out: dict[str, Any] = {
        "beam_mode": cfg.beam.mode,
        "split": cfg.beam.split if cfg.beam.mode == "grey" else None,
        "mag_I": cfg.star.mag_I,
        "mag_J": cfg.star.mag_J,
        "color_I_minus_J": cfg.star.color_I_minus_J,
        "zero_points_photons_s_m2": {b: v * cfg.photometry.scale(b)
                                     for b, v in ZERO_POINT_PHOTONS_S_M2.items()},
        "zero_point_scales": {b: cfg.photometry.scale(b) for b in ZERO_POINT_PHOTONS_S_M2},
        "zero_point_source": "Bessell, Castelli & Plez (1998) Table A2 f_lambda, "
                             "N0 = f_lambda * bandwidth * lambda / (h c)",
        "bands_m": {b: {"wavelength_m": w, "bandwidth_m": bw}
                    for b, (w, bw) in BANDS_M.items()},
        "pupil_area_m2": pupil_area_m2,
    }
    for i in (1, 2):
        st = cfg.stage(i)
        band = cfg.beam.band(i)
        mag = star_magnitude(cfg, band)
        flux = photon_flux(mag, band) * cfg.photometry.scale(band)
        n_sub = photons_per_subap_frame(cfg, i)
        subap_m = tel.diameter_m / st.n_subap
        out[f"stage{i}"] = {
            "wfs": st.wfs,
            "band": band,
            "wavelength_m": BANDS_M[band][0],
            "bandwidth_m": BANDS_M[band][1],
            "magnitude": mag,
            "light_fraction": cfg.beam.fraction(i),
            "photon_flux_s_m2": flux,
            "rate_hz": st.rate_hz,
            "n_subap": st.n_subap,
            "subaperture_m": subap_m,
            "transmission": st.transmission,
            "qe": st.qe,
            "photons_per_subap_frame": n_sub,
            "photons_per_frame_pupil": n_sub * pupil_area_m2 / subap_m ** 2,
        }
        out[f"stage{i}_photons_per_subap_frame"] = n_sub
    return out
