"""Multi-rate spectra of the two-stage cascade (paper, Sec. 2.2, Eqs. 1-4) and of the
single-stage double integrator, and the Sec. 2 variances (:func:`analyze`).

The multi-rate part follows the decomposition of Eq. (1) of the paper: the T2-averaged
input is split into the T1 average (rejected by R1 then R2) and the inter-sampling signal
(rejected by R2 only); the stage-1 residual is periodised at F1 and multiplied by the
zero-order-hold envelope of the upsampling to F2.  Besides the paper's formula, which
drops the cross-correlation of the two parts, :func:`cascade_psds` also evaluates the
exact time-averaged PSD of the linear periodically time-varying (LPTV) cascade from its
alias-component responses (Vaidyanathan 1993, Multirate Systems and Filter Banks,
Sec. 4.1 and 10.2).  The stages' rejection and noise transfer functions come from
:meth:`CascadeParams.rejection <caosweep.control.loops.CascadeParams.rejection>` /
``noise_transfer``: the integrators by default, any linear controller given as its
discrete transfer function.  All PSDs are two-sided densities [arb^2 / Hz] on
[-F2/2, F2/2], so a variance is the integral over that band.  Derivations:
``docs/CONTROL.md``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from caosweep.control.loops import (
    CascadeParams,
    DoubleIntegratorParams,
    cascade_is_stable,
    double_integrator_is_stable,
)
from caosweep.control.spectra import (
    default_grid,
    frame_averaged_psd,
    integrate_psd,
    intersampling_variance_sinc,
    wrap_frequency,
)
from caosweep.control.transfer import double_integrator_ntf, double_integrator_rtf, z_inverse


def hold_response(f_hz, f1_hz: float, f2_hz: float) -> np.ndarray:
    """Frequency response of repeating each T1 value n = F2/F1 times at F2, divided by n:
    ``D(f) = (1/n) sum_{p=0}^{n-1} exp(-i 2 pi f p T2)`` (the upsampling zero-order hold)."""
    n = round(f2_hz / f1_hz)
    zi = z_inverse(f_hz, f2_hz)
    return sum(zi ** p for p in range(n)) / n


def zoh_upsampling_envelope(f_hz, f1_hz: float, f2_hz: float) -> np.ndarray:
    """``|D(f)|^2 = (sin(pi f T1) / (n sin(pi f T2)))^2``, the zero-order-hold envelope.

    A stationary sequence x at F1 with PSD S_x, held n times at F2, has the time-averaged
    PSD ``|D(f)|^2 S_x(f)`` on [-F2/2, F2/2]; the n translates ``f + m F1`` of ``|D|^2``
    sum to 1, so the variance is kept (docs/CONTROL.md).
    """
    return np.abs(hold_response(f_hz, f1_hz, f2_hz)) ** 2


def periodize(f_hz, psd_t1, f1_hz: float, f2_hz: float) -> np.ndarray:
    """The paper's ``perio(G)``: a T1-sampled PSD ``G`` repeated with period F1 onto
    [-F2/2, F2/2], times the zero-order-hold envelope of the upsampling.

    Parameters
    ----------
    f_hz : frequencies in [-F2/2, F2/2] [Hz]; psd_t1 : callable, PSD of the T1 sequence
    on [-F1/2, F1/2) [arb^2/Hz]; f1_hz, f2_hz : rates [Hz].

    Returns
    -------
    ndarray : ``G(wrap_F1(f)) |D(f)|^2`` [arb^2/Hz].
    """
    return psd_t1(wrap_frequency(f_hz, f1_hz)) * zoh_upsampling_envelope(f_hz, f1_hz, f2_hz)


def _hold_paths(f_hz, f1_hz: float, f2_hz: float) -> np.ndarray:
    """``P_m(f) = n D(f) (1/n) exp(i 2 pi (f + m F1)(n - 1) T2) D(f + m F1)``, m = 0..n-1:
    moving average over a T1 frame, decimation at its last T2 sample, n-fold hold."""
    f = np.asarray(f_hz, dtype=float)
    n = round(f2_hz / f1_hz)
    d0 = hold_response(f, f1_hz, f2_hz)
    out = np.empty((n,) + f.shape, dtype=complex)
    for m in range(n):
        fm = f + m * f1_hz
        out[m] = d0 * np.exp(2j * np.pi * fm * (n - 1) / f2_hz) * hold_response(fm, f1_hz, f2_hz)
    return out


def multirate_alias_responses(f_hz, params: CascadeParams, stage1_response=None) -> np.ndarray:
    """Alias-component responses from the T2-averaged input to the stage-2 input.

    The stage-2 input (T2 average of phi + u1) at frequency f collects the T2-averaged
    input ``A`` at ``f + m F1``, m = 0..n-1:
    ``Psi(f) = sum_m G_m(f) A(f + m F1)`` with

    ``G_m(f) = delta_m0 - T(f) D(f) exp(i 2 pi (f + m F1)(n - 1) T2) D(f + m F1)``

    where ``T = 1 - R1`` is stage 1's complementary sensitivity at F1 and D the hold
    response of :func:`hold_response` (moving average of n samples, decimation at the end
    of each T1 frame, integrator loop, n-fold hold; Vaidyanathan 1993, Eq. 4.1.9 for
    decimation, Sec. 10.2 for LPTV systems; derivation in docs/CONTROL.md).

    Parameters
    ----------
    f_hz : frequencies [Hz]; params : loops; stage1_response : complex array T(f) to use
        instead of ``1 - R1`` (T = 1 gives the inter-sampling signal phi - phi_bar).

    Returns
    -------
    complex ndarray of shape (n, len(f)) : G_m(f).
    """
    f = np.asarray(f_hz, dtype=float)
    if stage1_response is None:
        stage1_response = params.noise_transfer(1, f)
    out = -stage1_response * _hold_paths(f, params.f1_hz, params.f2_hz)
    out[0] += 1.0
    return out


def sine_response_lines(f0_hz: float, params: CascadeParams, amplitude: float = 1.0,
                        phase_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Spectral lines of the stage-2 residual (T2 frame averages) for the input
    ``a cos(2 pi f0 t + phase)`` in steady state, noise free (paper, Fig. "sinus").

    The component ``(a/2) exp(+-i (2 pi f0 t + phase))`` is averaged over the T2 frame
    ``[j T2, (j + 1) T2)`` (factor ``sinc(pi f0 T2) exp(+-i pi f0 T2)``) and leaves the
    cascade at ``+-f0 - m F1`` (folded into [-F2/2, F2/2)) with the alias response
    ``R2 G_m`` of :func:`multirate_alias_responses`: the support ``{+-f0 + m F1}``.

    Parameters
    ----------
    f0_hz : sine frequency [Hz]; params : loops; amplitude : a; phase_rad : phase [rad].

    Returns
    -------
    (frequencies [Hz], complex amplitudes c) : the residual is ``sum c exp(i 2 pi f t)``
    at the frame times ``t = j T2``; coincident lines are summed.
    """
    lines: dict[float, complex] = {}
    for sign in (1.0, -1.0):
        fs = sign * f0_hz
        a_in = 0.5 * amplitude * np.exp(1j * sign * phase_rad) * np.sinc(fs * params.t2_s) \
            * np.exp(1j * np.pi * fs * params.t2_s)
        for m in range(params.ratio):
            fo = np.array([fs - m * params.f1_hz])
            gain = (params.rejection(2, fo)
                    * multirate_alias_responses(fo, params)[m])[0]
            key = round(float(wrap_frequency(fo, params.f2_hz)[0]), 9)
            lines[key] = lines.get(key, 0.0) + gain * a_in
    freqs = np.array(sorted(lines))
    return freqs, np.array([lines[k] for k in freqs])


