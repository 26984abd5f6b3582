"""Typed, immutable, validated configuration of the two-stage CAO system.

Every default is the paper's (Table 1 and Sec. 3 of ``cascade-ao-contrast-paper.tex``;
see ``docs/ARCHITECTURE.md``); every choice the paper leaves open is a field with a
default and a comment saying why.  Each numeric field is validated in ``__post_init__``
and a bad value raises :class:`ConfigError` with a one-line message of the form
``stage2.ron_e: must be >= 0, got -1``.

Overrides use dotted keys (``stage2.rate_hz=1000``) through :func:`apply_overrides`, the
one entry point shared by the CLI ``--set`` option and the sweep ``[system]`` table.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass, field, fields, replace
from typing import Any

#: Reference wavelength at which r0 is quoted [m] (paper, Table 1).
R0_REFERENCE_WAVELENGTH_M = 550e-9

#: Photometric bands: centre and width [m] (paper, Table 1).
BANDS_M = {"I": (790e-9, 150e-9), "J": (1215e-9, 260e-9)}


class ConfigError(ValueError):
    """A configuration value out of its allowed range (message is one line)."""


class ConfigWarning(UserWarning):
    """An accepted configuration with a known bias (message is one line)."""


def _check(section: str, name: str, value: Any, *, ge=None, gt=None, le=None, lt=None,
           integer: bool = False) -> None:
    key = f"{section}.{name}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key}: must be a number, got {value!r}")
    if integer and int(value) != value:
        raise ConfigError(f"{key}: must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{key}: must be finite, got {value!r}")
    if ge is not None and value < ge:
        raise ConfigError(f"{key}: must be >= {ge}, got {value:g}")
    if gt is not None and value <= gt:
        raise ConfigError(f"{key}: must be > {gt}, got {value:g}")
    if le is not None and value > le:
        raise ConfigError(f"{key}: must be <= {le}, got {value:g}")
    if lt is not None and value >= lt:
        raise ConfigError(f"{key}: must be < {lt}, got {value:g}")


def r0_at(r0_550_m: float, wavelength_m: float) -> float:
    """Fried parameter at ``wavelength_m`` from its value at 550 nm: r0 ~ lambda^(6/5)."""
    return r0_550_m * (wavelength_m / R0_REFERENCE_WAVELENGTH_M) ** 1.2


@dataclass(frozen=True)
class AtmosphereConfig:
    """Von Karman turbulence in frozen-flow layers (paper, Table 1)."""

    r0_m: float = 0.157                # at 550 nm; the paper uses 0.10 and 0.157
    L0_m: float = 25.0
    fractional_r0: tuple[float, ...] = (53.28, 1.45, 3.5, 9.57, 10.83, 4.37, 6.58, 3.71, 6.71)
    altitude_m: tuple[float, ...] = (42, 140, 281, 562, 1125, 2250, 4500, 9000, 18000)
    wind_speed_mps: tuple[float, ...] = (15, 13, 13, 9, 9, 15, 25, 40, 21)
    wind_direction_deg: tuple[float, ...] = (38, 34, 54, 42, 57, 48, -102, -83, -77)
    wind_scale: float = 1.0            # 1.5 for the paper's speckle-lifetime run
    # Open choice: a periodic FFT screen per layer, this many pupil pixels on a side.
    # 2048 px at 8/216 m per px is 76 m = 3 L0: low orders are well represented and the
    # fastest layer (40 m/s) repeats after 1.9 s (documented in ARCHITECTURE.md).
    screen_px: int = 2048

    def __post_init__(self):
        s = "atmosphere"
        _check(s, "r0_m", self.r0_m, gt=0, le=10)
        _check(s, "L0_m", self.L0_m, gt=0, le=1e4)
        _check(s, "wind_scale", self.wind_scale, ge=0, le=10)
        _check(s, "screen_px", self.screen_px, ge=64, le=16384, integer=True)
        n = len(self.fractional_r0)
        if n == 0:
            raise ConfigError(f"{s}.fractional_r0: must have at least one layer, got 0")
        for name in ("altitude_m", "wind_speed_mps", "wind_direction_deg"):
            if len(getattr(self, name)) != n:
                raise ConfigError(f"{s}.{name}: must have {n} values (one per layer), "
                                  f"got {len(getattr(self, name))}")
        for name in ("fractional_r0", "altitude_m", "wind_speed_mps", "wind_direction_deg"):
            for v in getattr(self, name):
                _check(s, name, v)
        if any(v < 0 for v in self.fractional_r0) or sum(self.fractional_r0) <= 0:
            raise ConfigError(f"{s}.fractional_r0: must be >= 0 with a positive sum, "
                              f"got {list(self.fractional_r0)}")
        if any(v < 0 for v in self.wind_speed_mps):
            raise ConfigError(f"{s}.wind_speed_mps: must be >= 0, got {list(self.wind_speed_mps)}")

    @property
    def layer_weights(self) -> tuple[float, ...]:
        """Fraction of the turbulence (Cn2 dh) in each layer, summing to 1."""
        tot = sum(self.fractional_r0)
        return tuple(v / tot for v in self.fractional_r0)


@dataclass(frozen=True)
class TelescopeConfig:
    """Telescope pupil (paper, Table 1) and its sampling (open choice)."""

    diameter_m: float = 8.0
    obstruction_m: float = 1.16
    # Open choice: 216 px = 6 px per SH subaperture (OOPAO-like 4-6 px) and 12 px per
    # pyramid subaperture; also the SH detector size of Table 1.
    pupil_px: int = 216

    def __post_init__(self):
        s = "telescope"
        _check(s, "diameter_m", self.diameter_m, gt=0, le=100)
        _check(s, "obstruction_m", self.obstruction_m, ge=0, lt=self.diameter_m)
        _check(s, "pupil_px", self.pupil_px, ge=16, le=2048, integer=True)

    @property
    def pixel_m(self) -> float:
        return self.diameter_m / self.pupil_px


@dataclass(frozen=True)
class StarConfig:
    """Guide star: I magnitude and colour (M5 template, Proxima Cen; paper, Table 1)."""

    mag_I: float = 7.41
    color_I_minus_J: float = 2.06

    def __post_init__(self):
        _check("star", "mag_I", self.mag_I, ge=-5, le=25)
        _check("star", "color_I_minus_J", self.color_I_minus_J, ge=-5, le=10)

    @property
    def mag_J(self) -> float:
        return self.mag_I - self.color_I_minus_J


@dataclass(frozen=True)
class BeamConfig:
    """Beam splitting between the stages: grey (fraction ``split`` of I light to stage 1,
    both WFS in I) or dichroic (all J light to stage 1, all I light to stage 2)."""

    mode: str = "grey"
    split: float = 0.8                 # fraction to stage 1 (grey only); paper's best: 80/20

    def __post_init__(self):
        if self.mode not in ("grey", "dichroic"):
            raise ConfigError(f"beam.mode: must be 'grey' or 'dichroic', got {self.mode!r}")
        _check("beam", "split", self.split, ge=0, le=1)

    def band(self, stage: int) -> str:
        """Photometric band of the WFS of ``stage`` (1 or 2)."""
        return "J" if (self.mode == "dichroic" and stage == 1) else "I"

    def fraction(self, stage: int) -> float:
        """Fraction of that band's light that reaches the WFS of ``stage``."""
        if self.mode == "dichroic":
            return 1.0
        return self.split if stage == 1 else 1.0 - self.split


