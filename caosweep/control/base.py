"""The interface every stage controller implements (the integrator today; more in
:mod:`caosweep.control`).

A controller runs at its stage's frame rate.  At the end of frame k the loop hands it the
modal measurement ``m_k`` (n_modes,) of the residual integrated during that frame (the
package's residual convention, residual = turbulence + DM: a positive mode is removed by a
negative command) and receives the modal command for the next frame.  The pure frame delay
of the stage (``delay_frames``) is part of the controller, so for the integrator
``u_{k+1} = c_{k+1-d}`` with ``c_k = c_{k-1} - g m_k`` (docs/CONTROL.md).
:class:`FrameDelay` is that delay line, shared by the runtime controllers (integrator,
linear, predictive).
"""

from __future__ import annotations

from collections import deque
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


class FrameDelay:
    """The pure frame delay every runtime stage controller ends with: the command ``c_k``
    computed at the end of frame k is applied during frame k + d and held
    (``u_{k+1} = c_{k+1-d}``, module docstring).  A controller calls :meth:`_init_delay`
    in its constructor and returns :meth:`_delay` of ``c_k`` from its ``step``."""

    def _init_delay(self, n_modes: int, delay_frames: int) -> None:
        if delay_frames < 1:
            raise ValueError("delay_frames: must be >= 1")
        self.n_modes = int(n_modes)
        self.delay_frames = int(delay_frames)
        # commands for the next delay_frames frames, oldest first
        self._pipeline = deque([np.zeros(self.n_modes) for _ in range(self.delay_frames)])

    @property
    def applied(self) -> np.ndarray:
        """Command u_k applied during the current frame."""
        return self._pipeline[0]

    def _delay(self, command: np.ndarray) -> np.ndarray:
        """Queue ``c_k``; return the command of the next frame, u_{k+1}."""
        self._pipeline.popleft()
        self._pipeline.append(command)
        return self._pipeline[0]


class TrainThenFreeze(FrameDelay):
    """The training phase shared by the identified stage-2 controllers (``predictive``,
    ``lqg``, issue 22): an integrator of gain ``gain`` runs the loop while the
    pseudo-open-loop (POL) data of frames [train_start, train_start + train_frames) are
    recorded; at the last of them the subclass's ``_identify`` freezes its law.  A subclass
    calls :meth:`_init_training` in its constructor and :meth:`_training_step` from its
    ``step`` until it is frozen."""

    def _init_training(self, gain: float, train_start_frames: int, train_frames: int) -> None:
        self.gain = float(gain)
        self.train_start = int(train_start_frames)
        self.train_frames = int(train_frames)
        self.state = np.zeros(self.n_modes)
        self.frame = 0
        self._train = np.zeros((self.n_modes, self.train_frames))

    def _identify(self) -> None:
        raise NotImplementedError

    def _training_step(self, measurement: np.ndarray, pol: np.ndarray) -> np.ndarray:
        """Record ``pol`` if frame k is in the segment; return the integrator's c_k."""
        i = self.frame - self.train_start
        if 0 <= i < self.train_frames:
            self._train[:, i] = pol
        self.state = self.state - self.gain * measurement
        cmd = self.state.copy()
        if i == self.train_frames - 1:
            self._identify()
        return cmd
