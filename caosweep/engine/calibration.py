"""Calibration of the two stages: pupil, DMs, KL bases, WFS models, interaction matrices
and reconstructors, computed once per geometry and cached on disk.

The cache key is a hash of every input the calibration depends on (geometry, sampling,
modal counts, WFS wavelengths and options, L0, and ``CALIBRATION_VERSION``); r0 is not in the
key because the KL modes depend on r0 only through a scale factor.  The cache holds plain
arrays in an ``.npz`` (no pickle: loaded with ``allow_pickle=False``); objects that are cheap to
rebuild (pupil, DMs, WFS models) are rebuilt from the configuration on load.

Modal basis: the zonal interaction matrix (one push-pull per actuator) gives the
actuator-space directions the WFS sees (``SENSED_RCOND``); the KL modes are built inside
that subspace (every sensed mode), the interaction matrix is measured on all of them and
pseudo-inverted, and only the first ``n_modes`` rows are kept as the reconstructor of the
controlled modes.  Reconstructing on the controlled modes alone would let the sensed but
uncontrolled modes alias into them (measured: the static closed-loop residual of a 37x37
stage with 800 modes rose from 86 nm to 310 nm RMS).

Interaction matrices: each KL mode is applied with a small amplitude (push and pull,
``0.02 rad`` at the WFS wavelength, well inside the linear range of both sensors) to the
noise-free WFS; the reconstructor is the truncated-SVD pseudo-inverse (relative singular value
threshold ``RECONSTRUCTOR_RCOND``, open choice), mapping a WFS signal to modal coefficients in
metres of OPD RMS.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from caosweep.atomic import atomic_write
from caosweep.config import BANDS_M, ConfigError, ConfigWarning, SystemConfig
from caosweep.keys import cache_root, content_key
from caosweep.optics.dm import DeformableMirror, make_dm
from caosweep.optics.kernels import MatVec32
from caosweep.optics.modes import ModalBasis, kl_basis, sensed_subspace
from caosweep.optics.pupil import Pupil, make_pupil
from caosweep.optics.pyramid import make_pyramid
from caosweep.optics.shack_hartmann import make_shack_hartmann
from caosweep.optics.wfs import WavefrontSensor

#: Bump when the calibration method changes, to invalidate old caches.
CALIBRATION_VERSION = 4
#: Push-pull amplitude for interaction matrices [rad RMS at the WFS wavelength].
PUSH_PULL_RAD = 0.02
#: Relative singular-value threshold of the reconstructor's pseudo-inverse.
RECONSTRUCTOR_RCOND = 1e-3
#: Actuator-space directions the WFS sees with a singular value below this fraction of the
#: largest are excluded from the modal basis (waffle and edge actuators; see
#: modes.sensed_subspace).  For the default 37x37/36x36 geometry the zonal singular values
#: fall off smoothly to 1/19 of the largest, then jump to 1/31 and 1/70 for the last 16
#: directions: the threshold sits in that gap.
SENSED_RCOND = 0.04
#: Smallest optical gain the compensation divides by (guards against a diverging
#: 1 / OG for an unsensed mode; never reached at the paper's operating points).
COMPENSATION_FLOOR = 0.05
#: r0 used to order the KL modes (variances scale as r0^(-5/3)) [m at 550 nm].
KL_REFERENCE_R0_M = 0.1


@dataclass(frozen=True)
class StageCalibration:
    """Everything one stage needs in the loop."""

    dm: DeformableMirror
    basis: ModalBasis
    wfs: WavefrontSensor             # ShackHartmann or Pyramid (optics.wfs)
    interaction: np.ndarray          # (n_meas, n_modes) signal per metre of modal OPD RMS
    reconstructor: np.ndarray        # (n_modes, n_meas)
    wavelength_m: float

    @cached_property
    def _reconstructor32(self) -> MatVec32:
        return MatVec32(self.reconstructor)

    @cached_property
    def _commands32(self) -> MatVec32:
        return MatVec32(self.basis.commands)

    def reconstruct(self, signal: np.ndarray) -> np.ndarray:
        """Modal coefficients ``reconstructor @ signal`` (n_modes,), the matrix held in
        float32 (:class:`caosweep.optics.kernels.MatVec32`: float64 arithmetic, ~4e-8
        relative; 2x faster than the float64 BLAS mat-vec, which is memory-bound)."""
        return self._reconstructor32(signal)

    def commands(self, modal: np.ndarray) -> np.ndarray:
        """DM actuator commands ``basis.commands @ modal`` (n_act_valid,), the matrix held
        in float32 like :meth:`reconstruct`."""
        return self._commands32(modal)


@dataclass(frozen=True)
class Calibration:
    pupil: Pupil
    stage1: StageCalibration
    stage2: StageCalibration
    key: str
    loaded_from_cache: bool
    wall_s: float

    def stage(self, i: int) -> StageCalibration:
        return self.stage1 if i == 1 else self.stage2


def calibration_inputs(cfg: SystemConfig) -> dict:
    """The inputs the calibration depends on, as a canonical dict (hashed for the key)."""
    tel = cfg.telescope
    d = {"version": CALIBRATION_VERSION, "D": tel.diameter_m, "obs": tel.obstruction_m,
         "pupil_px": tel.pupil_px, "L0": cfg.atmosphere.L0_m,
         "push_pull": PUSH_PULL_RAD, "rcond": RECONSTRUCTOR_RCOND, "sensed": SENSED_RCOND,
         "kl_r0": KL_REFERENCE_R0_M}
    for i in (1, 2):
        st = cfg.stage(i)
        d[f"stage{i}"] = {"wfs": st.wfs, "n_subap": st.n_subap, "n_act": st.n_act,
                          "n_modes": st.n_modes, "detector_px": st.detector_px,
                          "coupling": st.dm_coupling, "min_illum": st.min_illumination,
                          "wavelength_m": BANDS_M[cfg.beam.band(i)][0]}
        # only the settings of the stage's own sensor type (its section of the config)
        if st.wfs == "shack-hartmann":
            sh = st.sh
            d[f"stage{i}"].update(nyquist=sh.nyquist, threshold=sh.threshold_e,
                                  centroid=sh.centroid)
            if sh.spatial_filter_lambda_d:      # only when set
                d[f"stage{i}"]["spatial_filter_lambda_d"] = sh.spatial_filter_lambda_d
        else:
            d[f"stage{i}"]["gap"] = st.pyramid.gap_px
            if st.pyramid.fft_px:               # only when set
                d[f"stage{i}"]["fft_px"] = st.pyramid.fft_px
    return d


def calibration_key(cfg: SystemConfig) -> str:
    return content_key(calibration_inputs(cfg), 16)


def cache_files(cfg: SystemConfig) -> dict[str, str]:
    """{key: file name in the cache folder} of the calibrations a job of ``cfg`` loads: the
    two stages, and for a fast-path CAO job its coarse stage 2."""
    out = {calibration_key(cfg): f"calib-{calibration_key(cfg)}.npz"}
    if cfg.run.fidelity == "fast" and cfg.run.stages == 2:
        k = coarse_stage2_key(cfg)
        out[k] = f"calib-{k}.npz"
    return out


def _build_wfs(cfg: SystemConfig, pupil: Pupil, i: int) -> tuple[WavefrontSensor, float]:
    st = cfg.stage(i)
    lam = BANDS_M[cfg.beam.band(i)][0]
    if st.wfs == "shack-hartmann":
        sh = st.sh
        return make_shack_hartmann(pupil, st.n_subap, lam, px_per_subap=st.detector_px
                                   // st.n_subap, nyquist=sh.nyquist,
                                   min_illumination=st.min_illumination,
                                   threshold_e=sh.threshold_e
                                   if sh.threshold_e >= 0 else None,
                                   spatial_filter_lambda_d=sh.spatial_filter_lambda_d,
                                   expected_flux=sh.centroid == "expected-flux"), lam
    # the gap is given at the full sampling: scaled on a binned pupil (the fast path)
    gap = st.pyramid.gap_px * pupil.n // cfg.telescope.pupil_px
    fft = st.pyramid.fft_px * pupil.n // cfg.telescope.pupil_px or None
    return make_pyramid(pupil, st.n_subap, lam, gap_px=gap,
                        min_illumination=st.min_illumination, fft_px=fft), lam


def interaction_matrix(wfs: WavefrontSensor, dm: DeformableMirror, commands: np.ndarray,
                       pupil: Pupil, wavelength_m: float,
                       amplitude_rad: float = PUSH_PULL_RAD) -> np.ndarray:
    """Noise-free push-pull interaction matrix of the DM ``commands`` (columns: one
    actuator vector each, e.g. the identity for a zonal matrix or KL modes of unit RMS),
    applied with ``amplitude_rad`` x lambda / 2 pi; signal per metre of command.  The DM
    surfaces are pupil-pixel vectors of ``pupil``, the sensor's own (checked)."""
    if wfs.pupil_mask.shape != pupil.mask.shape:
        raise ValueError(f"the WFS is on a {wfs.pupil_mask.shape} pupil grid, the DM on "
                         f"{pupil.mask.shape}")
    amp_m = amplitude_rad * wavelength_m / (2 * np.pi)
    # a thresholded CoG (threshold in e-) is calibrated on a bright source (threshold 1e-6 of
    # the subaperture's flux): at 1 photon a threshold of ~0.2 e- would blank every window
    t = getattr(wfs, "threshold_e", None) if getattr(wfs, "expected_flux", None) is None \
        else None
    photons = 1.0 if not t else 1e6 * t
    cols = []
    for j in range(commands.shape[1]):
        shape = dm.surface_m(commands[:, j])
        plus = wfs.measure(amp_m * shape, photons)
        minus = wfs.measure(-amp_m * shape, photons)
        cols.append((plus - minus) / (2 * amp_m))
    return np.column_stack(cols)


