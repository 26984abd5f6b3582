"""The loops of the paper's Sec. 2 analysis: the two integrator loops of the CAO
(:class:`CascadeParams`, optionally with any linear :class:`~caosweep.control.transfer.
DiscreteController` in place of an integrator) and the single-stage double integrator at F2
(:class:`DoubleIntegratorParams`), validated on construction (one-line ConfigError), with
their stability tests.

One modal coefficient phi(t) (arbitrary units) enters stage 1 (frame T1 = 1/F1); the
stage-1 residual enters stage 2 (frame T2 = 1/F2 = T1/n, n integer).  Each stage is the
loop of :mod:`caosweep.control.transfer`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from caosweep.config import ConfigError
from caosweep.control.transfer import (
    DiscreteController,
    double_integrator_characteristic_polynomial,
    integrator_characteristic_polynomial,
    integrator_ntf,
    integrator_rtf,
    spectral_radius,
)


def require_number(name: str, value, *, ge=None, gt=None, lt=None, integer=False) -> None:
    """One-line ConfigError naming ``name`` unless ``value`` is a finite number in range."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{name}: must be a number, got {value!r}")
    if not np.isfinite(value):
        raise ConfigError(f"{name}: must be finite, got {value!r}")
    if integer and int(value) != value:
        raise ConfigError(f"{name}: must be an integer, got {value!r}")
    if ge is not None and value < ge:
        raise ConfigError(f"{name}: must be >= {ge}, got {value:g}")
    if gt is not None and value <= gt:
        raise ConfigError(f"{name}: must be > {gt}, got {value:g}")
    if lt is not None and value >= lt:
        raise ConfigError(f"{name}: must be < {lt}, got {value:g}")


@dataclass(frozen=True)
class CascadeParams:
    """The two loops of the CAO (paper, Sec. 2.1): integrators by default.

    Attributes
    ----------
    f1_hz, f2_hz : frame rates of stage 1 and stage 2 [Hz]; F2 / F1 must be an integer.
    gain1, gain2 : integrator gains (dimensionless).
    delay_frames : d, frames between the end of a WFS integration and the frame from
        which its command is applied (same for both stages; 2 = the paper's).
    noise_var1, noise_var2 : white measurement-noise variance per frame of each WFS
        [arb^2], at that stage's own rate.
    controller1, controller2 : optional :class:`~caosweep.control.transfer.
        DiscreteController` (``C(z) = B(z^-1) / A(z^-1)`` at that stage's rate) used in
        place of the integrator of gain ``gain1`` / ``gain2`` in every transfer function
        (:meth:`rejection`, :meth:`noise_transfer`, :func:`cascade_is_stable`); None (the
        default) is the integrator.  The delay d is kept apart: ``L = C z^-d``.
    """

    f1_hz: float = 1000.0
    f2_hz: float = 4000.0
    gain1: float = 0.5
    gain2: float = 0.5
    delay_frames: int = 2
    noise_var1: float = 0.0
    noise_var2: float = 0.0
    controller1: DiscreteController | None = None
    controller2: DiscreteController | None = None

    def __post_init__(self):
        require_number("f1_hz", self.f1_hz, gt=0)
        require_number("f2_hz", self.f2_hz, gt=0)
        ratio = self.f2_hz / self.f1_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(f"f2_hz: must be an integer multiple of f1_hz = {self.f1_hz:g}, "
                              f"got {self.f2_hz:g}")
        require_number("gain1", self.gain1, ge=0)
        require_number("gain2", self.gain2, ge=0)
        require_number("delay_frames", self.delay_frames, ge=1, integer=True)
        require_number("noise_var1", self.noise_var1, ge=0)
        require_number("noise_var2", self.noise_var2, ge=0)
        for name in ("controller1", "controller2"):
            c = getattr(self, name)
            if c is not None and not isinstance(c, DiscreteController):
                raise ConfigError(f"{name}: must be a DiscreteController or None, got {c!r}")

    @property
    def ratio(self) -> int:
        """n = F2 / F1, stage-2 frames per stage-1 frame."""
        return round(self.f2_hz / self.f1_hz)

    @property
    def t1_s(self) -> float:
        return 1.0 / self.f1_hz

    @property
    def t2_s(self) -> float:
        return 1.0 / self.f2_hz

    def _stage(self, stage: int) -> tuple[float, float, DiscreteController | None]:
        if stage == 1:
            return self.f1_hz, self.gain1, self.controller1
        if stage == 2:
            return self.f2_hz, self.gain2, self.controller2
        raise ValueError(f"stage: must be 1 or 2, got {stage!r}")

    def rejection(self, stage: int, f_hz) -> np.ndarray:
        """Rejection ``R = 1 / (1 + L)`` of stage 1 or 2 at its own rate: the integrator's
        :func:`~caosweep.control.transfer.integrator_rtf`, or the stage's controller's
        :meth:`~caosweep.control.transfer.DiscreteController.rtf`."""
        rate, gain, c = self._stage(stage)
        if c is None:
            return integrator_rtf(f_hz, rate, gain, self.delay_frames)
        return c.rtf(f_hz, rate, self.delay_frames)

    def noise_transfer(self, stage: int, f_hz) -> np.ndarray:
        """Noise transfer ``N = L / (1 + L) = 1 - R`` of stage 1 or 2 at its own rate
        (integrator or the stage's controller, as :meth:`rejection`)."""
        rate, gain, c = self._stage(stage)
        if c is None:
            return integrator_ntf(f_hz, rate, gain, self.delay_frames)
        return c.ntf(f_hz, rate, self.delay_frames)


