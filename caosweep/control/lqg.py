"""LQG stage-2 control: a per-mode steady-state Kalman predictor of an AR model of the
stage-2 disturbance, identified on the loop's own pseudo-open-loop (POL) data, then frozen.

**Model.**  Per mode, the stage-2 disturbance (the stage-1 residual the pyramid sees,
frame-averaged at F2) is an AR(p) process, p = 1 or 2,
``psi_k = a_1 psi_{k-1} + ... + a_p psi_{k-p} + e_k`` (e white, variance ``sigma_e^2``),
and the POL measurement is ``p_k = psi_k + w_k`` (w white, variance ``sigma_w^2``;
:mod:`~caosweep.control.predictive` for the POL).  State ``x_k = (psi_k, .., psi_{k-p+1})``,
companion matrix F, ``x_{k+1} = F x_k + G e_k``, ``p_k = H x_k + w_k``.

**Delays in the state; the LQG law.**  With the d frames of delay the full state is x and
the d commands already queued, ``(u_{k+1}, .., u_{k+d})``; the cost is the residual
variance ``E (psi_k + u_k)^2`` (residual = disturbance + DM).  The queued commands are
known exactly, so (separation principle, certainty equivalence; Astrom, *Introduction to
Stochastic Control Theory*, 1970, Ch. 6 and 8) the Kalman filter of that state reduces to
the filter of x on the POL ``p_k = m_k - u_k`` and the optimal command is the
minimum-variance one, ``u_{k+d} = -H F^d x_{k|k}``: the d-step Kalman prediction of the
disturbance (Kulcsar et al. 2006, Opt. Express 14, 7464, "Optimal control, observers and
integrators in adaptive optics", Sec. 3).

**Steady state.**  The a-priori error covariance P solves the discrete algebraic Riccati
equation ``P = F P F' - F P H' (H P H' + R)^-1 H P F' + Q`` (``Q = sigma_e^2 G G'``,
``R = sigma_w^2``; :func:`scipy.linalg.solve_discrete_are`), the filter gain is
``K = P H' / (H P H' + R)`` and the filtered covariance ``P_f = (I - K H) P``.  The
residual variance of the frozen loop (unit optical gain) is the d-step prediction error
``H (F^d P_f F^d' + sum_{j<d} F^j Q F^j') H'`` (:attr:`LQGDesign.residual_var`).

**Transfer function.**  With ``s_k = x_{k|k-1}``: ``s_{k+1} = F (I - K H) s_k + F K p_k``
and the prediction ``y_k = H F^d ((I - K H) s_k + K p_k)``, a rational ``H_K(z)`` (IIR)
from POL to prediction; as for the FIR predictor the loop on the measurement is
``C = H_K / (1 - z^-d H_K)`` (``R2 = 1 - z^-d H_K``), a
:class:`~caosweep.control.transfer.DiscreteController` (:meth:`LQGDesign.transfer`), so
the Sec. 2 analysis and the margins are those of every stage-2 design.

**Identification from POL data** (:func:`fit_ar_noise`).  The POL autocovariance is
``r_0 = c_0 + sigma_w^2`` and ``r_j = c_j`` (j >= 1) with c that of psi: the AR
coefficients come from the Yule-Walker equations of the lags >= 1 only
(``r_j = sum_i a_i r_{j-i}`` for j = p+1 .. J, least squares; the "modified" or
high-order Yule-Walker estimator for an AR process in white noise, Stoica & Moses,
*Spectral Analysis of Signals*, 2005, Sec. 3.7), c_0 from the first Yule-Walker equation,
and the noise variance is the rest of r_0: the noise of the measured slopes, as the loop
sees it.  A non-stationary fit is pulled inside the unit circle (pole modulus <= 0.999).
J = 4 by default (for AR(2) the two equations j = 3, 4): the stage-2 input is not an AR(2)
process, and the fit of the short lags predicts two frames ahead best (docs/CONTROLLERS.md,
Sec. 6, where J = 8 and a maximum-likelihood (Whittle) fit were worse).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are
from scipy.signal import lfilter

from caosweep.control.base import TrainThenFreeze
from caosweep.control.loops import CascadeParams
from caosweep.control.predictive import autocovariance, model_pol
from caosweep.control.spectra import integrate_psd
from caosweep.control.transfer import DiscreteController, spectral_radius

#: Largest pole modulus of an identified AR model (a fit outside is pulled in to it).
MAX_POLE = 0.999
#: Lower bound of sigma_w^2 / r_0 (keeps the Riccati equation regular when the fit finds
#: no noise).
MIN_NOISE_FRACTION = 1e-6


def companion(ar) -> np.ndarray:
    """The companion matrix F of ``psi_k = sum_i a_i psi_{k-i} + e_k`` (first row a)."""
    a = np.atleast_1d(np.asarray(ar, dtype=float))
    p = a.size
    f = np.zeros((p, p))
    f[0] = a
    f[1:, :-1] = np.eye(p - 1)
    return f


def _stabilise(a: np.ndarray) -> np.ndarray:
    """AR coefficients with the roots of ``z^p - a_1 z^(p-1) - ..`` pulled to modulus
    <= :data:`MAX_POLE`."""
    roots = np.roots(np.concatenate([[1.0], -a]))
    mod = np.abs(roots)
    if np.all(mod <= MAX_POLE):
        return a
    roots = np.where(mod > MAX_POLE, roots / np.maximum(mod, 1e-300) * MAX_POLE, roots)
    return -np.real(np.poly(roots))[1:]


def ar_autocorrelation(ar) -> np.ndarray:
    """rho_0 .. rho_p of the stationary AR(p) (p = 1 or 2) process ``ar``."""
    a = np.asarray(ar, dtype=float)
    if a.size == 1:
        return np.array([1.0, a[0]])
    rho1 = a[0] / (1.0 - a[1])
    return np.array([1.0, rho1, a[0] * rho1 + a[1]])


@dataclass(frozen=True)
class ARNoiseModel:
    """One mode's model: AR coefficients a_1..a_p, innovation variance sigma_e^2, white
    measurement-noise variance sigma_w^2 [arb^2, per frame]."""

    ar: tuple[float, ...]
    innovation_var: float
    noise_var: float

    @property
    def disturbance_var(self) -> float:
        """Stationary variance of psi, ``sigma_e^2 / (1 - sum a_i rho_i)``."""
        rho = ar_autocorrelation(self.ar)
        return self.innovation_var / (1.0 - float(np.dot(self.ar, rho[1:])))


def fit_ar_noise(r: np.ndarray, ar_order: int = 2, n_lags: int = 4) -> ARNoiseModel:
    """The AR(``ar_order``) + white-noise model of one POL autocovariance r (r_0 ..
    r_J, J >= ``n_lags``) by the modified Yule-Walker equations of lags 1..``n_lags``
    (module docstring)."""
    r = np.asarray(r, dtype=float)
    p = int(ar_order)
    if p not in (1, 2):
        raise ValueError(f"ar_order: must be 1 or 2, got {ar_order!r}")
    if r.size <= max(n_lags, p + 1) or r[0] <= 0:
        raise ValueError("r: needs r_0 > 0 and more than n_lags lags")
    j = np.arange(p + 1, n_lags + 1)
    lhs = np.stack([r[j - i] for i in range(1, p + 1)], axis=1)
    a, *_ = np.linalg.lstsq(lhs, r[j], rcond=None)
    a = _stabilise(a)
    # c_0 from r_1 = a_1 c_0 + a_2 r_1 (p = 2) or r_1 = a c_0 (p = 1)
    rho = ar_autocorrelation(a)
    c0 = r[1] / rho[1] if abs(rho[1]) > 1e-3 else r[0]
    c0 = float(np.clip(c0, 0.0, r[0] * (1.0 - MIN_NOISE_FRACTION)))
    noise = max(r[0] - c0, MIN_NOISE_FRACTION * r[0])
    innov = max(c0 * (1.0 - float(np.dot(a, rho[1:]))), MIN_NOISE_FRACTION * r[0])
    return ARNoiseModel(tuple(float(x) for x in a), innov, float(noise))


def _riccati_iteration(f, q, rw, tol=1e-13, max_iter=200_000):
    """The DARE of :class:`LQGDesign` by its fixed-point (Kalman covariance) recursion from
    P = Q: the fallback when the Schur solver of :func:`solve_discrete_are` reports an
    ill-conditioned pencil (a pole near the unit circle with very little noise)."""
    p = q.copy()
    for _ in range(max_iter):
        pf = p - np.outer(p[:, 0], p[0]) / (p[0, 0] + rw)
        nxt = f @ pf @ f.T + q
        if np.max(np.abs(nxt - p)) <= tol * max(np.max(np.abs(nxt)), 1e-300):
            return nxt
        p = nxt
    return p


@dataclass(frozen=True)
class LQGDesign:
    """The steady-state Kalman predictor of one mode's :class:`ARNoiseModel` with a
    delay of d frames (module docstring).

    Attributes
    ----------
    model : the model; delay_frames : d.
    f, k : companion matrix F and Kalman filter gain K (p,).
    p_prior : a-priori error covariance P (DARE solution); p_filtered : (I - K H) P.
    """

    model: ARNoiseModel
    delay_frames: int
    f: np.ndarray
    k: np.ndarray
    p_prior: np.ndarray
    p_filtered: np.ndarray

    @classmethod
    def from_model(cls, model: ARNoiseModel, delay_frames: int = 2) -> LQGDesign:
        f = companion(model.ar)
        n = f.shape[0]
        h = np.zeros((1, n))
        h[0, 0] = 1.0
        scale = model.innovation_var + model.noise_var      # P is solved for in units of it
        q = np.zeros((n, n))
        q[0, 0] = model.innovation_var / scale
        rw = model.noise_var / scale
        try:
            p = solve_discrete_are(f.T, h.T, q, np.array([[rw]]))
        except (ValueError, np.linalg.LinAlgError):
            p = _riccati_iteration(f, q, rw)
        k = (p @ h.T)[:, 0] / (p[0, 0] + rw)
        p = p * scale
        pf = (np.eye(n) - np.outer(k, h[0])) @ p
        return cls(model, int(delay_frames), f, k, p, pf)

    @property
    def one_step_error_var(self) -> float:
        """Var(psi_k - psi_{k|k-1}) = P_00 (Riccati)."""
        return float(self.p_prior[0, 0])

    @property
    def residual_var(self) -> float:
        """Var(psi_{k+d} - psi_{k+d|k}), the residual of the frozen loop (Riccati)."""
        f, d = self.f, self.delay_frames
        n = f.shape[0]
        q = np.zeros((n, n))
        q[0, 0] = self.model.innovation_var
        fd = np.linalg.matrix_power(f, d)
        cov = fd @ self.p_filtered @ fd.T
        for j in range(d):
            fj = np.linalg.matrix_power(f, j)
            cov = cov + fj @ q @ fj.T
        return float(cov[0, 0])

    def state_space(self):
        """(A_s, B_s, C_s, D_s) of the predictor ``p -> y = psi_{k+d|k}`` in the state
        ``s_k = x_{k|k-1}``: ``s' = A_s s + B_s p``, ``y = C_s s + D_s p``."""
        f, k = self.f, self.k
        n = f.shape[0]
        ikh = np.eye(n) - np.outer(k, np.eye(n)[0])
        hfd = np.linalg.matrix_power(f, self.delay_frames)[0]
        return f @ ikh, f @ k, hfd @ ikh, float(hfd @ k)

    def prediction_filter(self) -> tuple[np.ndarray, np.ndarray]:
        """``H_K = N(z^-1) / D(z^-1)``, coefficients of z^0, z^-1, .. (D_0 = 1)."""
        a_s, b_s, c_s, d_s = self.state_space()
        den = np.poly(a_s)                       # det(zI - A_s), monic, degree n
        n = a_s.shape[0]
        # N(z) = C adj(zI - A) B + D det(zI - A): from the impulse response h_0 = D,
        # h_j = C A^(j-1) B, as N = D(z) * H(z) truncated at degree n
        imp = [d_s] + [float(c_s @ np.linalg.matrix_power(a_s, j - 1) @ b_s)
                       for j in range(1, n + 1)]
        num = np.array([sum(den[i] * imp[j - i] for i in range(j + 1))
                        for j in range(n + 1)])
        return num, den

    def transfer(self) -> DiscreteController:
        """``C = H_K / (1 - z^-d H_K)`` as a DiscreteController named "lqg"."""
        num, den = self.prediction_filter()
        d = self.delay_frames
        a = np.zeros(max(den.size, num.size + d))
        a[:den.size] += den
        a[d:d + num.size] -= num
        m = self.model
        return DiscreteController(tuple(num), tuple(a), "lqg",
                                  {"ar": list(m.ar), "innovation_var": m.innovation_var,
                                   "noise_var": m.noise_var})


