"""The interface every stage controller implements (the integrator today; more in
:mod:`caosweep.control`).

A controller runs at its stage's frame rate.  At the end of frame k the loop hands it the
modal measurement ``m_k`` (n_modes,) of the residual integrated during that frame (the
package's residual convention, residual = turbulence + DM: a positive mode is removed by a
negative command) and receives the modal command for the next frame.  The pure frame delay
of the stage (``delay_frames``) is part of the controller, so for the integrator
``u_{k+1} = c_{k+1-d}`` with ``c_k = c_{k-1} - g m_k`` (docs/CONTROL.md).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Controller(Protocol):
    """One stage's modal controller (see the module docstring for the timing)."""

    n_modes: int
    delay_frames: int

    @property
    def applied(self) -> np.ndarray:
        """Command applied during the current frame, (n_modes,)."""

    def step(self, measurement: np.ndarray) -> np.ndarray:
        """Close the current frame with its modal measurement; return the command for the
        next frame, (n_modes,)."""