def reconstructor(interaction: np.ndarray, rcond: float = RECONSTRUCTOR_RCOND) -> np.ndarray:
    """Truncated-SVD least-squares reconstructor (pseudo-inverse)."""
    return np.linalg.pinv(interaction, rcond=rcond)


def compensated_reconstructor(reconstructor: np.ndarray, optical_gains: np.ndarray,
                              floor: float = COMPENSATION_FLOOR) -> np.ndarray:
    """Modal optical-gain compensation (Deo et al. 2018; engine.optical_gains estimates the
    gains): ``diag(1 / OG) R``.

    Each modal estimate is divided by its optical gain (clipped below at ``floor``), so
    that a mode seen with gain ``OG_i`` is reconstructed at its true amplitude.

    Parameters
    ----------
    reconstructor : (n_modes, n_meas) modal reconstructor.
    optical_gains : (n_modes,) optical gains.
    floor : smallest gain divided by.

    Returns
    -------
    (n_modes, n_meas) compensated reconstructor (a new array).
    """
    og = np.asarray(optical_gains, dtype=np.float64)
    if og.shape != (reconstructor.shape[0],):
        raise ValueError(f"optical_gains must have shape ({reconstructor.shape[0]},), "
                         f"got {og.shape}")
    if not np.all(np.isfinite(og)):
        raise ValueError("optical_gains must be finite")
    return reconstructor / np.maximum(og, floor)[:, None]