@dataclass(frozen=True)
class CascadePSDs:
    """Time-averaged two-sided PSDs [arb^2/Hz] of the CAO signals on ``f_hz`` (T2 domain).

    Attributes
    ----------
    f_hz : frequency grid on [-F2/2, F2/2] [Hz].
    input : continuous input PSD S(f).
    input_t2 : PSD of the T2-averaged, T2-sampled input.
    averaged_t1 : PSD of the T1-averaged input phi_bar, periodised and held at F2.
    intersampling : PSD of the T2-sampled inter-sampling signal phi - phi_bar.
    stage1_residual : perio(|R1|^2 S_phibar) |D|^2, stage-1 residual (turbulence).
    stage1_noise : perio(|N1|^2 s1 T1) |D|^2, stage-1 noise in the stage-1 residual.
    stage2_input : exact PSD of the stage-2 input phi_res1 (turbulence + stage-1 noise).
    intersampling_after_stage2 : |R2|^2 S_is.
    stage2_noise : |N2|^2 s2 T2, stage-2 noise in the residual.
    residual : exact (LPTV) PSD of the stage-2 residual, turbulence + both noises.
    residual_noise_free : exact residual, turbulence only.
    residual_decomposition : the paper's Eq. (3),
        ``|R2|^2 [S_is + perio(|R1|^2 S_phibar) + stage-1 noise] + stage-2 noise``.
    """

    f_hz: np.ndarray
    input: np.ndarray
    input_t2: np.ndarray
    averaged_t1: np.ndarray
    intersampling: np.ndarray
    stage1_residual: np.ndarray
    stage1_noise: np.ndarray
    stage2_input: np.ndarray
    intersampling_after_stage2: np.ndarray
    stage2_noise: np.ndarray
    residual: np.ndarray
    residual_noise_free: np.ndarray
    residual_decomposition: np.ndarray

    def variance(self, name: str) -> float:
        """Integral over [-F2/2, F2/2] of the PSD called ``name`` [arb^2]."""
        return integrate_psd(self.f_hz, getattr(self, name))


