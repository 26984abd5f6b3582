"""Integrator controller with a pure frame delay, as run by each AO stage.

Timing (the paper's "standard two-frame delay", Sec. 2.1; written out in
docs/ARCHITECTURE.md): frames are numbered k = 0, 1, ...  The WFS integrates the residual
during frame k and gives the modal measurement ``m_k``.  The controller state is

    c_k = c_{k-1} - g * m_k                        (integrator, c_{-1} = 0)

and the command applied to the DM during frame k is ``u_k = c_{k-d}`` with d the delay in
frames (d = 2: a measurement taken during frame k acts on the wavefront from frame k+2 on; the
DM holds each command for a whole frame).  In z-transform terms the loop transfer function is
``g z^-d / (1 - z^-1)`` and the rejection ``(1 - z^-1) / (1 - z^-1 + g z^-d)``; with d = 2 the
loop is stable for 0 < g < 1 (poles of z^2 - z + g).
"""

from __future__ import annotations

import numpy as np

from caosweep.control.base import FrameDelay


class DelayedIntegrator(FrameDelay):
    """Modal integrator ``c <- c - g m`` whose output is delayed by ``delay_frames``.

    The residual convention is ``residual = turbulence + DM`` (the package's one sign
    convention, :mod:`caosweep.control`): a positive measured mode is removed by a
    negative command.
    """

    def __init__(self, n_modes: int, gain: float, delay_frames: int = 2):
        self._init_delay(n_modes, delay_frames)
        self.gain = float(gain)
        self.state = np.zeros(n_modes)

    def step(self, measurement: np.ndarray) -> np.ndarray:
        """Close the current frame with its measurement m_k; return the command for the
        next frame, u_{k+1}."""
        self.state = self.state - self.gain * measurement
        return self._delay(self.state.copy())
