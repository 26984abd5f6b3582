"""One AO stage in the loop: measure -> reconstruct -> control -> DM surface.

A :class:`Stage` holds its DM surface over the pupil pixels (``surface_m``, what the stage
adds to the wavefront it receives) and, at the end of each of its frames, measures the
residual it sees with its :class:`~caosweep.optics.wfs.WavefrontSensor`, reconstructs the
modal coefficients, steps its :class:`~caosweep.control.base.Controller` and sets the new
surface (the controller holds the frame delay).  Stage 2 (:class:`Stage`) closes a frame at
every step on the residual of that step; stage 1 (:class:`AveragingStage`) sums the
residuals of the ``frame_steps`` steps of its frame and measures their mean (a detector
integrating over T1 while the wavefront is sampled at F2; the loop's module docstring).

Before the WFS, the residual may be low-passed to the stage's DM band
(``run.anti_aliasing``: :class:`caosweep.optics.spatial_filter.PhaseLowPass`) and then
sampled onto another pupil (the fast path: ``sample`` is the binned-pupil sampling
operator, :func:`caosweep.optics.pupil.sampling_operator`).

:func:`make_stage1` and :func:`make_stage2` build the stages of a job from its
configuration and calibrations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from caosweep.config import SystemConfig
from caosweep.control import make_controller
from caosweep.control.base import Controller
from caosweep.engine.calibration import (
    Calibration,
    StageCalibration,
    compensated_reconstructor,
)
from caosweep.optics.dm import DeformableMirror
from caosweep.optics.kernels import MatVec32, add_std, add_std_accumulate
from caosweep.optics.photometry import photons_per_subap_frame
from caosweep.optics.spatial_filter import PhaseLowPass, make_phase_lowpass
from caosweep.optics.wfs import WavefrontSensor


@dataclass(frozen=True)
class DetectorNoise:
    """What a stage's WFS detector sees each frame: ``photons_per_subap`` photo-electrons
    per full subaperture, Poisson noise from ``rng`` (None: noiseless), read-out noise
    ``ron_e`` [e- RMS] and the fast path's Gaussian photon noise above
    ``gaussian_above_e`` e- (0: none)."""

    photons_per_subap: float
    rng: np.random.Generator | None
    ron_e: float
    gaussian_above_e: float


class Stage:
    """One AO stage closing a frame at every step (stage 2); see the module docstring.

    ``reconstruct``: WFS signal -> modal coefficients [m RMS] (n_modes,); ``commands``:
    modal command -> actuator commands; ``mirror`` maps those to the surface over the
    full pupil's pixels.  ``lowpass`` and ``sample`` (optional) act on the residual
    before the WFS, in that order."""

    def __init__(self, wfs: WavefrontSensor, reconstruct: Callable[[np.ndarray], np.ndarray],
                 controller: Controller, commands: Callable[[np.ndarray], np.ndarray],
                 mirror: DeformableMirror, noise: DetectorNoise,
                 lowpass: PhaseLowPass | None = None, sample=None):
        self.wfs = wfs
        self.reconstruct = reconstruct
        self.controller = controller
        self.commands = commands
        self.mirror = mirror
        self.noise = noise
        self.lowpass = lowpass
        self.sample = sample
        self.surface_m = np.zeros(mirror.influence.shape[0])

    def residual(self, incoming_m: np.ndarray, out: np.ndarray) -> float:
        """``out = incoming_m + surface_m`` (pupil pixels [m]); returns its
        piston-removed RMS [m]."""
        return add_std(incoming_m, self.surface_m, out)

    def close_frame(self, residual_m: np.ndarray) -> None:
        """End of a frame: measure ``residual_m`` (pupil pixels [m]), reconstruct, step the
        controller and set the new DM surface."""
        r = residual_m
        if self.lowpass is not None:
            r = self.lowpass.filter_pupil(r)
        if self.sample is not None:
            r = self.sample @ r
        n = self.noise
        signal = self.wfs.measure(r, n.photons_per_subap, n.rng, n.ron_e, n.gaussian_above_e)
        command = self.controller.step(self.reconstruct(signal))
        self.surface_m = self.mirror.surface_m(self.commands(command), out=self.surface_m)

    def end_step(self, k: int, residual_m: np.ndarray) -> bool:
        """After step ``k`` whose residual is ``residual_m``: close the frame (every step);
        True when a frame closed."""
        self.close_frame(residual_m)
        return True


class AveragingStage(Stage):
    """A stage whose frame lasts ``frame_steps`` steps (stage 1): its WFS measures the mean
    of the residuals of the frame's steps (module docstring)."""

    def __init__(self, *args, frame_steps: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.frame_steps = int(frame_steps)
        self._sum = np.zeros(self.surface_m.size)

    def residual(self, incoming_m: np.ndarray, out: np.ndarray) -> float:
        """As :meth:`Stage.residual`, and ``out`` added to the frame's sum."""
        return add_std_accumulate(incoming_m, self.surface_m, out, self._sum)

    def end_step(self, k: int, residual_m: np.ndarray) -> bool:
        """Close the frame if step ``k`` is its last one (measure the frame mean); True
        then."""
        n = self.frame_steps
        if k % n != n - 1:
            return False
        self.close_frame(self._sum / n)
        self._sum[:] = 0.0
        return True


def detector_noise(cfg: SystemConfig, i: int, rng: np.random.Generator) -> DetectorNoise:
    """The detector of stage ``i``: photons from the photometry, ``rng`` and the stage's
    read-out noise if ``run.noise``, the fast path's Gaussian photon noise."""
    noise = cfg.run.noise
    return DetectorNoise(
        photons_per_subap=photons_per_subap_frame(cfg, i), rng=rng if noise else None,
        ron_e=cfg.stage(i).ron_e if noise else 0.0,
        gaussian_above_e=cfg.fast.gaussian_photon_noise_above_e
        if cfg.run.fidelity == "fast" else 0.0)


def _lowpass(cfg: SystemConfig, cal: Calibration, i: int) -> PhaseLowPass | None:
    """``run.anti_aliasing``: the full pupil low-passed to the band of DM ``i``."""
    if not cfg.run.anti_aliasing:
        return None
    pupil = cal.pupil
    return make_phase_lowpass(pupil.mask, pupil.pixel_m,
                              cfg.telescope.diameter_m / (cfg.stage(i).n_act - 1))


def make_stage1(cfg: SystemConfig, cal: Calibration, rng: np.random.Generator
                ) -> AveragingStage:
    """Stage 1 of a job: SH, reconstructor, controller (:func:`make_controller`) and DM1 of
    ``cal``, frames of ``cfg.rate_ratio`` steps."""
    s1 = cal.stage1
    return AveragingStage(s1.wfs, s1.reconstruct,
                          make_controller(cfg, 1, s1.basis.n_modes), s1.commands, s1.dm,
                          detector_noise(cfg, 1, rng), lowpass=_lowpass(cfg, cal, 1),
                          frame_steps=cfg.rate_ratio)


def make_stage2(cfg: SystemConfig, cal: Calibration, rng: np.random.Generator,
                coarse: tuple[StageCalibration, object] | None = None,
                optical_gains: np.ndarray | None = None) -> Stage:
    """Stage 2 of a job.  ``coarse`` (the fast path): the binned-pupil calibration and the
    sampling operator onto its pupil (the WFS, reconstructor and modal commands are the
    coarse calibration's, the surface is DM2's on the full pupil).  ``optical_gains``
    (n_modes,): the reconstructor is ``diag(1 / OG) R`` (Deo et al. 2018,
    :func:`caosweep.engine.calibration.compensated_reconstructor`) on the physical
    path only: the configuration refuses ``stage2.optical_gain_compensation`` with the fast
    path (in ``SystemConfig.__post_init__``), and so does this function."""
    mirror = cal.stage2.dm                       # DM2 on the full pupil (both paths)
    s2, sample = (cal.stage2, None) if coarse is None else coarse
    if mirror.n_valid != s2.dm.n_valid:
        raise RuntimeError("fast path: the binned-pupil DM2 has a different set of "
                           "valid actuators")
    if optical_gains is not None and coarse is not None:
        raise ValueError("optical-gain compensation is not available on the fast path")
    reconstruct = s2.reconstruct
    if optical_gains is not None:
        reconstruct = MatVec32(compensated_reconstructor(s2.reconstructor, optical_gains))
    return Stage(s2.wfs, reconstruct, make_controller(cfg, 2, s2.basis.n_modes),
                 s2.commands, mirror, detector_noise(cfg, 2, rng),
                 lowpass=_lowpass(cfg, cal, 2), sample=sample)