@dataclass(frozen=True)
class GainFreeSpectra:
    """Gain-independent factors of the cascade PSDs on a grid (computed once per tuning)."""

    f: np.ndarray
    s_a: np.ndarray        # (n, F): T2-averaged input PSD at f + m F1
    paths: np.ndarray      # (n, F): _hold_paths
    env: np.ndarray        # |D(f)|^2
    s_bar: np.ndarray      # T1-averaged input PSD (F1-periodic)


def gain_free_spectra(f, params: CascadeParams, psd) -> GainFreeSpectra:
    p = params
    s_a = np.stack([frame_averaged_psd(f + m * p.f1_hz, psd, p.t2_s) for m in range(p.ratio)])
    return GainFreeSpectra(f=f, s_a=s_a, paths=_hold_paths(f, p.f1_hz, p.f2_hz),
                            env=zoh_upsampling_envelope(f, p.f1_hz, p.f2_hz),
                            s_bar=frame_averaged_psd(f, psd, p.t1_s))


def stage2_input_parts(sp: GainFreeSpectra, p: CascadeParams):
    """(turbulence part, stage-1 noise part) of the exact time-averaged PSD of the stage-2
    input [arb^2/Hz]: ``sum_m |G_m|^2 S_a(f + m F1)`` and ``perio(|N1|^2 s1 T1)``.  They
    do not depend on the stage-2 controller (the stage-2 loop does not feed stage 1)."""
    t1 = p.noise_transfer(1, sp.f)
    g_m = -t1 * sp.paths
    g_m[0] += 1.0
    s_psi = np.sum(np.abs(g_m) ** 2 * sp.s_a, axis=0)
    s_noise1 = np.abs(t1) ** 2 * p.noise_var1 * p.t1_s * sp.env
    return s_psi, s_noise1


def exact_residual_parts(sp: GainFreeSpectra, p: CascadeParams):
    """(|R2|^2, stage-2 input PSD from turbulence, stage-1 noise PSD, stage-2 noise PSD)."""
    s_psi, s_noise1 = stage2_input_parts(sp, p)
    r2sq = np.abs(p.rejection(2, sp.f)) ** 2
    n2 = p.noise_transfer(2, sp.f)
    s_noise2 = np.abs(n2) ** 2 * p.noise_var2 * p.t2_s
    return r2sq, s_psi, s_noise1, s_noise2


