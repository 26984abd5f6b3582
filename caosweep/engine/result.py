"""The plain result of one job (no file I/O here: store/ writes it, cli/ prints it), the
per-step WFE series it is made from, and :func:`job_result`, its assembly at the end of
the loop."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from caosweep.optics.photometry import photons_per_subap_frame


@dataclass
class JobResult:
    """Outcome of one closed-loop run.

    WFE values are piston-removed RMS over the pupil [nm], the square root of the
    time-averaged variance after the burn-in.  ``wfe_nm`` is after the last active stage.
    Contrast is the raw contrast of the long-exposure perfect-coronagraph image: standard
    deviation in thin annuli (``contrast``) and mean (``contrast_mean``) divided by the peak of
    the long-exposure non-coronagraphic PSF, against ``separation_lambda_d``.
    ``status`` is "ok", "diverged" (``diverged_at_s`` set) or "failed" (set by the sweep).
    """

    status: str
    message: str
    diverged_at_s: float | None
    stages: int
    seed: int
    wfe_turbulence_nm: float
    wfe_stage1_nm: float
    wfe_stage2_nm: float
    wfe_nm: float
    stage1_photons_per_subap_frame: float
    stage2_photons_per_subap_frame: float
    gain1: float
    gain2: float
    separation_lambda_d: np.ndarray
    contrast: np.ndarray | None
    contrast_mean: np.ndarray | None
    contrast_40mas: float
    annulus_mean_contrast: dict = field(default_factory=dict)
    psf: np.ndarray | None = None
    coronagraphic_psf: np.ndarray | None = None
    strehl: float = float("nan")
    lambda_over_d_mas: float = float("nan")
    n_psf: int = 0
    stage1_frames: int = 0
    wfe_series_nm: np.ndarray | None = None   # (stage1_frames, 3): turbulence, stage 1, stage 2
    wfe_step_series_nm: np.ndarray | None = None  # (steps, 3) when requested
    optical_gain_compensation: bool = False   # stage-2 reconstructor diag(1/OG) R used
    stage2_optical_gains: np.ndarray | None = None  # (n_modes,) the OG used, if so
    # statistical errors (engine.stats: jackknife over n_segments segments of segment_s)
    wfe_nm_stderr: float = float("nan")          # standard error of wfe_nm [nm]
    contrast_stderr: np.ndarray | None = None    # standard error of contrast, same shape
    contrast_40mas_stderr: float = float("nan")  # standard error of contrast_40mas
    segment_s: float = float("nan")
    n_segments: int = 0
    calibration_key: str = ""
    calibration_wall_s: float = 0.0
    loop_wall_s: float = 0.0
    wall_s: float = 0.0

    def summary(self) -> dict:
        """JSON-ready dict of the scalar results and the contrast curve (no images)."""
        def f(x):
            return None if x is None or (isinstance(x, float) and math.isnan(x)) else x

        sep = self.separation_lambda_d
        return {
            "status": self.status, "message": self.message,
            "diverged_at_s": self.diverged_at_s, "stages": self.stages, "seed": self.seed,
            "wfe_nm": f(self.wfe_nm), "wfe_stage1_nm": f(self.wfe_stage1_nm),
            "wfe_stage2_nm": f(self.wfe_stage2_nm),
            "wfe_turbulence_nm": f(self.wfe_turbulence_nm),
            "stage1_photons_per_subap_frame": self.stage1_photons_per_subap_frame,
            "stage2_photons_per_subap_frame": self.stage2_photons_per_subap_frame,
            "gain1": self.gain1, "gain2": self.gain2,
            "separation_lambda_d": [float(v) for v in sep],
            "separation_mas": [float(v * self.lambda_over_d_mas) for v in sep],
            "contrast": [] if self.contrast is None else [float(v) for v in self.contrast],
            "contrast_mean": [] if self.contrast_mean is None
            else [float(v) for v in self.contrast_mean],
            "contrast_40mas": f(self.contrast_40mas),
            "wfe_nm_stderr": f(self.wfe_nm_stderr),
            "contrast_40mas_stderr": f(self.contrast_40mas_stderr),
            "contrast_stderr": [] if self.contrast_stderr is None
            else [float(v) for v in self.contrast_stderr],
            "segment_s": f(self.segment_s), "n_segments": self.n_segments,
            "annulus_mean_contrast": self.annulus_mean_contrast,
            "strehl": f(self.strehl), "n_psf": self.n_psf,
            "stage1_frames": self.stage1_frames,
            "optical_gain_compensation": self.optical_gain_compensation,
            "stage2_optical_gain_mean": None if self.stage2_optical_gains is None
            else float(np.mean(self.stage2_optical_gains)),
            "calibration_key": self.calibration_key,
            "calibration_wall_s": self.calibration_wall_s,
            "loop_wall_s": self.loop_wall_s, "wall_s": self.wall_s,
        }


@dataclass
class WfeSeries:
    """Per-step piston-removed RMS [m] of the stage-1 and stage-2 residuals of one job
    (stage 2: NaN when not run; the turbulence's is the batch's) and ``done``, the steps
    run (fewer than the series' length if the job stopped)."""

    stage1: np.ndarray
    stage2: np.ndarray
    done: int

    @classmethod
    def empty(cls, n_steps: int) -> WfeSeries:
        return cls(np.zeros(n_steps), np.full(n_steps, np.nan), n_steps)


def job_result(cfg, series: WfeSeries, wfe_turbulence_m: np.ndarray, burn_steps: int,
               monitor, science, *, keep_step_series: bool, optical_gains, calibration_key:
               str, calibration_wall_s: float, loop_wall_s: float, wall_s: float
               ) -> JobResult:
    """Assemble the :class:`JobResult` of a job of ``cfg`` (a SystemConfig): WFE means over
    the steps after the burn-in (at least the last one), the status of the ``monitor``
    (engine.divergence.DivergenceMonitor), the science metrics of ``science``
    (engine.long_exposure.ScienceAccumulator.summary) with their statistical errors
    (``ScienceAccumulator.errors``), the per-frame WFE series [nm] and,
    if ``keep_step_series``, the per-step one; ``optical_gains``: those the stage-2
    reconstructor was compensated by, or None."""
    run, n_sub = cfg.run, cfg.rate_ratio
    two = run.stages == 2
    done = series.done
    wfe_turb, wfe_1, wfe_2 = wfe_turbulence_m, series.stage1, series.stage2
    sl = slice(min(burn_steps, max(done - 1, 0)), done)

    def rms_nm(values):
        v = values[sl]
        return float(np.sqrt(np.mean(v ** 2)) * 1e9) if v.size else float("nan")

    wfe_t, wfe_s1 = rms_nm(wfe_turb), rms_nm(wfe_1)
    wfe_s2 = rms_nm(wfe_2) if two else float("nan")
    frames_done = done // n_sub
    steps = np.column_stack([wfe_turb[:done], wfe_1[:done], wfe_2[:done]])
    return JobResult(
        status=monitor.status, message=monitor.message, diverged_at_s=monitor.diverged_at_s,
        stages=run.stages, seed=run.seed,
        wfe_turbulence_nm=wfe_t, wfe_stage1_nm=wfe_s1, wfe_stage2_nm=wfe_s2,
        wfe_nm=wfe_s2 if two else wfe_s1,
        stage1_photons_per_subap_frame=photons_per_subap_frame(cfg, 1),
        stage2_photons_per_subap_frame=photons_per_subap_frame(cfg, 2),
        gain1=cfg.stage1.gain, gain2=cfg.stage2.gain,
        **science.summary(cfg.science, monitor.status == "ok"),
        **science.errors((wfe_2 if two else wfe_1)[sl], monitor.status == "ok"),
        stage1_frames=frames_done,
        wfe_series_nm=steps[:frames_done * n_sub].reshape(frames_done, n_sub, 3)
        .mean(axis=1) * 1e9 if frames_done else np.zeros((0, 3)),
        wfe_step_series_nm=steps * 1e9 if keep_step_series else None,
        optical_gain_compensation=optical_gains is not None,
        stage2_optical_gains=optical_gains,
        calibration_key=calibration_key, calibration_wall_s=calibration_wall_s,
        loop_wall_s=loop_wall_s, wall_s=wall_s)