def loop_is_robust(design: LQGDesign, kappa_min: float, n_kappa: int = 8) -> bool:
    """Closed loop stable for every optical gain kappa in [``kappa_min``, 1] (a grid of
    ``n_kappa``): the roots of ``A + kappa z^-d B`` of :meth:`LQGDesign.transfer`, i.e. of
    ``D - (1 - kappa) z^-d N`` (the loop on a WFS of gain kappa,
    docs/CONTROLLERS.md Sec. 3)."""
    c = design.transfer()
    return all(spectral_radius(c.characteristic_polynomial(design.delay_frames, k)) < 1.0
               for k in np.linspace(kappa_min, 1.0, n_kappa))


def robust_design(model: ARNoiseModel, delay_frames: int = 2, kappa_min: float = 0.3,
                  max_doublings: int = 60) -> tuple[LQGDesign, float]:
    """The Kalman design of ``model``, with its noise variance doubled until the loop is
    stable for every optical gain in [``kappa_min``, 1] (:func:`loop_is_robust`); returns
    the design and the factor applied to the noise variance (1 if none was needed).  A
    larger assumed noise lowers the Kalman gain and the predictor's high-frequency gain
    (as noise -> inf, H_K -> 0 and the loop is open), a standard robustification
    (noise inflation) of a Kalman design; ``kappa_min = 1`` checks only the nominal loop."""
    factor = 1.0
    for _ in range(max_doublings):
        m = ARNoiseModel(model.ar, model.innovation_var, model.noise_var * factor)
        dz = LQGDesign.from_model(m, delay_frames)
        if loop_is_robust(dz, kappa_min):
            return dz, factor
        factor *= 2.0
    raise ValueError(f"lqg: no stable design for optical gains >= {kappa_min:g} "
                     f"(model {model})")