#: Shack-Hartmann centroid estimators (stage*.sh.centroid).
SH_CENTROIDS = ("expected-flux", "cog")

#: Stage controllers (stage*.controller; docs/CONTROLLERS.md).  Stage 1 runs the integrator
#: only: the notch targets the lines at multiples of F1 that stage 2 sees.
STAGE2_CONTROLLERS = ("integrator", "integrator_notch", "predictive", "lqg")


@dataclass(frozen=True)
class ShackHartmannConfig:
    """The Shack-Hartmann's own settings (section ``stageN.sh``; open choices, docs/physics/
    shack_hartmann.md).  Only a stage whose ``wfs`` is "shack-hartmann" has this section."""

    # SH spot sampling (detector pixels per lambda/d at the WFS wavelength); 2 = Nyquist,
    # 6 px per subaperture then give a 3 lambda/d field of view (OOMAO-like).
    nyquist: float = 2.0
    # Centre-of-gravity threshold [e-] subtracted from every pixel, negatives clipped (0 =
    # clip the negative read-noise values only, which keeps a faint spot's centroid inside
    # the field of view); a negative value disables thresholding.
    threshold_e: float = 0.0
    # Centroid.  "expected-flux": sum(pixel x) / expected photo-electrons in the window (raw
    # pixels, no threshold): its slope gain does not depend on the flux (measured within 2 %
    # from I = 3 to 10, docs/physics/shack_hartmann.md).  "cog": the centre of gravity with
    # threshold_e, whose gain falls at low flux (0.20 of its bright value at I = 10 with
    # threshold 0: the clipped read noise is a positive pedestal).
    centroid: str = "expected-flux"
    # Full width of a square field stop in the WFS focal plane before the lenslet array
    # (SPHERE SAXO's spatial filter against aliasing; Poyneer & Macintosh 2004), in lambda/d
    # at the WFS wavelength, d = subaperture pitch; 0 = none (the paper).  Its flux loss is
    # modelled (optics.spatial_filter.FieldStop).
    spatial_filter_lambda_d: float = 0.0

    def validate(self, section: str) -> None:
        if self.centroid not in SH_CENTROIDS:
            raise ConfigError(f"{section}.centroid: must be one of "
                              f"{', '.join(SH_CENTROIDS)}, got {self.centroid!r}")
        _check(section, "nyquist", self.nyquist, ge=0.5, le=8)
        _check(section, "threshold_e", self.threshold_e, ge=-1, le=1e6)
        _check(section, "spatial_filter_lambda_d", self.spatial_filter_lambda_d, ge=0, le=100)
        if 0 < self.spatial_filter_lambda_d < 0.5:
            # a stop of width w passes |f| < w / (2 d): below 0.5 it removes more than half
            # of the SH's own band 1 / (2 d), and on the FFT grid it can pass the mean only
            # (no slope at all: it was a traceback in the calibration)
            raise ConfigError(f"{section}.spatial_filter_lambda_d: must be 0 (none) or in "
                              f"[0.5, 100], got {self.spatial_filter_lambda_d:g}")


