"""Global tuning of the Sec. 2 loops (paper, Sec. 2.2): the integrator gains (g1, g2) of the
CAO and the gain and lead-lag alpha of the double integrator, for minimum residual
variance (coarse grid over the stable range, then bounded Nelder-Mead).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import optimize

from caosweep.config import ConfigError
from caosweep.control.loops import (
    CascadeParams,
    DoubleIntegratorParams,
    double_integrator_is_stable,
)
from caosweep.control.multirate import (
    cascade_residual_variance,
    double_integrator_residual_parts,
    double_integrator_residual_variance,
    exact_residual_parts,
    gain_free_spectra,
)
from caosweep.control.spectra import default_grid, frame_averaged_psd, integrate_psd
from caosweep.control.transfer import integrator_max_stable_gain


@dataclass(frozen=True)
class TuningResult:
    """Outcome of a global gain tuning: the best parameters, their residual variance
    [arb^2] on the full analysis grid, and the number of objective evaluations."""

    params: object
    variance: float
    evaluations: int


def _tune(objective, grid_axes, bounds) -> tuple[np.ndarray, int]:
    """Coarse grid search then bounded Nelder-Mead from the best grid point."""
    mesh = np.stack(np.meshgrid(*grid_axes, indexing="ij"), -1).reshape(-1, len(grid_axes))
    vals = np.array([objective(x) for x in mesh])
    x0 = mesh[int(np.argmin(vals))]
    res = optimize.minimize(objective, x0, method="Nelder-Mead", bounds=bounds,
                            options={"xatol": 1e-5, "fatol": 1e-15, "maxiter": 400})
    x = res.x if res.fun <= vals.min() else x0
    return np.asarray(x, dtype=float), len(mesh) + int(res.nfev)


#: Grid density used inside the tuning loops (the result is re-evaluated on the full grid).
TUNING_POINTS_PER_SIDE = 600


def tune_cascade_gains(params: CascadeParams, psd) -> TuningResult:
    """Gains (g1, g2) minimising the exact residual variance after stage 2.

    Global tuning as in the paper (Sec. 2.2): a 13 x 13 grid over the stable range
    0 < g < g_max(d), then bounded Nelder-Mead.  Noise variances and delay are kept.
    Integrators only: ``params`` with a controller1 / controller2 is a ConfigError.
    """
    if params.controller1 is not None or params.controller2 is not None:
        raise ConfigError("tune_cascade_gains: tunes the integrator gains; the loops given "
                          "have a controller1 / controller2")
    f = default_grid(params.f1_hz, params.f2_hz, psd, TUNING_POINTS_PER_SIDE)
    sp = gain_free_spectra(f, params, psd)
    gmax = integrator_max_stable_gain(params.delay_frames)

    def objective(x):
        if not (0 < x[0] < gmax and 0 < x[1] < gmax):
            return np.inf
        r2sq, s_psi, s_n1, s_n2 = exact_residual_parts(
            sp, replace(params, gain1=float(x[0]), gain2=float(x[1])))
        return integrate_psd(f, r2sq * (s_psi + s_n1) + s_n2)

    axis = np.linspace(0.02, 0.98, 13) * gmax
    x, nev = _tune(objective, [axis, axis], [(1e-6, gmax * (1 - 1e-6))] * 2)
    best = replace(params, gain1=float(x[0]), gain2=float(x[1]))
    return TuningResult(best, cascade_residual_variance(best, psd), nev)


def tune_double_integrator(params: DoubleIntegratorParams, psd,
                           alpha_max: float = 40.0) -> TuningResult:
    """Gain g and lead-lag alpha minimising the double-integrator residual variance
    (16 x 17 grid over 1e-3 <= g <= 0.5, 0 <= alpha <= ``alpha_max`` with unstable points
    excluded, then bounded Nelder-Mead)."""
    f = default_grid(params.rate_hz / 4, params.rate_hz, psd, TUNING_POINTS_PER_SIDE)
    s_a = frame_averaged_psd(f, psd, 1.0 / params.rate_hz)

    def objective(x):
        trial = replace(params, gain=float(x[0]), alpha=float(x[1]))
        if not double_integrator_is_stable(trial):
            return np.inf
        free, noise = double_integrator_residual_parts(f, s_a, trial)
        return integrate_psd(f, free + noise)

    gains = np.geomspace(1e-3, 0.5, 16)
    alphas = np.linspace(0.0, alpha_max, 17)
    x, nev = _tune(objective, [gains, alphas], [(1e-6, 1.0), (0.0, alpha_max)])
    best = replace(params, gain=float(x[0]), alpha=float(x[1]))
    return TuningResult(best, double_integrator_residual_variance(best, psd), nev)
