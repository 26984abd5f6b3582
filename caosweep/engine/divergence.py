"""The divergence test of one job, at the end of every stage-1 frame (docs/ARCHITECTURE.md
"Loop timing"): a residual that is not finite, far above the turbulence
(``DIVERGENCE_BLOWUP``), or no better than the turbulence over the last
``DIVERGENCE_WINDOW_FRAMES`` frames (``run.divergence_factor``: an unstable integrator
saturates the WFS and limit-cycles at about the turbulence level instead of growing)."""

from __future__ import annotations

import numpy as np

#: Minimum number of stage-1 frames before the divergence tests apply.
DIVERGENCE_MIN_FRAMES = 20
#: Window [stage-1 frames] of the "no correction" test.
DIVERGENCE_WINDOW_FRAMES = 20
#: A residual above this multiple of the turbulence RMS is a numerical blow-up.
DIVERGENCE_BLOWUP = 3.0


class DivergenceMonitor:
    """Watches the WFE series of one job; :meth:`check` at the end of each stage-1 frame.

    ``frame_steps``: steps per stage-1 frame; ``step_s``: the step [s]; ``factor``: the
    "no correction" threshold (``run.divergence_factor``); ``turbulence``: False for the
    null runs (no turbulence: only the finiteness test).  After a failed check,
    ``status`` is "diverged", ``message`` says why and when, ``diverged_at_s`` is the
    time [s] and ``steps_done`` the steps run; before, ``status`` is "ok"."""

    def __init__(self, frame_steps: int, step_s: float, factor: float, turbulence: bool):
        self.frame_steps = int(frame_steps)
        self.step_s = float(step_s)
        self.factor = float(factor)
        self.turbulence = bool(turbulence)
        self.status, self.message = "ok", ""
        self.diverged_at_s: float | None = None
        self.steps_done: int | None = None
        self._turb_var_sum = 0.0

    def check(self, k: int, wfe_turb: np.ndarray, wfe_1: np.ndarray,
              wfe_2: np.ndarray | None) -> bool:
        """The tests at the end of the stage-1 frame closing at step ``k``, on the
        per-step WFE series [m] of the turbulence, stage 1 and stage 2 (None: stage 1
        alone).  False (and the status set) if the job diverged."""
        n_sub = self.frame_steps
        frame = k // n_sub
        self._turb_var_sum += wfe_turb[k] ** 2
        worst = max(wfe_1[k], wfe_2[k] if wfe_2 is not None else 0.0)
        reason = ""
        if not np.isfinite(worst):
            reason = "residual is not finite"
        elif frame >= DIVERGENCE_MIN_FRAMES and self.turbulence:
            turb_rms = np.sqrt(self._turb_var_sum / (frame + 1))
            w0 = k + 1 - DIVERGENCE_WINDOW_FRAMES * n_sub
            win_res = max(np.sqrt(np.mean(wfe_1[w0:k + 1] ** 2)),
                          np.sqrt(np.mean(wfe_2[w0:k + 1] ** 2))
                          if wfe_2 is not None else 0.0)
            win_turb = np.sqrt(np.mean(wfe_turb[w0:k + 1] ** 2))
            factor = self.factor
            if worst > DIVERGENCE_BLOWUP * turb_rms:
                reason = (f"residual {worst * 1e9:.0f} nm RMS exceeded {DIVERGENCE_BLOWUP:g} x "
                          f"the turbulence")
            elif win_res > factor * win_turb:
                reason = (f"no correction: residual {win_res * 1e9:.0f} nm RMS over the last "
                          f"{DIVERGENCE_WINDOW_FRAMES} stage-1 frames >= "
                          f"{factor:g} x the turbulence "
                          f"({win_turb * 1e9:.0f} nm)")
        if reason:
            self.status = "diverged"
            self.diverged_at_s = (k + 1) * self.step_s
            self.message = f"{reason} at t = {self.diverged_at_s:.4f} s"
            self.steps_done = k + 1
            return False
        return True