@dataclass(frozen=True)
class PyramidConfig:
    """The unmodulated pyramid's own settings (section ``stageN.pyramid``; open choices,
    docs/physics/pyramid.md).  Only a stage whose ``wfs`` is "pyramid" has this section."""

    # Pyramid field: pupil images separated by this many pupil pixels.
    gap_px: int = 24
    # Focal plane; 0 = continuous (M -> infinity, default), else the FFT grid M of the
    # Fourier-filtering model (even, >= 2 (n + gap); docs/VALIDATION.md uses 2 (n + gap),
    # the peer code's grid, to isolate the effect of the sampling).
    fft_px: int = 0

    def validate(self, section: str) -> None:
        _check(section, "gap_px", self.gap_px, ge=0, le=1024, integer=True)
        _check(section, "fft_px", self.fft_px, ge=0, le=16384, integer=True)


#: Wavefront-sensor types (stage*.wfs) -> the name of their section in the stage.
SENSOR_SECTIONS = {"shack-hartmann": "sh", "pyramid": "pyramid"}
#: Section name -> its dataclass.
SENSOR_CONFIGS = {"sh": ShackHartmannConfig, "pyramid": PyramidConfig}
#: Stage keys of the flat layout before the sensor sections -> (section, field) now; read
#: with a one-line ConfigWarning (files of results written before are read silently).
MOVED_STAGE_KEYS = {"sh_nyquist": ("sh", "nyquist"), "sh_threshold_e": ("sh", "threshold_e"),
                    "sh_centroid": ("sh", "centroid"),
                    "spatial_filter_lambda_d": ("sh", "spatial_filter_lambda_d"),
                    "pyramid_gap_px": ("pyramid", "gap_px"),
                    "pyramid_fft_px": ("pyramid", "fft_px")}