def cascade_psds(f_hz, params: CascadeParams, psd) -> CascadePSDs:
    """All PSDs of the multi-rate decomposition of the CAO (paper, Sec. 2.2, Eq. 3).

    * T2-averaged input: ``S_a = frame_averaged_psd(S, T2)``;
    * T1-averaged input: ``S_phibar = frame_averaged_psd(S, T1)``;
    * inter-sampling (T2 samples of phi - phi_bar): ``sum_m |K_m|^2 S_a(f + m F1)``, K_m
      from :func:`multirate_alias_responses` with T = 1;
    * stage-1 residual held at F2: ``perio(|R1|^2 S_phibar)``, noise
      ``perio(|N1|^2 s1 T1)``;
    * exact residual: ``|R2|^2 sum_m |G_m|^2 S_a(f + m F1) + |R2|^2 perio(|N1|^2 s1 T1)
      + |N2|^2 s2 T2`` (time-averaged PSD of an LPTV system with stationary input;
      the two noises are white, independent of each other and of phi);
    * paper's decomposition: the same with ``sum_m |G_m|^2 S_a`` replaced by
      ``S_is + perio(|R1|^2 S_phibar)`` (cross-correlation of the two parts dropped).

    Parameters
    ----------
    f_hz : frequencies in [-F2/2, F2/2] [Hz] (see :func:`default_grid`);
    params : the loops; psd : callable continuous two-sided input PSD [arb^2/Hz].

    Returns
    -------
    CascadePSDs
    """
    f = np.asarray(f_hz, dtype=float)
    p = params
    sp = gain_free_spectra(f, p, psd)
    r2sq, s_psi, s_noise1, s_noise2 = exact_residual_parts(sp, p)
    k_m = -sp.paths
    k_m[0] += 1.0
    s_is = np.sum(np.abs(k_m) ** 2 * sp.s_a, axis=0)
    r1 = p.rejection(1, f)
    s_res1 = np.abs(r1) ** 2 * sp.s_bar * sp.env
    exact_free = r2sq * s_psi
    return CascadePSDs(
        f_hz=f,
        input=psd(f),
        input_t2=sp.s_a[0],
        averaged_t1=sp.s_bar * sp.env,
        intersampling=s_is,
        stage1_residual=s_res1,
        stage1_noise=s_noise1,
        stage2_input=s_psi + s_noise1,
        intersampling_after_stage2=r2sq * s_is,
        stage2_noise=s_noise2,
        residual=exact_free + r2sq * s_noise1 + s_noise2,
        residual_noise_free=exact_free,
        residual_decomposition=r2sq * (s_is + s_res1 + s_noise1) + s_noise2,
    )


@dataclass(frozen=True)
class DoubleIntegratorPSDs:
    """PSDs [arb^2/Hz] of the single-stage double integrator at F2 on ``f_hz``:
    T2-averaged input, noise-free residual, propagated noise, and their sum."""

    f_hz: np.ndarray
    input_t2: np.ndarray
    residual_noise_free: np.ndarray
    noise: np.ndarray
    residual: np.ndarray

    def variance(self, name: str) -> float:
        """Integral over the grid of the PSD called ``name`` [arb^2]."""
        return integrate_psd(self.f_hz, getattr(self, name))


def double_integrator_residual_parts(f, s_a, p: DoubleIntegratorParams):
    r = double_integrator_rtf(f, p.rate_hz, p.gain, p.alpha, p.delay_frames)
    nt = double_integrator_ntf(f, p.rate_hz, p.gain, p.alpha, p.delay_frames)
    return np.abs(r) ** 2 * s_a, np.abs(nt) ** 2 * p.noise_var / p.rate_hz