#: Identification candidates of :func:`identify`: (AR order, modified Yule-Walker lags J).
CANDIDATE_FITS = ((2, 4), (2, 8), (2, 16), (1, 8))
#: ... and factors on their fitted noise variance.
CANDIDATE_NOISE_FACTORS = (1.0, 4.0, 16.0)


def prediction_error(design: LQGDesign, pol: np.ndarray) -> float:
    """Mean square d-step prediction error ``<(p_{k+d} - y_k)^2>`` of the design's
    predictor run on the POL sequence ``pol`` (first 10 % dropped as transient).  With
    white noise it is the residual variance the loop would have plus sigma_w^2, the same
    for every design, so it ranks designs by their residual (prediction-error method,
    Ljung, *System Identification*, 1999, Ch. 7)."""
    num, den = design.prediction_filter()
    y = lfilter(num, den, pol)
    d = design.delay_frames
    e = pol[d:] - y[:-d]
    return float(np.mean(e[e.size // 10:] ** 2))


def identify(pol: np.ndarray, ar_order: int = 2, delay_frames: int = 2,
             kappa_min: float = 0.3, n_lags: int | None = None) -> tuple[LQGDesign, float]:
    """The LQG design of one mode's POL sequence ``pol``: among the models of
    :func:`fit_ar_noise` with the AR orders <= ``ar_order`` and lags of
    :data:`CANDIDATE_FITS` (only ``n_lags`` if given) and the noise factors
    :data:`CANDIDATE_NOISE_FACTORS`, the one of least :func:`prediction_error` on ``pol``
    itself, then made robust (:func:`robust_design`); an AR(1) candidate is written as
    AR(``ar_order``) with zero coefficients (all modes share one state size).  Returns it
    and the factor on the fitted noise variance.  Why a choice: the stage-2 input is not
    an AR process (the stage-1 hold makes it periodic at F1, docs/CONTROLLERS.md Sec. 6),
    so which lags fit it best for a d-step prediction is decided by the data."""
    pol = np.asarray(pol, dtype=float)
    r = autocovariance(pol, 16)[0]
    fits = [(p, j) for p, j in CANDIDATE_FITS if p <= ar_order and (n_lags in (None, j))]
    if not fits:
        fits = [(ar_order, n_lags)]
    best = None
    for p, j in fits:
        m = fit_ar_noise(r if j <= 16 else autocovariance(pol, j)[0], p, j)
        m = ARNoiseModel(m.ar + (0.0,) * (ar_order - p), m.innovation_var, m.noise_var)
        for f in CANDIDATE_NOISE_FACTORS:
            dz = LQGDesign.from_model(ARNoiseModel(m.ar, m.innovation_var,
                                                   m.noise_var * f), delay_frames)
            err = prediction_error(dz, pol)
            if best is None or err < best[0]:
                best = (err, m, f)
    _, m, f = best
    dz, extra = robust_design(ARNoiseModel(m.ar, m.innovation_var, m.noise_var * f),
                              delay_frames, kappa_min)
    return dz, f * extra


def kolmogorov_prediction_error(log_spectrum, delay_frames: int = 2) -> np.ndarray:
    """The error variance of the best linear ``delay_frames``-step predictor of a
    stationary sequence from its whole past, from its log spectrum on the FFT grid
    (``log S(nu_j)``, nu_j = j / n cycles per frame, S two-sided per frame; rows: series).

    Kolmogorov-Szego: ``S = sigma^2 |C(e^{iw})|^2`` with C monic and minimum phase,
    ``sigma^2 = exp(mean log S)``, ``C = exp(sum_{n >= 1} c^_n z^-n)`` from the cepstrum
    c^ of log S, and the d-step error is ``sigma^2 sum_{j<d} c_j^2`` (Papoulis, *Probability,
    Random Variables and Stochastic Processes*, 1991, Sec. 13-3).  It is the bound no linear
    predictor (FIR of any length, Kalman) beats; for AR(1) it is ``s_e^2 (1 + a^2)``
    (d = 2)."""
    logs = np.atleast_2d(np.asarray(log_spectrum, dtype=float))
    n = logs.shape[-1]
    cep = np.fft.ifft(logs, axis=-1).real
    causal = np.zeros_like(cep)
    causal[:, 1:n // 2] = cep[:, 1:n // 2]
    c = np.fft.ifft(np.exp(np.fft.fft(causal, axis=-1)), axis=-1).real
    return np.exp(cep[:, 0]) * np.sum(c[:, :delay_frames] ** 2, axis=1)


def model_lqg(params: CascadeParams, psd, ar_order: int = 2, f_hz=None,
              kappa_min: float = 1.0) -> DiscreteController:
    """The LQG design for the Sec. 2 analysis, by the rule of :func:`identify` with the
    model in place of data: the models of :func:`fit_ar_noise` (the estimator the loop
    uses) on the autocovariance of the model stage-2 POL sequence (the exact multi-rate PSD
    of the stage-2 input, :mod:`~caosweep.control.multirate`, turbulence + stage-1 noise,
    plus the white stage-2 noise ``params.noise_var2``), the candidate of least d-step
    prediction error ``int |1 - z^-d H_K|^2 S_pol df`` kept, made robust to optical gains
    down to ``kappa_min`` (:func:`robust_design`; 1: nominal only)."""
    p = params
    f, s_in, r = model_pol(p, psd, 16, f_hz)
    s_pol = s_in + p.noise_var2 * p.t2_s
    zi = np.exp(-2j * np.pi * f / p.f2_hz)
    best = None
    for order, lags in CANDIDATE_FITS:
        if order > ar_order:
            continue
        m = fit_ar_noise(r, order, lags)
        for fac in CANDIDATE_NOISE_FACTORS:
            dz = LQGDesign.from_model(ARNoiseModel(m.ar, m.innovation_var,
                                                   m.noise_var * fac), p.delay_frames)
            num, den = dz.prediction_filter()
            h = np.polyval(num[::-1], zi) / np.polyval(den[::-1], zi)
            err = integrate_psd(f, np.abs(1 - zi ** p.delay_frames * h) ** 2 * s_pol)
            if best is None or err < best[0]:
                best = (err, dz.model)
    return robust_design(best[1], p.delay_frames, kappa_min)[0].transfer()


class LQGController(TrainThenFreeze):
    """Integrator during training, then the per-mode steady-state Kalman predictor of
    the AR + noise model identified on the training POL data (module docstring); the
    Controller protocol (:mod:`caosweep.control.base`).  The model of each mode is
    chosen by :func:`identify` on the training POL.

    Parameters
    ----------
    n_modes : modes; gain : integrator gain before the switch; ar_order : p (1 or 2);
    train_start_frames, train_frames : the training segment [frames of this stage];
    delay_frames : d; kappa_min : every mode's loop is made stable for WFS optical gains
    in [kappa_min, 1] (:func:`robust_design`; the pyramid's are 0.35-0.5 here and the POL
    is then biased, docs/CONTROLLERS.md).  After the switch :attr:`designs` holds one
    :class:`LQGDesign` per mode and :attr:`noise_inflation` the factors applied.
    """

    def __init__(self, n_modes: int, gain: float, ar_order: int, train_start_frames: int,
                 train_frames: int, delay_frames: int = 2, n_lags: int = 16,
                 kappa_min: float = 0.3):
        self._init_delay(n_modes, delay_frames)
        if train_frames <= 4 * n_lags:
            raise ValueError(f"train_frames: must exceed 4 n_lags = {4 * n_lags}, "
                             f"got {train_frames}")
        if ar_order not in (1, 2):
            raise ValueError(f"ar_order: must be 1 or 2, got {ar_order!r}")
        self._init_training(gain, train_start_frames, train_frames)
        self.ar_order = int(ar_order)
        self.n_lags = int(n_lags)
        self.kappa_min = float(kappa_min)
        self.noise_inflation: np.ndarray | None = None
        self.designs: list[LQGDesign] | None = None
        self._last_pol = np.zeros((self.n_modes, self.ar_order))

    @property
    def frozen(self) -> bool:
        return self.designs is not None

    def _identify(self) -> None:
        out = [identify(row, self.ar_order, self.delay_frames, self.kappa_min)
               for row in self._train]
        self.designs = [o[0] for o in out]
        self.noise_inflation = np.array([o[1] for o in out])
        parts = [dz.state_space() for dz in self.designs]
        self._a = np.stack([p[0] for p in parts])            # (n_modes, p, p)
        self._b = np.stack([p[1] for p in parts])            # (n_modes, p)
        self._c = np.stack([p[2] for p in parts])            # (n_modes, p)
        self._d = np.array([p[3] for p in parts])            # (n_modes,)
        f = np.stack([dz.f for dz in self.designs])
        # s = x_{k+1|k}: start from the last POL samples as the state estimate
        self._s = np.einsum("mij,mj->mi", f, self._last_pol)
        self._train = None

    def step(self, measurement: np.ndarray) -> np.ndarray:
        """Close frame k with m_k; return u_{k+1}."""
        m = np.asarray(measurement, dtype=np.float64)
        pol = m - self.applied
        self._last_pol = np.roll(self._last_pol, 1, axis=1)
        self._last_pol[:, 0] = pol
        if self.designs is None:
            cmd = self._training_step(m, pol)
        else:
            y = np.einsum("mi,mi->m", self._c, self._s) + self._d * pol
            self._s = np.einsum("mij,mj->mi", self._a, self._s) + self._b * pol[:, None]
            cmd = -y
        self.frame += 1
        return self._delay(cmd)
