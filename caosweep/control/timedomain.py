"""Independent time-domain check of the Sec. 2 analysis: a scalar two-stage multi-rate
loop simulated on a fine time grid.

The fine grid has ``samples_per_frame2`` samples per stage-2 frame T2 and n = F2 / F1
stage-2 frames per stage-1 frame.  Stage-2 frame j covers fine samples
``[j s, (j + 1) s)``; stage-1 frame k covers stage-2 frames ``[k n, (k + 1) n)``.  Each
WFS averages its input over its frame (stage 1 sees phi + u1 only; stage 2 sees
phi + u1 + u2), adds white noise, the integrator subtracts ``g y``, and the command is
applied from frame k + d on and held (the sign convention and timing of
:mod:`caosweep.control`, its Sec. 2 analysis and the simulator).

:func:`simulate_cascade` runs it two ways, which check different things:

* with integrators at both stages (``params.controller2`` None), a numba kernel (explicit
  time stepping with a command pipeline), fast enough for the long random-process runs
  that check the analytic spectra and variances statistically;
* with a stage-2 :class:`~caosweep.control.transfer.DiscreteController`
  (``params.controller2``), a Python loop over stage-2 frames that runs the loop's own
  runtime objects (:class:`~caosweep.control.integrator.DelayedIntegrator` at stage 1,
  :class:`~caosweep.control.linear.LinearModalController` of the design at stage 2), so it
  checks the controller the physical loop runs against the analytic R2 (e.g. the notch
  removing its line); slow, for short runs.  With the integrator's coefficients it equals
  the kernel (tested).

:func:`simulate_cascade_reference` is a numpy reference of the integrator cascade that
uses the closed-loop transfer function ``c = -g z^-d / (1 - z^-1 + g z^-d) (y_bar + w)``
with ``scipy.signal.lfilter``.  A test checks that it agrees with the kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import signal

from caosweep.config import ConfigError
from caosweep.control.integrator import DelayedIntegrator
from caosweep.control.linear import LinearModalController
from caosweep.control.loops import CascadeParams


@dataclass(frozen=True)
class CascadeTimeSeries:
    """Signals of one time-domain run (arb. units).

    Attributes
    ----------
    dt_s : fine time step [s].
    phi : input on the fine grid.
    residual1 : phi + u1 on the fine grid (stage-2 input).
    residual2 : phi + u1 + u2 on the fine grid.
    """

    dt_s: float
    params: CascadeParams
    samples_per_frame2: int
    phi: np.ndarray
    residual1: np.ndarray
    residual2: np.ndarray

    def _frame_mean(self, x: np.ndarray, samples: int) -> np.ndarray:
        return x.reshape(-1, samples).mean(axis=1)

    @property
    def averaged_t1(self) -> np.ndarray:
        """phi_bar_k, input averaged over each stage-1 frame (F1 samples)."""
        return self._frame_mean(self.phi, self.samples_per_frame2 * self.params.ratio)

    @property
    def intersampling(self) -> np.ndarray:
        """phi - phi_bar_k on the fine grid (paper, Eq. 1)."""
        return self.phi - np.repeat(self.averaged_t1, self.samples_per_frame2 * self.params.ratio)

    @property
    def residual1_t1(self) -> np.ndarray:
        """Stage-1 residual averaged over each stage-1 frame (F1 samples)."""
        return self._frame_mean(self.residual1, self.samples_per_frame2 * self.params.ratio)

    @property
    def residual1_t2(self) -> np.ndarray:
        """Stage-2 input averaged over each stage-2 frame (F2 samples)."""
        return self._frame_mean(self.residual1, self.samples_per_frame2)

    @property
    def intersampling_t2(self) -> np.ndarray:
        """Inter-sampling signal averaged over each stage-2 frame (F2 samples)."""
        return self._frame_mean(self.intersampling, self.samples_per_frame2)

    @property
    def residual2_t2(self) -> np.ndarray:
        """Stage-2 residual averaged over each stage-2 frame (F2 samples)."""
        return self._frame_mean(self.residual2, self.samples_per_frame2)


def _check_inputs(phi, samples_per_frame2, params, noise1, noise2, controller2=False):
    """Validated (phi, s, w1, w2); ``controller2``: a stage-2 controller is accepted."""
    if params.controller1 is not None or (params.controller2 is not None
                                          and not controller2):
        allowed = "controller1 must be None" if controller2 else \
            "controller1 / controller2 must be None"
        raise ConfigError(f"params: the time-domain check simulates the integrators; "
                          f"{allowed}")
    phi = np.ascontiguousarray(phi, dtype=np.float64)
    if phi.ndim != 1:
        raise ConfigError(f"phi: must be one-dimensional, got shape {phi.shape}")
    if int(samples_per_frame2) != samples_per_frame2 or samples_per_frame2 < 1:
        raise ConfigError(f"samples_per_frame2: must be a positive integer, "
                          f"got {samples_per_frame2!r}")
    per1 = int(samples_per_frame2) * params.ratio
    if phi.size % per1 or phi.size == 0:
        raise ConfigError(f"phi: length must be a positive multiple of {per1} "
                          f"(fine samples per stage-1 frame), got {phi.size}")
    n1, n2 = phi.size // per1, phi.size // int(samples_per_frame2)
    w1 = np.zeros(n1) if noise1 is None else np.ascontiguousarray(noise1, dtype=np.float64)
    w2 = np.zeros(n2) if noise2 is None else np.ascontiguousarray(noise2, dtype=np.float64)
    if w1.shape != (n1,):
        raise ConfigError(f"noise1: must have one value per stage-1 frame ({n1}), "
                          f"got shape {w1.shape}")
    if w2.shape != (n2,):
        raise ConfigError(f"noise2: must have one value per stage-2 frame ({n2}), "
                          f"got shape {w2.shape}")
    return phi, int(samples_per_frame2), w1, w2


@njit(cache=True)
def _cascade_kernel(phi, s, n, g1, g2, d, w1, w2):  # pragma: no cover - compiled
    n_fine = phi.size
    n2 = n_fine // s
    n1 = n2 // n
    res1 = np.empty(n_fine)
    res2 = np.empty(n_fine)
    cmd1 = np.zeros(n1 + d)     # cmd1[k]: stage-1 DM value during frame k
    cmd2 = np.zeros(n2 + d)
    x1 = 0.0
    x2 = 0.0
    for k in range(n1):
        c1 = cmd1[k]
        acc1 = 0.0
        for p in range(n):
            j = k * n + p
            c2 = cmd2[j]
            acc2 = 0.0
            for q in range(s):
                i = j * s + q
                r1 = phi[i] + c1
                r2 = r1 + c2
                res1[i] = r1
                res2[i] = r2
                acc1 += r1
                acc2 += r2
            x2 -= g2 * (acc2 / s + w2[j])       # stage-2 WFS: mean over its frame
            cmd2[j + d] = x2                     # applied from frame j + d, then held
        x1 -= g1 * (acc1 / (s * n) + w1[k])     # stage-1 WFS sees phi + u1 only
        cmd1[k + d] = x1
    return res1, res2


def simulate_cascade(phi, samples_per_frame2: int, params: CascadeParams,
                     noise1=None, noise2=None) -> CascadeTimeSeries:
    """Run the two-stage multi-rate integrator loops on a fine-grid input (numba).

    Stage 1: ``y1_k = mean_{frame k}(phi + u1) + w1_k``, ``x1 -= g1 y1_k``, u1 = x1 from
    frame k + d on.  Stage 2 the same at F2 on ``phi + u1 + u2`` (paper, Sec. 2.1).

    With ``params.controller2`` set, stage 2 is that controller run by the loop's
    :class:`~caosweep.control.linear.LinearModalController` (a Python loop, module
    docstring; ``gain2`` unused).

    Parameters
    ----------
    phi : input on the fine grid, dt = T2 / samples_per_frame2 [arb.]; its length must be
        a multiple of ``samples_per_frame2 * n``.
    samples_per_frame2 : fine samples per stage-2 frame.
    params : loops (rates, gains, delay, stage-2 controller); the noise variances are not
        used here, the noise sequences are passed explicitly.
    noise1, noise2 : measurement noise per stage-1 / stage-2 frame (default zero).

    Returns
    -------
    CascadeTimeSeries
    """
    phi, s, w1, w2 = _check_inputs(phi, samples_per_frame2, params, noise1, noise2,
                                   controller2=True)
    if params.controller2 is not None:
        return _simulate_runtime_controllers(phi, s, params, w1, w2)
    res1, res2 = _cascade_kernel(phi, s, params.ratio, float(params.gain1),
                                 float(params.gain2), int(params.delay_frames), w1, w2)
    return CascadeTimeSeries(dt_s=params.t2_s / s, params=params, samples_per_frame2=s,
                             phi=phi, residual1=res1, residual2=res2)


def _simulate_runtime_controllers(phi, s, params: CascadeParams, w1, w2):
    """The fine-grid cascade stepped frame by frame with the loop's runtime controllers:
    stage 1 a DelayedIntegrator, stage 2 the LinearModalController of
    ``params.controller2`` (validated inputs of :func:`simulate_cascade`)."""
    n = params.ratio
    ctl1 = DelayedIntegrator(1, params.gain1, params.delay_frames)
    ctl2 = LinearModalController.from_transfer(1, params.controller2, params.delay_frames)
    cells = phi.reshape(-1, s)
    res1 = np.empty_like(cells)
    res2 = np.empty_like(cells)
    acc1 = 0.0
    for j in range(cells.shape[0]):
        r1 = cells[j] + ctl1.applied[0]
        r2 = r1 + ctl2.applied[0]
        res1[j], res2[j] = r1, r2
        acc1 += r1.sum()
        ctl2.step(np.array([r2.mean() + w2[j]]))
        if j % n == n - 1:
            ctl1.step(np.array([acc1 / (s * n) + w1[j // n]]))
            acc1 = 0.0
    return CascadeTimeSeries(dt_s=params.t2_s / s, params=params, samples_per_frame2=s,
                             phi=phi, residual1=res1.ravel(), residual2=res2.ravel())


def _closed_loop_command(y_bar, w, gain, delay):
    """``c = -g z^-d / (1 - z^-1 + g z^-d) (y_bar + w)``: DM command per frame of an
    integrator loop driven by the frame averages of its input (transfer.integrator_ntf;
    the minus sign: residual = input + command)."""
    num = np.zeros(delay + 1)
    num[delay] = gain
    den = np.zeros(delay + 1)
    den[0], den[1] = 1.0, -1.0
    den[delay] += gain
    return -signal.lfilter(num, den, y_bar + w)


def simulate_cascade_reference(phi, samples_per_frame2: int, params: CascadeParams,
                               noise1=None, noise2=None) -> CascadeTimeSeries:
    """Numpy/scipy reference of :func:`simulate_cascade` via the closed-loop transfer
    functions of each stage applied to frame averages (same arguments and result)."""
    phi, s, w1, w2 = _check_inputs(phi, samples_per_frame2, params, noise1, noise2)
    n = params.ratio
    phi_bar = phi.reshape(-1, s * n).mean(axis=1)
    c1 = _closed_loop_command(phi_bar, w1, params.gain1, params.delay_frames)
    res1 = phi + np.repeat(c1, s * n)
    c2 = _closed_loop_command(res1.reshape(-1, s).mean(axis=1), w2, params.gain2,
                              params.delay_frames)
    res2 = res1 + np.repeat(c2, s)
    return CascadeTimeSeries(dt_s=params.t2_s / s, params=params, samples_per_frame2=s,
                             phi=phi, residual1=res1, residual2=res2)


# ---------------------------------------------------------------------------------------
# inputs and spectra
# ---------------------------------------------------------------------------------------
def sine_cell_averages(n_samples: int, dt_s: float, f0_hz: float, amplitude: float = 1.0,
                       phase_rad: float = 0.0) -> np.ndarray:
    """Fine-grid values of ``a cos(2 pi f0 t + phase)`` as exact averages over each cell
    ``[i dt, (i + 1) dt)``, so that frame averages of the fine samples equal the exact
    continuous-time frame averages of the sine.

    ``(1/dt) int cos = cos(2 pi f0 (i + 1/2) dt + phase) sinc(pi f0 dt)``.
    """
    t_mid = (np.arange(n_samples) + 0.5) * dt_s
    return amplitude * np.cos(2 * np.pi * f0_hz * t_mid + phase_rad) * np.sinc(f0_hz * dt_s)


def stationary_process(psd, n_samples: int, dt_s: float, rng: np.random.Generator,
                       gaussian: bool = True) -> np.ndarray:
    """A periodic stationary random sequence with two-sided PSD ``psd`` [arb^2/Hz].

    Spectral synthesis (Percival and Walden 1993, Sec. 7.9; Shinozuka and Deodatis 1991):
    on the FFT frequencies ``f_k = k / (N dt)`` the Fourier coefficients are independent,
    Hermitian-symmetric, with ``E|X_k|^2 = N S(f_k) / dt``, so that
    ``E Var(x) = sum_k S(f_k) / (N dt)``, the Riemann sum of ``int S df``.

    ``gaussian=True``: complex Gaussian coefficients (a Gaussian process).
    ``gaussian=False``: ``|X_k|^2 = N S(f_k) / dt`` exactly, uniform random phases (the
    random-phase method; the sample spectrum is the PSD itself, so second-order
    statistics converge much faster; asymptotically Gaussian by the central limit theorem).

    Parameters
    ----------
    psd : callable two-sided PSD [arb^2/Hz]; n_samples : N (even); dt_s : step [s];
    rng : numpy Generator; gaussian : see above.

    Returns
    -------
    ndarray of N real samples.
    """
    if n_samples % 2:
        raise ConfigError(f"n_samples: must be even, got {n_samples}")
    f = np.fft.rfftfreq(n_samples, dt_s)
    scale = np.sqrt(psd(f) * n_samples / dt_s)
    if gaussian:
        coef = scale * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size))
        coef /= np.sqrt(2)
        coef[[0, -1]] = scale[[0, -1]] * rng.standard_normal(2)   # real DC and Nyquist
    else:
        coef = scale * np.exp(2j * np.pi * rng.random(f.size))
        coef[[0, -1]] = scale[[0, -1]] * rng.choice([-1.0, 1.0], 2)
    return np.fft.irfft(coef, n_samples)


def periodogram(x, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Two-sided, non-averaged periodogram ``|FFT(x)|^2 dt / N`` [arb^2/Hz] on the
    frequencies of ``np.fft.fftfreq`` (fftshifted to increasing order); its sum times
    ``1/(N dt)`` equals the mean square of x (Parseval)."""
    x = np.asarray(x, dtype=float)
    n = x.size
    spec = np.abs(np.fft.fft(x)) ** 2 * dt_s / n
    f = np.fft.fftfreq(n, dt_s)
    return np.fft.fftshift(f), np.fft.fftshift(spec)