@dataclass(frozen=True)
class StageConfig:
    """One AO stage: WFS geometry and detector, DM, modal basis and integrator, and the
    section of its sensor type (``sh`` or ``pyramid``; the other one is None)."""

    wfs: str = "shack-hartmann"        # "shack-hartmann" or "pyramid"
    n_subap: int = 36
    n_act: int = 37
    n_modes: int = 800
    detector_px: int = 216
    transmission: float = 0.2
    qe: float = 0.5
    ron_e: float = 0.5
    rate_hz: float = 1000.0
    delay_frames: int = 2
    gain: float = 0.5
    # Open choice: Gaussian influence functions, value at the neighbouring actuator.
    dm_coupling: float = 0.2
    # Open choice: a subaperture is valid if its illuminated fraction is >= this.
    min_illumination: float = 0.5
    # Optional compensation of the optical gains in the reconstructor (off: paper).
    optical_gain_compensation: bool = False
    # The stage controller (docs/CONTROLLERS.md): "integrator" (the paper), or, stage 2 only,
    # "integrator_notch" (the integrator plus delay-compensated resonant terms of gain
    # notch_gain and pole radius notch_radius at every multiple of F1 up to F2/2) or
    # "predictive" (integrator until the end of training, then a per-mode Wiener predictor
    # of predictor_order taps identified on the pseudo-open-loop data of
    # [predictor_train_start_s, predictor_train_start_s + predictor_train_s), then frozen)
    # or "lqg" (integrator during the same training segment, then a per-mode steady-state
    # Kalman predictor of an AR(lqg_ar_order) + white-noise model identified on it, its
    # noise variance inflated until the loop is stable for WFS optical gains down to
    # lqg_min_optical_gain).
    controller: str = "integrator"
    notch_gain: float = 0.01
    notch_radius: float = 0.995
    predictor_order: int = 16
    predictor_train_start_s: float = 0.02
    predictor_train_s: float = 0.06
    lqg_ar_order: int = 2
    lqg_min_optical_gain: float = 0.3
    # The sensor's own section: None = the defaults of the sensor of ``wfs`` (filled in
    # here); a section of the other sensor type is refused by validate().
    sh: ShackHartmannConfig | None = None
    pyramid: PyramidConfig | None = None

    def __post_init__(self):
        name = SENSOR_SECTIONS.get(self.wfs)
        if name is not None and getattr(self, name) is None:
            object.__setattr__(self, name, SENSOR_CONFIGS[name]())

    @property
    def sensor(self) -> ShackHartmannConfig | PyramidConfig:
        """The section of this stage's sensor type."""
        return getattr(self, SENSOR_SECTIONS[self.wfs])

    def validate(self, section: str) -> None:
        if self.wfs not in SENSOR_SECTIONS:
            raise ConfigError(f"{section}.wfs: must be 'shack-hartmann' or 'pyramid', "
                              f"got {self.wfs!r}")
        for wfs, name in SENSOR_SECTIONS.items():
            if wfs != self.wfs and getattr(self, name) is not None:
                raise ConfigError(f"{section}.{name}: only for {section}.wfs = {wfs!r}, "
                                  f"got {section}.wfs = {self.wfs!r}")
        self.sensor.validate(f"{section}.{SENSOR_SECTIONS[self.wfs]}")
        _check(section, "n_subap", self.n_subap, ge=2, le=200, integer=True)
        _check(section, "n_act", self.n_act, ge=2, le=201, integer=True)
        _check(section, "n_modes", self.n_modes, ge=1, le=40000, integer=True)
        _check(section, "detector_px", self.detector_px, ge=2, le=4096, integer=True)
        _check(section, "transmission", self.transmission, gt=0, le=1)
        _check(section, "qe", self.qe, gt=0, le=1)
        _check(section, "ron_e", self.ron_e, ge=0, le=1000)
        _check(section, "rate_hz", self.rate_hz, gt=0, le=1e5)
        _check(section, "delay_frames", self.delay_frames, ge=1, le=10, integer=True)
        _check(section, "gain", self.gain, ge=0, le=2)
        _check(section, "dm_coupling", self.dm_coupling, gt=0, lt=1)
        _check(section, "min_illumination", self.min_illumination, gt=0, le=1)
        self._validate_controller(section)
        if self.n_modes > self.n_act ** 2:
            raise ConfigError(f"{section}.n_modes: must be <= n_act^2 = {self.n_act ** 2}, "
                              f"got {self.n_modes}")


    def _validate_controller(self, section: str) -> None:
        allowed = STAGE2_CONTROLLERS if section == "stage2" else ("integrator",)
        if self.controller not in allowed:
            raise ConfigError(f"{section}.controller: must be one of {', '.join(allowed)}, "
                              f"got {self.controller!r}")
        _check(section, "notch_gain", self.notch_gain, ge=0, le=10)
        _check(section, "notch_radius", self.notch_radius, ge=0, lt=1)
        _check(section, "predictor_order", self.predictor_order, ge=1, le=512, integer=True)
        _check(section, "predictor_train_start_s", self.predictor_train_start_s, ge=0,
               le=3600)
        _check(section, "predictor_train_s", self.predictor_train_s, gt=0, le=3600)
        _check(section, "lqg_ar_order", self.lqg_ar_order, ge=1, le=2, integer=True)
        _check(section, "lqg_min_optical_gain", self.lqg_min_optical_gain, gt=0, le=1)
        frames = int(round(self.predictor_train_s * self.rate_hz))
        if self.controller == "lqg" and frames <= 64:
            raise ConfigError(f"{section}.predictor_train_s: the LQG identification needs "
                              f"more than 64 frames at {self.rate_hz:g} Hz, got "
                              f"{self.predictor_train_s:g}")
        need = self.predictor_order + self.delay_frames
        if self.controller == "predictive" and frames <= need:
            raise ConfigError(f"{section}.predictor_train_s: must hold more than "
                              f"predictor_order + delay_frames = {need} frames at "
                              f"{self.rate_hz:g} Hz, got {self.predictor_train_s:g}")


def _stage1_default() -> StageConfig:
    return StageConfig()


def _stage2_default() -> StageConfig:
    return StageConfig(wfs="pyramid", n_subap=18, n_act=19, n_modes=200, rate_hz=4000.0)


@dataclass(frozen=True)
class ScienceConfig:
    """Science camera: wavelength, PSF sampling, contrast analysis (paper, Sec. 3.2)."""

    wavelength_m: float = 760e-9       # contrast quoted at 760 nm (O2 A band)
    # Open choice: 2 px per lambda/D (Nyquist) over +-field_lambda_d.
    sampling_px_per_lambda_d: float = 2.0
    field_lambda_d: float = 20.0
    annulus_width_lambda_d: float = 0.5
    contrast_separation_mas: float = 40.0
    # Open choice: one PSF every this many stage-2 steps.  5 (800 Hz) is co-prime with
    # F2/F1 = 4, so the frames fall on every stage-2 sub-step of a stage-1 frame in turn
    # (a multiple of F2/F1, e.g. 4, always takes the same sub-step: the oldest stage-1
    # command, a stroboscopic bias of ~1.3x on stage 1's raw contrast; docs/PAPER.md).
    # A cadence sharing a factor with F2/F1 is accepted with a ConfigWarning.
    psf_every_steps: int = 5

    def __post_init__(self):
        s = "science"
        _check(s, "wavelength_m", self.wavelength_m, gt=1e-7, lt=1e-4)
        _check(s, "sampling_px_per_lambda_d", self.sampling_px_per_lambda_d, ge=1, le=8)
        _check(s, "field_lambda_d", self.field_lambda_d, gt=1, le=200)
        _check(s, "annulus_width_lambda_d", self.annulus_width_lambda_d, gt=0, le=10)
        _check(s, "contrast_separation_mas", self.contrast_separation_mas, gt=0, le=1e5)
        _check(s, "psf_every_steps", self.psf_every_steps, ge=1, le=100000, integer=True)