def _calibrate_stage(cfg: SystemConfig, i: int, pupil: Pupil, cached: dict | None,
                     arrays: dict) -> StageCalibration:
    """Stage ``i`` on ``pupil``: from the ``cached`` arrays if given, else measured (the
    module docstring's method), its arrays added to ``arrays`` for the cache."""
    st = cfg.stage(i)
    dm = make_dm(pupil, st.n_act, coupling=st.dm_coupling)
    wfs, lam = _build_wfs(cfg, pupil, i)
    if wfs.n_valid == 0:
        raise ConfigError(f"stage{i}.min_illumination: no subaperture is at least "
                          f"{st.min_illumination:g} illuminated with telescope.obstruction_m "
                          f"= {cfg.telescope.obstruction_m:g}, got {st.min_illumination:g}")
    if cached is not None:
        basis = ModalBasis(commands=cached[f"s{i}_commands"],
                           variances_rad2=cached[f"s{i}_variances"],
                           r0_m=KL_REFERENCE_R0_M, L0_m=cfg.atmosphere.L0_m)
        D = cached[f"s{i}_interaction"]
        R = cached[f"s{i}_reconstructor"]
    else:
        zonal = interaction_matrix(wfs, dm, np.eye(dm.n_valid), pupil, lam)
        seen, _ = sensed_subspace(zonal, SENSED_RCOND)
        n_sensed = seen.shape[1] - 1                 # piston is not a mode
        # every sensed mode the DM can also produce: with broad influence functions
        # (dm_coupling >= 0.3) a few sensed directions have almost no surface and fall
        # below the KL basis's geometric rank (kl_basis, at_most)
        full = kl_basis(pupil, dm, n_sensed, KL_REFERENCE_R0_M, cfg.atmosphere.L0_m,
                        subspace=seen, at_most=True)
        n_ctrl = st.n_modes
        if n_ctrl > full.n_modes:
            # more modes asked for than this WFS senses and this DM produces (a fine
            # geometry, or broad influence functions): control all there are, and say so
            n_ctrl = full.n_modes
            warnings.warn(f"stage{i}.n_modes: {st.n_modes} requested, but this WFS and DM "
                          f"(dm_coupling {st.dm_coupling:g}) have only {n_ctrl} sensed modes: "
                          f"controlling {n_ctrl}", ConfigWarning, stacklevel=2)
        D_full = interaction_matrix(wfs, dm, full.commands, pupil, lam)
        # reconstruct on every sensed mode, control the first n_ctrl (modal filtering):
        # the sensed but uncontrolled modes then do not alias into the controlled ones
        R = reconstructor(D_full)[:n_ctrl]
        D = D_full[:, :n_ctrl]
        basis = ModalBasis(commands=full.commands[:, :n_ctrl],
                           variances_rad2=full.variances_rad2[:n_ctrl],
                           r0_m=full.r0_m, L0_m=full.L0_m)
        arrays.update({f"s{i}_commands": basis.commands,
                       f"s{i}_variances": basis.variances_rad2,
                       f"s{i}_interaction": D, f"s{i}_reconstructor": R})
    return StageCalibration(dm=dm, basis=basis, wfs=wfs, interaction=D,
                            reconstructor=R, wavelength_m=lam)