@dataclass(frozen=True)
class DoubleIntegratorParams:
    """Single-stage double integrator at F2 with a lead-lag term (paper, Sec. 2.2).

    Controller ``C(z) = g (1 + alpha (1 - z^-1)) / (1 - z^-1)^2`` with the same frame
    delay d as the integrators; noise of variance ``noise_var`` per frame at F2.
    """

    rate_hz: float = 4000.0
    gain: float = 0.0625
    alpha: float = 4.0
    delay_frames: int = 2
    noise_var: float = 0.0

    def __post_init__(self):
        require_number("rate_hz", self.rate_hz, gt=0)
        require_number("gain", self.gain, ge=0)
        require_number("alpha", self.alpha, ge=0)
        require_number("delay_frames", self.delay_frames, ge=1, integer=True)
        require_number("noise_var", self.noise_var, ge=0)


def matched_double_integrator_gain(params: CascadeParams) -> float:
    """Gain of the double integrator at F2 with the CAO's low-frequency rejection.

    For f -> 0, ``R1 R2 ~ (i 2 pi f)^2 / (g1 F1 g2 F2)`` and the double integrator's
    ``R ~ (i 2 pi f)^2 / (g F2^2)``; equal asymptotes give ``g = g1 g2 F1 / F2``
    (0.0625 for the paper's g1 = g2 = 0.5, F2 = 4 F1).

    Parameters
    ----------
    params : the CAO loops.

    Returns
    -------
    float : the double-integrator gain g (dimensionless).
    """
    return params.gain1 * params.gain2 * params.f1_hz / params.f2_hz


def cascade_is_stable(params: CascadeParams) -> bool:
    """Both loops stable (the stage-2 loop does not feed stage 1, paper Sec. 2.1).

    g = 0 (loop open, R = 1) counts as stable: its pole at z = 1 is cancelled by the zero
    of R and never excited.  A stage with a controller is stable when every root of its
    :meth:`~caosweep.control.transfer.DiscreteController.characteristic_polynomial` lies
    inside the unit circle.
    """
    for g, c in ((params.gain1, params.controller1), (params.gain2, params.controller2)):
        poly = (integrator_characteristic_polynomial(g, params.delay_frames) if c is None
                else c.characteristic_polynomial(params.delay_frames))
        if not ((c is None and g == 0) or spectral_radius(poly) < 1):
            return False
    return True


def double_integrator_is_stable(params: DoubleIntegratorParams) -> bool:
    """All closed-loop poles of the double integrator inside the unit circle."""
    poly = double_integrator_characteristic_polynomial(params.gain, params.alpha,
                                                       params.delay_frames)
    return spectral_radius(poly) < 1.0