@dataclass(frozen=True)
class PhotometryConfig:
    """Multiplicative scales of the band zero points (docs/physics/photometry.md).

    The defaults (1) keep the physical zero points of Bessell, Castelli & Plez (1998); a
    scale s multiplies every photon count in that band (a change of -2.5 log10 s in the
    zero-point magnitude), e.g. to match an instrument's measured counts or the paper's
    (sweeps/presets/paper-photometry.toml)."""

    zero_point_scale_I: float = 1.0
    zero_point_scale_J: float = 1.0

    def __post_init__(self):
        for band in ("I", "J"):
            _check("photometry", f"zero_point_scale_{band}",
                   getattr(self, f"zero_point_scale_{band}"), gt=0, le=100)

    def scale(self, band: str) -> float:
        """The zero-point scale of ``band`` ("I" or "J")."""
        return self.zero_point_scale_I if band == "I" else self.zero_point_scale_J


#: Simulation fidelities (run.fidelity).
FIDELITIES = ("physical", "fast", "analytic")


@dataclass(frozen=True)
class FastConfig:
    """The approximations of the fast path (``run.fidelity = "fast"``; docs/FASTPATH.md).

    Ignored by the physical path."""

    # The stage-2 pyramid sees the residual OPD sampled on a pupil b times coarser (its cost
    # scales as n^3: b = 2 is 8x cheaper); its own calibration on the coarse pupil.
    pyramid_binning: int = 2
    # One science PSF every this many stage-2 steps (physical: science.psf_every_steps);
    # 9 is co-prime with F2/F1 = 4 (every sub-step sampled equally, see ScienceConfig).
    psf_every_steps: int = 9
    # Detector pixels whose expected count is at least this [e-] get Gaussian photon noise
    # N(lambda, lambda) instead of Poisson(lambda) (0 disables the approximation).
    gaussian_photon_noise_above_e: float = 30.0
    # (The fast sweeps' shorter gain searches are a sweep setting: [sweep] search_duration_s
    # in the spec, caosweep.sweep.spec.)

    def __post_init__(self):
        s = "fast"
        _check(s, "pyramid_binning", self.pyramid_binning, ge=1, le=8, integer=True)
        _check(s, "psf_every_steps", self.psf_every_steps, ge=1, le=100000, integer=True)
        _check(s, "gaussian_photon_noise_above_e", self.gaussian_photon_noise_above_e,
               ge=0, le=1e9)


@dataclass(frozen=True)
class RunConfig:
    """Run length, burn-in, seed and which stages are active."""

    duration_s: float = 1.0            # paper: 10 s (10,000 stage-1 frames)
    burn_in_s: float = 0.1
    seed: int = 1
    stages: int = 2                    # 1 = stage 1 alone, 2 = CAO
    noise: bool = True                 # photon + read-out noise on both WFS
    # Error-budget switch (docs/physics/budget.md): a perfect anti-aliasing filter on each
    # WFS input -- the OPD the WFS sees is low-passed to |fx|, |fy| < 1 / (2 pitch) of its
    # stage's DM (FFT on the pupil map, caosweep.optics.spatial_filter.PhaseLowPass).  Not
    # an optical component: off for every physical result.
    anti_aliasing: bool = False
    # A loop whose residual RMS over the last 20 stage-1 frames is at least this multiple of
    # the turbulence RMS does not correct: it is stopped and reported "diverged".
    divergence_factor: float = 1.0
    # "physical": the diffractive reference path; "fast": the approximations of [fast]
    # (docs/FASTPATH.md), only acceptable within the tolerances tests/test_fastpath.py checks;
    # "analytic": the Fourier-domain model of caosweep.analytic (docs/ANALYTIC.md).
    # A sweep chooses it in its spec ([sweep] fidelity, or run --fidelity); expansion sets it
    # here for every job.  One job: --set run.fidelity=fast.
    fidelity: str = "physical"

    def __post_init__(self):
        s = "run"
        if self.fidelity not in FIDELITIES:
            raise ConfigError(f"run.fidelity: must be one of {', '.join(FIDELITIES)}, "
                              f"got {self.fidelity!r}")
        _check(s, "duration_s", self.duration_s, gt=0, le=3600)
        _check(s, "burn_in_s", self.burn_in_s, ge=0, lt=self.duration_s)
        _check(s, "seed", self.seed, ge=0, le=2 ** 63 - 1, integer=True)
        _check(s, "stages", self.stages, ge=1, le=2, integer=True)
        _check(s, "divergence_factor", self.divergence_factor, gt=0, le=1e6)


