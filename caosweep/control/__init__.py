"""Control of the two AO stages: integrators with frame delays and the paper's Sec. 2
scalar modal control analysis.

:mod:`caosweep.control.base`, :mod:`caosweep.control.integrator`
    The :class:`~caosweep.control.base.Controller` protocol and the delayed integrator
    the simulator's loops use.
:mod:`caosweep.control.transfer`
    Discrete single-rate transfer functions (integrator at F1 or F2, double integrator
    with a lead-lag term) and the one type of a linear stage controller,
    :class:`~caosweep.control.transfer.DiscreteController` ``C = B / A``, with the
    spectral radius of a characteristic polynomial.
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
:mod:`caosweep.control.margins`
    Gain, phase and modulus margins of one stage's loop with a DiscreteController.
:mod:`caosweep.control.designs`
    The stage-2 controllers by name as DiscreteControllers and their Sec. 2 report
    (``cao-sweep analyze --controller``): the cascade with ``CascadeParams.controller2``
    through :mod:`~caosweep.control.multirate`, and the margins.
:mod:`caosweep.control.tuning`
    The global tuning of the gains.
:mod:`caosweep.control.timedomain`
    An independent scalar multi-rate simulation on a fine time grid (numba kernel of the
    integrators, a numpy reference, and a loop of the runtime controllers for a stage-2
    DiscreteController) used to check the analytic spectra and variances.

**Sign convention (one for the package).**  The residual is the input plus the DM,
``residual = phi + u`` (turbulence + DM, as in the simulator, engine/loop.py); the
integrator state is ``x_k = x_{k-1} - g y_k`` with ``y_k`` the measured residual, so a
positive residual is removed by a negative command.  The transfer functions (rejection
``R = 1 / (1 + L)``, noise ``N = L / (1 + L)`` with ``L = g z^-d / (1 - z^-1)``) do not
depend on the sign; :mod:`~caosweep.control.integrator` and
:mod:`~caosweep.control.timedomain` both follow it.

**Stage controllers** (Controller protocol, :mod:`~caosweep.control.base`), built by
:func:`make_controller` from ``stageN.controller``: "integrator"
(:class:`~caosweep.control.integrator.DelayedIntegrator`, the paper's), and for stage 2
"integrator_notch" (:mod:`~caosweep.control.notch`, run by the general
:mod:`~caosweep.control.linear` controller), "predictive"
(:mod:`~caosweep.control.predictive`) and "lqg" (:mod:`~caosweep.control.lqg`); each
design is a
:class:`~caosweep.control.transfer.DiscreteController` whose Sec. 2 analysis with margins
is :mod:`~caosweep.control.designs` (docs/CONTROLLERS.md).

The derivations are in ``docs/CONTROL.md``.

**One factory.**  :func:`make_controller` is the one place where a stage's configuration
becomes its controller (:class:`~caosweep.control.base.Controller`); the loop
(engine/stage.py) builds both stages through it.
"""

from __future__ import annotations

from caosweep.control.base import Controller


def make_controller(cfg, stage: int, n_modes: int) -> Controller:
    """The controller of AO stage ``stage`` (1 or 2) of the SystemConfig ``cfg`` for
    ``n_modes`` modes, as selected by ``stage<stage>.controller`` (validated by the config):
    the one place where a stage's configuration becomes its
    :class:`~caosweep.control.base.Controller`.

    "integrator" returns exactly the :class:`~caosweep.control.integrator.DelayedIntegrator`
    the loop has always used (bit for bit).  The frame counts of the predictor's (and the
    LQG's) training
    segment are its times [s] times the stage rate, rounded.
    """
    from caosweep.control.integrator import DelayedIntegrator

    st = cfg.stage(stage)
    if st.controller == "integrator":
        return DelayedIntegrator(n_modes, st.gain, st.delay_frames)
    if st.controller == "integrator_notch":
        from caosweep.control.notch import make_notch_integrator
        return make_notch_integrator(n_modes, st.gain, st.notch_gain, st.notch_radius,
                                     cfg.stage1.rate_hz, cfg.stage2.rate_hz, st.delay_frames)
    # the training segment of the identified controllers, in frames of this stage
    train = (int(round(st.predictor_train_start_s * st.rate_hz)),
             int(round(st.predictor_train_s * st.rate_hz)))
    if st.controller == "predictive":
        from caosweep.control.predictive import PredictiveController
        return PredictiveController(n_modes, st.gain, st.predictor_order, *train,
                                    st.delay_frames)
    if st.controller == "lqg":
        from caosweep.control.lqg import LQGController
        return LQGController(n_modes, st.gain, st.lqg_ar_order, *train, st.delay_frames,
                             kappa_min=st.lqg_min_optical_gain)
    raise ValueError(f"stage{stage}.controller: unknown controller {st.controller!r}")
