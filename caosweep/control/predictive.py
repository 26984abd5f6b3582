"""Predictive stage-2 control: a per-mode linear (Wiener) predictor of the disturbance,
identified on the loop's own pseudo-open-loop (POL) data, then frozen.

**POL reconstruction.**  With the package's convention (residual = disturbance + DM) the
measurement of frame k is ``m_k = psi_k + u_k + w_k`` (u_k: command applied during frame k,
w_k: noise), so ``p_k = m_k - u_k = psi_k + w_k`` is the disturbance the WFS would have
measured without correction (e.g. Gendron & Lena 1994; the POL of Dessenne et al. 1998).
This assumes a unit-gain, linear WFS; a pyramid's optical gain kappa < 1 leaves
``p = kappa psi - (1 - kappa) u`` (docs/CONTROLLERS.md).

**Predictor.**  The command applied d frames later must cancel ``psi_{k+d}``; the linear
minimum-variance predictor of ``p_{k+d}`` from ``p_k .. p_{k-q+1}`` (q = ``order``) solves
the normal (Wiener-Hopf / Yule-Walker) equations

    sum_j r_{|i-j|} h_j = r_{i+d},   i = 0 .. q-1,

with r the autocovariance of p (Box & Jenkins, *Time Series Analysis*, Ch. 5).  As w is
white and independent of psi, the same h is the best predictor of psi_{k+d} from the noisy
past: the noise is filtered by r_0.  The error variance is ``r_0 - h . r_{d..d+q-1}``; for
an AR(p) process with q >= p it equals ``sigma^2 sum_{j<d} psi_j^2`` (psi_j: impulse
response), e.g. ``sigma^2 (1 - a^2d) / (1 - a^2)`` for AR(1).

**Timing.**  Until the end of training the controller is the plain integrator (gain g);
POL samples are stored for frames ``[train_start, train_start + train_frames)``; at the end
the autocovariances (biased estimator, so the Toeplitz matrix is positive semi-definite)
give h per mode, and from then on ``u_{k+d} = -sum_i h_i p_{k-i}``.  In transfer-function
form (unit optical gain) the frozen loop is ``R = 1 - z^-d H(z)``, ``N = z^-d H(z)``, i.e.
``C = H / (1 - z^-d H)`` (:func:`predictor_transfer`, a
:class:`~caosweep.control.transfer.DiscreteController`).

**Model design.**  For the Sec. 2 analysis (``cao-sweep analyze --controller predictive``)
:func:`model_predictor` solves the same normal equations with the autocovariance of the
model spectrum of the stage-2 POL sequence, ``S_psi + s2`` (the exact stage-2 input PSD of
:mod:`caosweep.control.multirate` plus the white stage-2 noise).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import toeplitz

from caosweep.control.base import TrainThenFreeze
from caosweep.control.loops import CascadeParams
from caosweep.control.multirate import gain_free_spectra, stage2_input_parts
from caosweep.control.spectra import default_grid, integrate_psd
from caosweep.control.transfer import DiscreteController


def autocovariance(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Biased autocovariance estimate ``r_j = (1/N) sum_k x_k x_{k-j}``, j = 0..max_lag, of
    the rows of ``x`` (n_series, N) (no mean removed: the predictor is for the raw
    sequence); shape (n_series, max_lag + 1)."""
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    n = x.shape[1]
    return np.stack([np.einsum("ij,ij->i", x[:, j:], x[:, :n - j]) / n
                     for j in range(max_lag + 1)], axis=1)