@dataclass(frozen=True)
class SystemConfig:
    """The whole system; defaults reproduce Table 1 of the paper."""

    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    telescope: TelescopeConfig = field(default_factory=TelescopeConfig)
    star: StarConfig = field(default_factory=StarConfig)
    beam: BeamConfig = field(default_factory=BeamConfig)
    stage1: StageConfig = field(default_factory=_stage1_default)
    stage2: StageConfig = field(default_factory=_stage2_default)
    science: ScienceConfig = field(default_factory=ScienceConfig)
    run: RunConfig = field(default_factory=RunConfig)
    fast: FastConfig = field(default_factory=FastConfig)
    photometry: PhotometryConfig = field(default_factory=PhotometryConfig)

    def __post_init__(self):
        self.stage1.validate("stage1")
        self.stage2.validate("stage2")
        for name in ("stage1", "stage2"):
            st = getattr(self, name)
            if self.telescope.pupil_px % st.n_subap:
                raise ConfigError(f"telescope.pupil_px: must be a multiple of {name}.n_subap "
                                  f"= {st.n_subap}, got {self.telescope.pupil_px}")
            if st.wfs == "pyramid" and st.pyramid.fft_px:
                c4 = 4 * ((self.telescope.pupil_px + st.pyramid.gap_px + 1) // 2)
                if st.pyramid.fft_px % 2 or st.pyramid.fft_px < c4:
                    raise ConfigError(f"{name}.pyramid.fft_px: must be 0 (continuous) or "
                                      f"even and >= {c4}, got {st.pyramid.fft_px}")
            if st.detector_px % st.n_subap and st.wfs == "shack-hartmann":
                raise ConfigError(f"{name}.detector_px: must be a multiple of {name}.n_subap "
                                  f"= {st.n_subap}, got {st.detector_px}")
            if st.detector_px < 2 * st.n_subap and st.wfs == "shack-hartmann":
                # one pixel per subaperture measures no slope (it was a traceback)
                raise ConfigError(f"{name}.detector_px: must be >= 2 x {name}.n_subap = "
                                  f"{2 * st.n_subap} (2 pixels per subaperture), "
                                  f"got {st.detector_px}")
        if self.run.fidelity == "fast":
            b = self.fast.pyramid_binning
            px2 = self.telescope.pupil_px // self.stage2.n_subap
            if px2 % b:
                raise ConfigError(f"fast.pyramid_binning: must divide the stage-2 pixels per "
                                  f"subaperture ({px2}), got {b}")
            if self.stage2.optical_gain_compensation:
                raise ConfigError("stage2.optical_gain_compensation: not available with "
                                  "run.fidelity = \"fast\" (use the physical path)")
        ratio = self.stage2.rate_hz / self.stage1.rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(f"stage2.rate_hz: must be an integer multiple of stage1.rate_hz "
                              f"= {self.stage1.rate_hz:g}, got {self.stage2.rate_hz:g}")
        st2 = self.stage2
        train_end = st2.predictor_train_start_s + st2.predictor_train_s
        if st2.controller in ("predictive", "lqg") and train_end > self.run.burn_in_s:
            warnings.warn(f"stage2.predictor_train_s: the {st2.controller} training ends at "
                          f"{train_end:g} s, after run.burn_in_s = {self.run.burn_in_s:g} s: "
                          f"the statistics include integrator frames", ConfigWarning,
                          stacklevel=3)
        bias = self.science_cadence_bias()
        if bias:
            warnings.warn(bias, ConfigWarning, stacklevel=3)

    def science_cadence_bias(self) -> str:
        """A one-line description of the stroboscopic bias of the science cadence, or "".

        A science frame every ``e`` stage-2 steps falls on ``n / gcd(e, n)`` of the
        ``n = F2/F1`` sub-steps of a stage-1 frame; all are sampled equally (each once
        every ``n`` frames) iff ``gcd(e, n) = 1``.  Ignored when the run holds fewer than
        two frames (e.g. ``psf_every_steps = 100000``: no science images)."""
        n = self.rate_ratio
        fast = self.run.fidelity == "fast"
        key = "fast.psf_every_steps" if fast else "science.psf_every_steps"
        e = self.fast.psf_every_steps if fast else self.science.psf_every_steps
        g = math.gcd(e, n)
        n_steps = (self.run.duration_s - self.run.burn_in_s) * self.stage2.rate_hz
        if g == 1 or 2 * e > n_steps:
            return ""
        return (f"{key} = {e} shares a factor {g} with F2/F1 = {n}: science frames sample "
                f"{n // g} of the {n} stage-2 sub-steps of a stage-1 frame (stroboscopic "
                f"bias); a cadence co-prime with {n} samples them all")

    # ---- derived quantities -------------------------------------------------------
    @property
    def rate_ratio(self) -> int:
        """n = F2 / F1: stage-2 steps per stage-1 frame."""
        return int(round(self.stage2.rate_hz / self.stage1.rate_hz))

    @property
    def step_s(self) -> float:
        """Simulation time step: the stage-2 frame T2 = 1/F2 [s]."""
        return 1.0 / self.stage2.rate_hz

    def stage(self, i: int) -> StageConfig:
        return self.stage1 if i == 1 else self.stage2

    def derived(self) -> dict[str, Any]:
        """Quantities derived from the configuration, as plain JSON-ready values."""
        tel, sci = self.telescope, self.science
        lam_d_mas = sci.wavelength_m / tel.diameter_m * 180 / math.pi * 3600e3
        out: dict[str, Any] = {
            "pupil_px": tel.pupil_px,
            "pupil_pixel_m": tel.pixel_m,
            "rate_ratio": self.rate_ratio,
            "step_s": self.step_s,
            "lambda_over_d_mas_science": lam_d_mas,
            "contrast_separation_lambda_d": sci.contrast_separation_mas / lam_d_mas,
            "r0_m": {
                "550nm": self.atmosphere.r0_m,
                "science": r0_at(self.atmosphere.r0_m, sci.wavelength_m),
                "I": r0_at(self.atmosphere.r0_m, BANDS_M["I"][0]),
                "J": r0_at(self.atmosphere.r0_m, BANDS_M["J"][0]),
            },
        }
        for i in (1, 2):
            st = self.stage(i)
            out[f"stage{i}"] = {
                "wfs": st.wfs,
                "band": self.beam.band(i),
                "wavelength_m": BANDS_M[self.beam.band(i)][0],
                "light_fraction": self.beam.fraction(i),
                "subaperture_m": tel.diameter_m / st.n_subap,
                "subaperture_px": tel.pupil_px // st.n_subap,
                "actuator_pitch_m": tel.diameter_m / (st.n_act - 1),
                # Control radius: (n_act - 1) / 2 lambda/D for a Fried-geometry DM.
                "control_radius_lambda_d": (st.n_act - 1) / 2,
                "control_radius_mas": (st.n_act - 1) / 2 * lam_d_mas,
            }
        return out

    def to_dict(self) -> dict[str, Any]:
        """Nested plain values; a stage holds the section of its own sensor only."""
        out = dataclasses.asdict(self)
        for name in ("stage1", "stage2"):
            for sensor in SENSOR_CONFIGS:
                if out[name][sensor] is None:
                    del out[name][sensor]
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


# ---- overrides ----------------------------------------------------------------------

def _coerce(key: str, current: Any, value: Any) -> Any:
    """Convert ``value`` (possibly a string from the command line) to the type of
    ``current``; raise ConfigError naming ``key`` otherwise."""
    if isinstance(current, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{key}: must be true or false, got {value!r}")
    if isinstance(current, tuple):
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError:
                value = [v for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: must be a list, got {value!r}")
        try:
            return tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: must be a list of numbers, got {value!r}") from None
    if isinstance(current, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value                      # exact (64-bit seeds do not fit a float)
        if isinstance(value, str) and value.strip().lstrip("+-").isdigit():
            return int(value)
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: must be an integer, got {value!r}") from None
        if isinstance(value, bool) or not math.isfinite(f) or f != int(f):
            raise ConfigError(f"{key}: must be an integer, got {value!r}")
        return int(f)
    if isinstance(current, float):
        if isinstance(value, bool):
            raise ConfigError(f"{key}: must be a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: must be a number, got {value!r}") from None
    if isinstance(current, str):
        if not isinstance(value, str):
            raise ConfigError(f"{key}: must be a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: cannot be overridden")


def allowed_keys(cfg: SystemConfig | None = None) -> list[str]:
    """Every dotted key that :func:`apply_overrides` accepts (``stageN.sh.*`` and
    ``stageN.pyramid.*`` for both stages: which one applies depends on ``stageN.wfs``)."""
    cfg = cfg or SystemConfig()
    out = []
    for sec in fields(cfg):
        for f in fields(getattr(cfg, sec.name)):
            if sec.name.startswith("stage") and f.name in SENSOR_CONFIGS:
                out += [f"{sec.name}.{f.name}.{g.name}"
                        for g in fields(SENSOR_CONFIGS[f.name])]
            else:
                out.append(f"{sec.name}.{f.name}")
    return out


#: Keys that left the system configuration: key -> where they are now (one-line error).
REMOVED_KEYS = {"fast.search_duration_s": "the sweep spec: [sweep] search_duration_s"}


def moved_key(key: str) -> str | None:
    """The current name of a stage key of the flat layout (``stage1.sh_nyquist`` ->
    ``stage1.sh.nyquist``), or None if ``key`` is not one."""
    parts = key.split(".")
    if len(parts) == 2 and parts[0] in ("stage1", "stage2") and parts[1] in MOVED_STAGE_KEYS:
        sensor, name = MOVED_STAGE_KEYS[parts[1]]
        return f"{parts[0]}.{sensor}.{name}"
    return None


def _split_key(cfg: SystemConfig, key: str) -> tuple[str, str | None, str]:
    """(section, sensor section or None, field) of a dotted key; ConfigError if unknown."""
    if key in REMOVED_KEYS:
        raise ConfigError(f"{key}: not a system setting any more; it is in "
                          f"{REMOVED_KEYS[key]}")
    parts = key.split(".")
    secs = [f.name for f in fields(cfg)]
    if len(parts) not in (2, 3) or parts[0] not in secs:
        raise ConfigError(f"{key}: unknown key; keys are SECTION.FIELD with SECTION in "
                          f"{{{', '.join(secs)}}}")
    sec = parts[0]
    names = [f.name for f in fields(getattr(cfg, sec))]
    if sec.startswith("stage") and parts[1] in SENSOR_CONFIGS:
        sub = [f.name for f in fields(SENSOR_CONFIGS[parts[1]])]
        if len(parts) != 3 or parts[2] not in sub:
            raise ConfigError(f"{key}: unknown key; {sec}.{parts[1]} has {', '.join(sub)}")
        return sec, parts[1], parts[2]
    if len(parts) != 2 or parts[1] not in names:
        raise ConfigError(f"{key}: unknown key; {sec} has {', '.join(names)}")
    return sec, None, parts[1]


def _with_sensor_values(section: str, stage: StageConfig, plain: dict,
                        sensors: dict[str, dict]) -> StageConfig:
    """``stage`` with its plain fields and sensor-section fields replaced; a changed
    ``wfs`` starts from the defaults of the new sensor's section."""
    wfs = plain.get("wfs", stage.wfs)
    if wfs not in SENSOR_SECTIONS:
        raise ConfigError(f"{section}.wfs: must be 'shack-hartmann' or 'pyramid', "
                          f"got {wfs!r}")
    if wfs != stage.wfs:
        plain = dict(plain, sh=None, pyramid=None)
    own = SENSOR_SECTIONS[wfs]
    for name, vals in sensors.items():
        if name != own:
            other = next(w for w, n in SENSOR_SECTIONS.items() if n == name)
            raise ConfigError(f"{section}.{name}.{next(iter(vals))}: only for "
                              f"{section}.wfs = {other!r}, got {section}.wfs = {wfs!r}")
        current = stage.sensor if wfs == stage.wfs else SENSOR_CONFIGS[own]()
        plain[own] = replace(current, **vals)
    return replace(stage, **plain)


def apply_overrides(cfg: SystemConfig, overrides: dict[str, Any]) -> SystemConfig:
    """Return a copy of ``cfg`` with dotted-key overrides applied and validated.

    Keys are ``SECTION.FIELD`` or, for a stage's sensor section, ``stageN.sh.FIELD`` /
    ``stageN.pyramid.FIELD``.  Unknown keys raise ConfigError listing the section's allowed
    keys; a stage key of the flat layout (``stage1.sh_nyquist``) is read as its current name
    with a one-line :class:`ConfigWarning`.
    """
    plain: dict[str, dict[str, Any]] = {}
    sensors: dict[str, dict[str, dict[str, Any]]] = {}
    for key, value in overrides.items():
        new = moved_key(key)
        if new is not None:
            warnings.warn(f"{key}: renamed {new} (the old name is read for now)",
                          ConfigWarning, stacklevel=2)
            key = new
        sec, sensor, name = _split_key(cfg, key)
        if sensor is None:
            plain.setdefault(sec, {})[name] = _coerce(key, getattr(getattr(cfg, sec), name),
                                                      value)
        else:
            default = getattr(SENSOR_CONFIGS[sensor](), name)
            sensors.setdefault(sec, {}).setdefault(sensor, {})[name] = _coerce(key, default,
                                                                             value)
    changes = {}
    for sec in dict.fromkeys([*plain, *sensors]):
        sub = getattr(cfg, sec)
        if sec.startswith("stage"):
            changes[sec] = _with_sensor_values(sec, sub, plain.get(sec, {}),
                                               sensors.get(sec, {}))
        else:
            changes[sec] = replace(sub, **plain[sec])
    return replace(cfg, **changes)


def parse_set_options(items: list[str]) -> dict[str, str]:
    """Parse ``KEY=VALUE`` strings from the command line."""
    out = {}
    for it in items:
        if "=" not in it:
            raise ConfigError(f"--set {it}: must be KEY=VALUE, e.g. stage2.rate_hz=1000")
        k, v = it.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _stage_from_dict(vals: dict) -> StageConfig:
    """A StageConfig from its dict, new layout or the flat one of files written before the
    sensor sections (whose keys of the other sensor type were unused: dropped)."""
    vals = dict(vals)
    sections = {name: vals.pop(name, None) for name in SENSOR_CONFIGS}
    own = SENSOR_SECTIONS.get(vals.get("wfs", "shack-hartmann"))
    flat = {}
    for old, (sensor, name) in MOVED_STAGE_KEYS.items():
        v = vals.pop(old, None)
        if v is not None and sensor == own:
            flat[name] = v
    if flat and sections.get(own) is None:
        sections[own] = flat
    for name, cls in SENSOR_CONFIGS.items():
        vals[name] = None if sections[name] is None else cls(**sections[name])
    return StageConfig(**vals)


def config_from_dict(doc: dict[str, Any]) -> SystemConfig:
    """Rebuild a SystemConfig from :meth:`SystemConfig.to_dict` output (validated); also
    reads the layout of earlier versions (flat stage keys, ``fast.search_duration_s``)."""
    sections = {}
    default = SystemConfig()
    for f in fields(SystemConfig):
        cls = type(getattr(default, f.name))
        vals = dict(doc.get(f.name, {}))
        for sub in fields(cls):
            if sub.name in vals and isinstance(vals[sub.name], list):
                vals[sub.name] = tuple(vals[sub.name])
        if cls is StageConfig:
            sections[f.name] = _stage_from_dict(vals)
            continue
        if f.name == "fast":
            vals.pop("search_duration_s", None)     # a sweep setting since the sensor sections
        sections[f.name] = cls(**vals)
    return SystemConfig(**sections)