def _load_cached(path: Path, use_cache: bool) -> dict | None:
    if use_cache and path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError):
            return None                       # corrupted cache: rebuild
    return None


def _save_cached(path: Path, arrays: dict) -> None:
    """Store a calibration in the cache; a full disk (or a read-only cache) only costs the
    time of building it again, so a failed write is not an error (atomic: nothing partial
    is left)."""
    try:
        atomic_write(path, lambda fh: np.savez(fh, **arrays))
    except OSError:
        pass


def coarse_stage2_key(cfg: SystemConfig) -> str:
    """Cache key of the fast path's binned-pupil stage 2 (:func:`calibrate_coarse_stage2`)."""
    d = dict(calibration_inputs(cfg), coarse_stage2_binning=cfg.fast.pyramid_binning)
    return content_key(d, 16)


def calibrate_coarse_stage2(cfg: SystemConfig, cache_dir: Path | None = None,
                            use_cache: bool = True) -> StageCalibration:
    """Stage 2 calibrated on the pupil binned by ``fast.pyramid_binning`` (the fast path,
    docs/FASTPATH.md): the same DM actuators (positions in metres), WFS, KL method and
    reconstructor, sampled on ``pupil_px / b`` pixels; cached like :func:`calibrate`."""
    tel = cfg.telescope
    b = cfg.fast.pyramid_binning
    pupil = make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px // b)
    cache_dir = cache_root(cache_dir)
    path = cache_dir / cache_files(cfg)[coarse_stage2_key(cfg)]
    cached = _load_cached(path, use_cache)
    arrays: dict = {}
    stage = _calibrate_stage(cfg, 2, pupil, cached, arrays)
    if cached is None and use_cache:
        arrays["inputs_json"] = np.array(json.dumps(
            dict(calibration_inputs(cfg), coarse_stage2_binning=b), sort_keys=True))
        _save_cached(path, arrays)
    return stage


def calibrate(cfg: SystemConfig, cache_dir: Path | None = None,
              use_cache: bool = True) -> Calibration:
    """Calibrate both stages for ``cfg``, loading from / saving to the cache."""
    t0 = time.perf_counter()
    tel = cfg.telescope
    pupil = make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px)
    key = calibration_key(cfg)
    cache_dir = cache_root(cache_dir)
    path = cache_dir / cache_files(cfg)[key]
    cached = _load_cached(path, use_cache)
    stages = []
    arrays = {}
    for i in (1, 2):
        stages.append(_calibrate_stage(cfg, i, pupil, cached, arrays))
    if cached is None and use_cache:
        arrays["inputs_json"] = np.array(json.dumps(calibration_inputs(cfg), sort_keys=True))
        _save_cached(path, arrays)
    return Calibration(pupil=pupil, stage1=stages[0], stage2=stages[1], key=key,
                       loaded_from_cache=cached is not None,
                       wall_s=time.perf_counter() - t0)
