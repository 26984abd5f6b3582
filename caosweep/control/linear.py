"""A general linear modal controller: a rational transfer function per mode, then the
stage's pure frame delay.

For each mode the controller output is ``c = -C(z) m`` with

    C(z) = B(z) / A(z),   B = b_0 + b_1 z^-1 + ...,   A = 1 + a_1 z^-1 + ...

(the package's sign convention, residual = turbulence + DM: a positive measured residual is
removed by a negative command; :mod:`caosweep.control`), and the command applied during
frame k is ``u_k = c_{k-d}`` (d = ``delay_frames``), exactly as for
:class:`~caosweep.control.integrator.DelayedIntegrator`, which is the case ``B = g``,
``A = 1 - z^-1``.  The loop transfer function is ``L = z^-d C``, the rejection
``R = A / (A + z^-d B)`` and the noise transfer ``N = z^-d B / (A + z^-d B)``: the
transfer function is a :class:`~caosweep.control.transfer.DiscreteController`
(:meth:`LinearModalController.from_transfer`), whose Sec. 2 analysis is
:mod:`caosweep.control.multirate` and :mod:`caosweep.control.margins`.

The filter runs in direct form II transposed (Oppenheim and Schafer, *Discrete-Time Signal
Processing*, Sec. 6.4), vectorised over modes: coefficient arrays have one row per mode (or
one row shared by all modes).
"""

from __future__ import annotations

import numpy as np

from caosweep.control.base import FrameDelay


def _rows(coefs, n_modes: int, name: str) -> np.ndarray:
    c = np.atleast_2d(np.asarray(coefs, dtype=np.float64))
    if c.ndim != 2 or c.shape[1] < 1 or c.shape[0] not in (1, n_modes):
        raise ValueError(f"{name}: must be (n_coefficients,) or (n_modes, n_coefficients), "
                         f"got shape {np.shape(coefs)}")
    return np.broadcast_to(c, (n_modes, c.shape[1])).copy()


class LinearModalController(FrameDelay):
    """Per-mode ``c = -(B/A) m``, applied ``delay_frames`` frames later (Controller protocol,
    :mod:`caosweep.control.base`).

    Parameters
    ----------
    n_modes : number of modes.
    b, a : numerator and denominator coefficients in powers of z^-1, shape (nb,) / (na,)
        (shared by all modes) or (n_modes, nb) / (n_modes, na); ``a[:, 0]`` must be 1.
    delay_frames : d >= 1.
    """

    @classmethod
    def from_transfer(cls, n_modes: int, controller, delay_frames: int = 2):
        """The runtime filter of the :class:`~caosweep.control.transfer.DiscreteController`
        ``controller`` (same ``C`` for every mode), normalised to ``a_0 = 1``."""
        a0 = controller.denominator[0]
        return cls(n_modes, np.asarray(controller.numerator) / a0,
                   np.asarray(controller.denominator) / a0, delay_frames)

    def __init__(self, n_modes: int, b, a, delay_frames: int = 2):
        self._init_delay(n_modes, delay_frames)
        b = _rows(b, self.n_modes, "b")
        a = _rows(a, self.n_modes, "a")
        if not np.allclose(a[:, 0], 1.0):
            raise ValueError("a: the leading denominator coefficient must be 1")
        order = max(b.shape[1], a.shape[1])
        self.b = np.zeros((self.n_modes, order))
        self.a = np.zeros((self.n_modes, order))
        self.b[:, :b.shape[1]] = b
        self.a[:, :a.shape[1]] = a
        self._s = np.zeros((self.n_modes, max(order - 1, 1)))   # DF-II-T state
        self.output = np.zeros(self.n_modes)                    # last c_k

    def filter(self, measurement: np.ndarray) -> np.ndarray:
        """One step of ``y = (B/A) m`` per mode (direct form II transposed); returns y."""
        x = np.asarray(measurement, dtype=np.float64)
        b, a, s = self.b, self.a, self._s
        order = b.shape[1]
        y = b[:, 0] * x + (s[:, 0] if order > 1 else 0.0)
        for i in range(1, order):
            nxt = s[:, i] if i < order - 1 else 0.0
            s[:, i - 1] = b[:, i] * x - a[:, i] * y + nxt
        return y

    def step(self, measurement: np.ndarray) -> np.ndarray:
        """Close the current frame with m_k; return u_{k+1}."""
        self.output = -self.filter(measurement)
        return self._delay(self.output.copy())