def double_integrator_psds(f_hz, params: DoubleIntegratorParams, psd) -> DoubleIntegratorPSDs:
    """Residual PSD of the double integrator, ``|R|^2 S_a + |N|^2 s T2``, with ``S_a`` the
    T2-averaged input PSD (a single-rate LTI loop; Madec 1999)."""
    f = np.asarray(f_hz, dtype=float)
    s_a = frame_averaged_psd(f, psd, 1.0 / params.rate_hz)
    free, noise = double_integrator_residual_parts(f, s_a, params)
    return DoubleIntegratorPSDs(f_hz=f, input_t2=s_a, residual_noise_free=free, noise=noise,
                                residual=free + noise)


def cascade_residual_variance(params: CascadeParams, psd, f_hz=None) -> float:
    """Exact residual variance after stage 2 [arb^2] (inf if a loop is unstable)."""
    if not cascade_is_stable(params):
        return np.inf
    f = default_grid(params.f1_hz, params.f2_hz, psd) if f_hz is None else f_hz
    return cascade_psds(f, params, psd).variance("residual")


def double_integrator_residual_variance(params: DoubleIntegratorParams, psd,
                                        f_hz=None) -> float:
    """Residual variance of the double integrator [arb^2] (inf if unstable)."""
    if not double_integrator_is_stable(params):
        return np.inf
    f = default_grid(params.rate_hz / 4, params.rate_hz, psd) if f_hz is None else f_hz
    return double_integrator_psds(f, params, psd).variance("residual")


@dataclass(frozen=True)
class AnalysisSummary:
    """The Sec. 2 numbers for one set of loops and one input spectrum [arb^2]."""

    cascade: CascadeParams
    double_integrator: DoubleIntegratorParams
    cutoff_hz: float
    var_input: float
    var_intersampling: float
    var_intersampling_decomposition: float
    var_intersampling_stage2: float
    var_residual_stage1: float
    var_stage2_input: float
    var_residual_cao: float
    var_residual_cao_noise_free: float
    var_residual_cao_decomposition: float
    var_residual_double_integrator: float
    var_residual_double_integrator_noise_free: float

    def to_dict(self) -> dict:
        """Plain dict (floats and the two parameter sets as dicts) for JSON output."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__
             if k not in ("cascade", "double_integrator")}
        d["cascade"] = {k: v for k, v in asdict(self.cascade).items()
                        if not (k.startswith("controller") and v is None)}
        d["double_integrator"] = asdict(self.double_integrator)
        return d


def analyze(params: CascadeParams, di: DoubleIntegratorParams, psd,
            f_hz=None) -> AnalysisSummary:
    """Variances of the Sec. 2 analysis for given loops and input PSD.

    ``var_intersampling`` is the paper's Eq. (4) with T1 (continuous-time inter-sampling
    signal); ``var_intersampling_decomposition`` the integral of the PSD of its T2 frame
    averages from the decomposition, which equals Eq. (4) minus the stage-2
    inter-sampling variance ``var_intersampling_stage2`` (Eq. 4 with T2).  The residual
    variances are those of the stage-2 frame averages (what the paper integrates over
    [-F2/2, F2/2]); ``var_residual_cao`` is exact, ``..._decomposition`` the paper's
    Eq. (3).
    """
    f = default_grid(params.f1_hz, params.f2_hz, psd) if f_hz is None else f_hz
    c = cascade_psds(f, params, psd)
    d = double_integrator_psds(f, di, psd)
    return AnalysisSummary(
        cascade=params, double_integrator=di,
        cutoff_hz=float(getattr(psd, "cutoff_hz", np.nan)),
        var_input=c.variance("input"),
        var_intersampling=intersampling_variance_sinc(psd, params.t1_s),
        var_intersampling_decomposition=c.variance("intersampling"),
        var_intersampling_stage2=intersampling_variance_sinc(psd, params.t2_s),
        var_residual_stage1=c.variance("stage1_residual") + c.variance("stage1_noise"),
        var_stage2_input=c.variance("stage2_input"),
        var_residual_cao=c.variance("residual"),
        var_residual_cao_noise_free=c.variance("residual_noise_free"),
        var_residual_cao_decomposition=c.variance("residual_decomposition"),
        var_residual_double_integrator=d.variance("residual"),
        var_residual_double_integrator_noise_free=d.variance("residual_noise_free"),
    )
