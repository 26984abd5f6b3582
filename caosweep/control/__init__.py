"""Control of the two AO stages: integrators with frame delays and the paper's Sec. 2
scalar modal control analysis.

:mod:`caosweep.control.base`, :mod:`caosweep.control.integrator`
    The :class:`~caosweep.control.base.Controller` protocol and the delayed integrator
    the simulator's loops use.
:mod:`caosweep.control.transfer`
    Discrete single-rate transfer functions (integrator at F1 or F2, double integrator
    with a lead-lag term, any linear controller as a
    :class:`~caosweep.control.transfer.DiscreteController`).
:mod:`caosweep.control.loops`
    The loop parameters of the Sec. 2 analysis (the cascade's two stages, the double
    integrator) and their stability.
:mod:`caosweep.control.spectra`
    The schematic Zernike temporal PSD of Conan et al. (1995), frame averages, the
    inter-sampling variance, frequency grids and PSD integrals.
:mod:`caosweep.control.multirate`
    The multi-rate decomposition of the cascade (T1-averaged signal, inter-sampling
    signal, periodised and zero-order-held stage-1 residual; exact LPTV residual), the
    double integrator's PSDs and the Sec. 2 variances.
:mod:`caosweep.control.tuning`
    The global tuning of the gains.
:mod:`caosweep.control.timedomain`
    An independent scalar multi-rate simulation on a fine time grid (numba kernel plus
    a numpy reference) used to check the analytic spectra and variances.

**Sign convention (one for the package).**  The residual is the input plus the DM,
``residual = phi + u`` (turbulence + DM, as in the simulator, engine/loop.py); the
integrator state is ``x_k = x_{k-1} - g y_k`` with ``y_k`` the measured residual, so a
positive residual is removed by a negative command.  The transfer functions (rejection
``R = 1 / (1 + L)``, noise ``N = L / (1 + L)`` with ``L = g z^-d / (1 - z^-1)``) do not
depend on the sign; :mod:`~caosweep.control.integrator` and
:mod:`~caosweep.control.timedomain` both follow it.

The derivations are in ``docs/CONTROL.md``.

**One factory.**  :func:`make_controller` is the one place where a stage's configuration
becomes its controller (:class:`~caosweep.control.base.Controller`); the loop
(engine/stage.py) builds both stages through it.
"""

from __future__ import annotations

from caosweep.control.base import Controller
from caosweep.control.integrator import DelayedIntegrator


def make_controller(stage_cfg, n_modes: int) -> Controller:
    """The controller of one stage for ``n_modes`` modes from its configuration section
    (``stage_cfg``: a config.StageConfig, ``stage1`` or ``stage2``): today the
    :class:`~caosweep.control.integrator.DelayedIntegrator` of gain ``stage_cfg.gain`` and
    delay ``stage_cfg.delay_frames`` frames."""
    return DelayedIntegrator(n_modes, stage_cfg.gain, stage_cfg.delay_frames)