def wiener_predictor(r: np.ndarray, order: int, horizon: int,
                     ridge: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients h (n, order) of the ``horizon``-step linear predictor
    ``x_{k+horizon} ~ sum_i h_i x_{k-i}`` from autocovariances r (n, >= order + horizon),
    and its error variance (n,).  ``ridge`` (relative to r_0) keeps a rank-deficient
    Toeplitz system solvable."""
    r = np.atleast_2d(np.asarray(r, dtype=np.float64))
    if r.shape[1] < order + horizon:
        raise ValueError(f"r: needs {order + horizon} lags, got {r.shape[1]}")
    mats = np.stack([toeplitz(row[:order]) for row in r])
    mats += ridge * np.maximum(r[:, :1, None], 1e-300) * np.eye(order)
    rhs = r[:, horizon:horizon + order]
    h = np.linalg.solve(mats, rhs[..., None])[..., 0]
    err = r[:, 0] - np.einsum("ij,ij->i", h, rhs)
    return h, err


def psd_autocovariance(f_hz, psd_values, rate_hz: float, max_lag: int) -> np.ndarray:
    """``r_j = int S(f) cos(2 pi f j / F) df`` over the grid (trapezoid), j = 0..max_lag:
    the autocovariance of the F-sampled sequence with two-sided PSD S [arb^2]."""
    f = np.asarray(f_hz, dtype=float)
    return np.array([integrate_psd(f, psd_values * np.cos(2 * np.pi * f * j / rate_hz))
                     for j in range(max_lag + 1)])


def predictor_transfer(h, delay_frames: int) -> DiscreteController:
    """``C = H / (1 - z^-d H)`` for the predictor taps h (so ``R = 1 - z^-d H``), named
    "predictive"."""
    h = np.asarray(h, dtype=float)
    a = np.zeros(delay_frames + h.size)
    a[0] = 1.0
    a[delay_frames:] -= h
    return DiscreteController(h, a, "predictive", {"order": int(h.size)})


def model_pol(params: CascadeParams, psd, max_lag: int, f_hz=None):
    """The model stage-2 POL sequence of the loops ``params`` and the input ``psd``, for the
    designs identified on it ("predictive", "lqg"): the frequency grid ``f_hz`` (default: a
    1500-point :func:`~caosweep.control.spectra.default_grid`), the exact multi-rate PSD of
    the stage-2 input (turbulence + stage-1 noise, :mod:`~caosweep.control.multirate`) on
    it, and the autocovariance r_0..r_max_lag per frame at F2 with the white stage-2 noise
    ``params.noise_var2`` added to r_0."""
    p = params
    f = default_grid(p.f1_hz, p.f2_hz, psd, 1500) if f_hz is None else f_hz
    s_psi, s_n1 = stage2_input_parts(gain_free_spectra(f, p, psd), p)
    s_in = s_psi + s_n1
    r = psd_autocovariance(f, s_in, p.f2_hz, max_lag)
    r[0] += p.noise_var2                         # white stage-2 noise, per frame
    return f, s_in, r


def model_predictor(params: CascadeParams, psd, order: int, f_hz=None) -> DiscreteController:
    """The stage-2 predictor of ``order`` taps designed on the model POL spectrum of the
    loops ``params`` and the input ``psd`` (module docstring, :func:`model_pol`)."""
    d = params.delay_frames
    _, _, r = model_pol(params, psd, order + d, f_hz)
    h, _ = wiener_predictor(r[None, :], order, d)
    return predictor_transfer(h[0], d)


class PredictiveController(TrainThenFreeze):
    """Integrator during training, then per-mode POL Wiener predictor (module docstring);
    implements the Controller protocol (:mod:`caosweep.control.base`).

    Parameters
    ----------
    n_modes : modes; gain : integrator gain before the switch; order : q, predictor taps;
    train_start_frames, train_frames : the training segment [frames of this stage];
    delay_frames : d (also the prediction horizon).
    """

    def __init__(self, n_modes: int, gain: float, order: int, train_start_frames: int,
                 train_frames: int, delay_frames: int = 2):
        self._init_delay(n_modes, delay_frames)
        if train_frames <= order + delay_frames:
            raise ValueError(f"train_frames: must exceed order + delay = "
                             f"{order + delay_frames}, got {train_frames}")
        self._init_training(gain, train_start_frames, train_frames)
        self.order = int(order)
        self.coefficients: np.ndarray | None = None       # (n_modes, order) once frozen
        self.prediction_error_var: np.ndarray | None = None
        self._hist = np.zeros((self.n_modes, self.order))   # p_k, p_{k-1}, ...

    @property
    def frozen(self) -> bool:
        return self.coefficients is not None

    def _identify(self) -> None:
        r = autocovariance(self._train, self.order + self.delay_frames)
        self.coefficients, self.prediction_error_var = wiener_predictor(
            r, self.order, self.delay_frames)
        self._train = None

    def step(self, measurement: np.ndarray) -> np.ndarray:
        """Close frame k with m_k; return u_{k+1}."""
        m = np.asarray(measurement, dtype=np.float64)
        pol = m - self.applied
        self._hist = np.roll(self._hist, 1, axis=1)
        self._hist[:, 0] = pol
        if self.coefficients is None:
            cmd = self._training_step(m, pol)
        else:
            cmd = -np.einsum("ij,ij->i", self.coefficients, self._hist)
        self.frame += 1
        return self._delay(cmd)
