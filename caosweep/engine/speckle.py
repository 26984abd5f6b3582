"""Speckle lifetime: pixel-wise temporal autocorrelation of coronagraphic short exposures.

Method (paper Sec. 3.3, after Milli et al. 2016, "Speckle lifetime in XAO coronagraphic
images: temporal evolution of SPHERE coronagraphic images", Proc. SPIE 9909, 99094Z):
for each pixel ``p`` of an annulus (A1 = 2-5, A2 = 5-8, A3 = 12-15 lambda/D) the time
series ``x_p(t)`` of the coronagraphic intensity is taken, its mean is removed, and its
normalised temporal autocorrelation is computed,

    rho_p(tau) = [C_p(tau) / (T - tau)] / [C_p(0) / T],
    C_p(tau)   = sum_{t=0}^{T-1-tau} (x_p(t) - mu_p) (x_p(t + tau) - mu_p),

(``T`` frames, ``mu_p`` the mean over the run; each lag is normalised by its number of
pairs); the curves are averaged over the pixels of the annulus with a non-zero variance.
The *decorrelation time* of an annulus is the first lag at which the averaged curve falls
to ``1/e``, linearly interpolated between the two frames around the crossing
(:func:`decorrelation_time`); NaN if it stays above ``1/e`` up to the largest lag.

Streaming (memory independent of the run length): :class:`StreamingAutocorrelation` keeps,
per pixel, the sums of lagged products ``P(tau) = sum_t x(t) x(t + tau)`` for
``tau = 0 .. L`` (exact, all pairs of the run), the total ``S``, the first ``L`` frames and
the last ``L`` frames (ring of the latest block).  Frames are buffered in blocks of ``B``;
each full block is correlated with itself and the previous ``L`` frames by one real FFT
per pixel (zero-padded so the circular correlation is the linear one).  At the end the
mean-removed sums follow exactly from

    C(tau) = P(tau) - mu (S - tail_tau) - mu (S - head_tau) + (T - tau) mu^2,

with ``head_tau`` (``tail_tau``) the sum of the first (last) ``tau`` values.  Values are
shifted by a per-pixel constant (the mean of the first block) before accumulation, which
leaves ``C`` unchanged and avoids cancellation.  Memory: about ``4 L + B`` floats per pixel
whatever the run length (for the paper's run, 1768 pixels and L = B = 2000 frames: 0.14 GB;
a frame cube needs 0.14 GB per 2.5 s at 4 kHz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.fft

from caosweep.config import SystemConfig, apply_overrides
from caosweep.optics.science import ANNULI_LAMBDA_D, annulus_mask
from caosweep.params import config_overrides

#: Correlation level defining the decorrelation time (open choice: 1/e).
DECORRELATION_LEVEL = math.exp(-1.0)
#: Default largest lag of the curves [s] (covers ~3x the paper's 0.15-s stage-1 lifetime).
DEFAULT_MAX_LAG_S = 0.5
#: The paper's speckle-lifetime run (Sec. 3.3): r0 at 550 nm [m], wind-speed factor and
#: length of the analysed data [s].
PAPER_R0_M = 0.157
PAPER_WIND_SCALE = 1.5
PAPER_DURATION_S = 2.5
#: Pixels per FFT chunk (bounds the temporary complex arrays).
_PIXEL_CHUNK = 256


def decorrelation_time(lag_s: np.ndarray, correlation: np.ndarray,
                       level: float = DECORRELATION_LEVEL) -> float:
    """First lag at which ``correlation`` falls to ``level`` (default 1/e) [s].

    Linear interpolation between the last sample above ``level`` and the first at or
    below it; NaN if the curve never reaches ``level`` (or starts at or below it).

    Parameters
    ----------
    lag_s : (n_lags,) increasing lags [s], ``lag_s[0] = 0``.
    correlation : (n_lags,) normalised autocorrelation (``correlation[0] = 1``).
    level : the threshold.
    """
    lag = np.asarray(lag_s, dtype=np.float64)
    c = np.asarray(correlation, dtype=np.float64)
    if lag.shape != c.shape:
        raise ValueError(f"lag_s and correlation shapes differ: {lag.shape} vs {c.shape}")
    if c.size == 0 or not np.isfinite(c[0]) or c[0] <= level:
        return math.nan
    below = np.flatnonzero(~(c > level))             # NaN counts as "not above"
    if below.size == 0:
        return math.nan
    j = int(below[0])
    if not np.isfinite(c[j]):
        return math.nan
    c0, c1 = c[j - 1], c[j]
    return float(lag[j - 1] + (c0 - level) / (c0 - c1) * (lag[j] - lag[j - 1]))


@dataclass(frozen=True)
class TwoComponentFit:
    """Least-squares fit of ``rho(tau) = F exp(-tau / t_fast) + (1 - F) exp(-tau / t_slow)``
    (:func:`two_component_fit`): ``fast_fraction`` F, ``fast_time_s``, ``slow_time_s``
    [s] and ``rms_residual`` of the fit over the lags used (NaN when the curve cannot be
    fitted)."""

    fast_fraction: float
    fast_time_s: float
    slow_time_s: float
    rms_residual: float

    def summary(self) -> dict:
        """JSON-ready dict (NaN -> None)."""
        return {k: (None if not math.isfinite(v) else float(v))
                for k, v in (("fast_fraction", self.fast_fraction),
                             ("fast_time_s", self.fast_time_s),
                             ("slow_time_s", self.slow_time_s),
                             ("rms_residual", self.rms_residual))}


#: Lags used by :func:`two_component_fit`: at most this many, spaced geometrically.
TWO_COMPONENT_FIT_LAGS = 200


def _two_exp(tau, f, t_fast, t_slow):
    return f * np.exp(-tau / t_fast) + (1.0 - f) * np.exp(-tau / t_slow)


def two_component_fit(lag_s: np.ndarray, correlation: np.ndarray) -> TwoComponentFit:
    """Fast fraction and slow time of a speckle autocorrelation curve.

    Model (an open choice, docs/physics/speckle.md): a sum of a fast and a slow
    exponential with weights ``F`` and ``1 - F`` (so ``rho(0) = 1``), fitted by least
    squares (a grid of the two times with the closed-form best ``F`` for each, refined by
    scipy ``curve_fit``; ``0 <= F <= 1``, ``t_fast <= t_slow``) on up to
    :data:`TWO_COMPONENT_FIT_LAGS` lags spaced geometrically between the first and the
    largest lag, so that a component of a few frames and one of hundreds weigh alike.
    A curve made of a part that decorrelates within a few frames and a part that lasts
    (the paper's "a few ms" and "0.15 s") gives ``F`` = the fraction of the intensity
    variance in the fast part and ``t_slow`` = the slow part's 1/e time.  If the fitted
    times differ by less than 2x (or ``F`` is within 1e-3 of 0 or 1) the curve is one
    component: a single exponential is fitted instead and reported as ``F = 0`` with
    ``t_slow`` its time (``t_fast`` NaN).  NaN fields if fewer than 4 finite lags."""
    from scipy.optimize import curve_fit

    lag = np.asarray(lag_s, dtype=np.float64)
    c = np.asarray(correlation, dtype=np.float64)
    if lag.shape != c.shape:
        raise ValueError(f"lag_s and correlation shapes differ: {lag.shape} vs {c.shape}")
    nan = TwoComponentFit(math.nan, math.nan, math.nan, math.nan)
    n = lag.size
    if n < 5:
        return nan
    idx = np.unique(np.round(np.geomspace(1, n - 1, TWO_COMPONENT_FIT_LAGS)).astype(int))
    idx = idx[np.isfinite(c[idx])]
    if idx.size < 4:
        return nan
    x, y = lag[idx], c[idx]
    dt, span = float(lag[1] - lag[0]), float(lag[-1])

    def rms_of(f, tf, ts):
        return float(np.sqrt(np.mean((_two_exp(x, f, tf, ts) - y) ** 2)))

    # coarse start: for given times the model is linear in F (closed-form least squares)
    best, start = None, None
    for tf in np.geomspace(0.25 * dt, span, 40):
        for ts in np.geomspace(tf * 1.5, 100 * span, 40):
            ef, es = np.exp(-x / tf), np.exp(-x / ts)
            g = ef - es
            f = float(np.clip(np.dot(g, y - es) / max(np.dot(g, g), 1e-300), 0.0, 1.0))
            r = rms_of(f, tf, ts)
            if start is None or r < start[3]:
                start = (f, tf, ts, r)
    best = TwoComponentFit(start[0], start[1], start[2], start[3])
    try:
        # t_slow = t_fast + extra keeps the ordering with box bounds only
        (f, tf, extra), _ = curve_fit(
            lambda t, f, tf, extra: _two_exp(t, f, tf, tf + extra), x, y,
            p0=(start[0], start[1], start[2] - start[1]),
            bounds=([0.0, 0.05 * dt, 0.0], [1.0, 10 * span, 100 * span]), maxfev=4000)
        r = rms_of(f, tf, tf + extra)
        if r < best.rms_residual:
            best = TwoComponentFit(float(f), float(tf), float(tf + extra), r)
    except (RuntimeError, ValueError):
        pass
    if best is None:
        return nan
    if best.slow_time_s < 2.0 * best.fast_time_s or not 1e-3 < best.fast_fraction < 1 - 1e-3:
        # the two exponentials are not distinguishable: one component, reported as slow
        lo, hi = 0.05 * dt, 100 * span
        grid = np.geomspace(lo, hi, 400)                # start (and fallback) on a grid
        ts = float(grid[np.argmin([np.mean((np.exp(-x / t) - y) ** 2) for t in grid])])
        try:
            (ts_fit,), _ = curve_fit(lambda t, a: np.exp(-t / a), x, y,
                                     p0=(float(np.clip(ts, lo * 1.001, hi * 0.999)),),
                                     bounds=([lo], [hi]), maxfev=2000)
            if np.mean((np.exp(-x / ts_fit) - y) ** 2) <= np.mean((np.exp(-x / ts) - y) ** 2):
                ts = float(ts_fit)
        except (RuntimeError, ValueError):
            pass
        rms = float(np.sqrt(np.mean((np.exp(-x / ts) - y) ** 2)))
        return TwoComponentFit(0.0, math.nan, float(ts), rms)
    return best


class StreamingAutocorrelation:
    """Exact mean-removed temporal autocorrelation of many series, streamed in blocks.

    Push frames (one value per series) with :meth:`push`; :meth:`autocovariance_sums`
    and :meth:`correlation` give the result for everything pushed so far (module
    docstring for the method and its memory).

    Parameters
    ----------
    n_series : number of series (pixels).
    max_lag : largest lag L [frames].
    block : frames per FFT block B (default ``max(L, 64)``).
    """

    def __init__(self, n_series: int, max_lag: int, block: int | None = None):
        if n_series < 0 or max_lag < 0:
            raise ValueError("n_series and max_lag must be >= 0")
        self.n_series = int(n_series)
        self.max_lag = int(max_lag)
        self.block = int(block) if block is not None else max(self.max_lag, 64)
        if self.block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        n, L = self.n_series, self.max_lag
        self.n_frames = 0
        self._offset: np.ndarray | None = None
        self._buf = np.zeros((n, self.block))         # pending block
        self._n_buf = 0
        self._hist = np.zeros((n, 0))                 # last <= L processed frames
        self._head = np.zeros((n, L))                 # first L frames
        self._n_head = 0
        self._lagged = np.zeros((n, L + 1))           # P(tau)
        self._total = np.zeros(n)                     # S

    def push(self, frame: np.ndarray) -> None:
        """Add one frame: ``(n_series,)`` values, or ``(n_series, k)`` for k frames."""
        x = np.asarray(frame, dtype=np.float64)
        if x.ndim == 1:
            x = x[:, None]
        if x.shape[0] != self.n_series:
            raise ValueError(f"frame must have {self.n_series} values, got {x.shape[0]}")
        i = 0
        while i < x.shape[1]:
            take = min(self.block - self._n_buf, x.shape[1] - i)
            self._buf[:, self._n_buf:self._n_buf + take] = x[:, i:i + take]
            self._n_buf += take
            i += take
            if self._n_buf == self.block:
                self._flush()

    def _flush(self) -> None:
        nb = self._n_buf
        if nb == 0:
            return
        blk = self._buf[:, :nb]
        if self._offset is None:
            self._offset = blk.mean(axis=1)
        blk = blk - self._offset[:, None]
        L = self.max_lag
        if self._n_head < L:
            k = min(L - self._n_head, nb)
            self._head[:, self._n_head:self._n_head + k] = blk[:, :k]
            self._n_head += k
        h = self._hist.shape[1]
        y = np.concatenate([self._hist, blk], axis=1)         # (n, h + nb)
        n_fft = scipy.fft.next_fast_len(h + nb + L + 1, real=True)
        for a in range(0, self.n_series, _PIXEL_CHUNK):
            b = min(a + _PIXEL_CHUNK, self.n_series)
            w = np.zeros((b - a, h + nb))
            w[:, h:] = blk[a:b]
            fy = scipy.fft.rfft(y[a:b], n=n_fft, axis=1, workers=1)
            fw = scipy.fft.rfft(w, n=n_fft, axis=1, workers=1)
            # r[tau] = sum_i w[i] y[i - tau]: pairs whose later frame is in this block
            r = scipy.fft.irfft(fw * np.conj(fy), n=n_fft, axis=1, workers=1)
            self._lagged[a:b] += r[:, :L + 1]
        self._total += blk.sum(axis=1)
        self.n_frames += nb
        self._hist = y[:, max(0, y.shape[1] - L):].copy()
        self._n_buf = 0

    def autocovariance_sums(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean-removed sums ``C_p(tau)`` (n_series, L + 1) and the pair counts
        ``T - tau`` (L + 1,) of everything pushed so far; lags ``>= T`` are NaN / 0."""
        self._flush()
        T, L = self.n_frames, self.max_lag
        lags = np.arange(L + 1)
        counts = np.maximum(T - lags, 0)
        out = np.full((self.n_series, L + 1), np.nan)
        if T == 0:
            return out, counts
        mu = self._total / T
        n_head = min(L, T)
        zero = np.zeros((self.n_series, 1))
        head = np.concatenate([zero, np.cumsum(self._head[:, :n_head], axis=1)], axis=1)
        tail_vals = self._hist[:, ::-1][:, :n_head]            # last frames, newest first
        tail = np.concatenate([zero, np.cumsum(tail_vals, axis=1)], axis=1)
        m = min(L, T - 1) + 1                                   # lags with pairs
        s = self._total[:, None]
        c = (self._lagged[:, :m] - mu[:, None] * (s - tail[:, :m])
             - mu[:, None] * (s - head[:, :m]) + counts[:m] * mu[:, None] ** 2)
        out[:, :m] = c
        return out, counts

    def correlation(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalised autocorrelation ``rho_p(tau)`` (n_series, L + 1) and a mask of the
        series with non-zero variance (the others are NaN)."""
        c, counts = self.autocovariance_sums()
        T = self.n_frames
        var0 = c[:, 0] / T if T else np.full(self.n_series, np.nan)
        ok = np.isfinite(var0) & (var0 > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            rho = (c / np.where(counts > 0, counts, np.nan)) / var0[:, None]
        rho[~ok] = np.nan
        return rho, ok

    def mean_correlation(self) -> np.ndarray:
        """``rho_p(tau)`` averaged over the series with non-zero variance (L + 1,): the
        paper's estimator (each pixel's normalised curve, then the average)."""
        rho, ok = self.correlation()
        if not ok.any():
            return np.full(self.max_lag + 1, np.nan)
        return rho[ok].mean(axis=0)

    def pooled_correlation(self) -> np.ndarray:
        """Variance-weighted (pooled) autocorrelation (L + 1,):
        ``[sum_p C_p(tau) / (T - tau)] / [sum_p C_p(0) / T]`` over the series with non-zero
        variance.  Free of the ratio bias of :meth:`mean_correlation` for exponentially
        distributed speckle intensities (``docs/physics/speckle.md``)."""
        c, counts = self.autocovariance_sums()
        T = self.n_frames
        ok = np.isfinite(c[:, 0]) & (c[:, 0] > 0) if T else np.zeros(self.n_series, bool)
        if not ok.any():
            return np.full(self.max_lag + 1, np.nan)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (c[ok].sum(axis=0) / np.where(counts > 0, counts, np.nan)) / (
                c[ok, 0].sum() / T)


@dataclass
class SpeckleCurves:
    """Pixel-averaged temporal autocorrelation per annulus and decorrelation times.

    Attributes
    ----------
    lag_s : (n_lags,) lags [s] (multiples of ``frame_interval_s``).
    correlation : annulus name -> (n_lags,) pixel-averaged normalised autocorrelation
        (the paper's estimator).
    decorrelation_time_s : annulus name -> first 1/e crossing of ``correlation`` [s]
        (NaN if none).
    correlation_pooled : annulus name -> (n_lags,) variance-weighted autocorrelation
        (:meth:`StreamingAutocorrelation.pooled_correlation`).
    decorrelation_time_pooled_s : annulus name -> its first 1/e crossing [s].
    n_pixels : annulus name -> pixels used.
    n_frames : short exposures analysed.
    frame_interval_s : time between frames [s].
    annuli_lambda_d : annulus name -> (r_in, r_out) [lambda/D].
    """

    lag_s: np.ndarray
    correlation: dict[str, np.ndarray]
    decorrelation_time_s: dict[str, float]
    n_pixels: dict[str, int]
    n_frames: int
    frame_interval_s: float
    annuli_lambda_d: dict[str, tuple[float, float]] = field(default_factory=dict)
    correlation_pooled: dict[str, np.ndarray] = field(default_factory=dict)
    decorrelation_time_pooled_s: dict[str, float] = field(default_factory=dict)

    def two_component(self) -> dict[str, TwoComponentFit]:
        """Annulus name -> :func:`two_component_fit` of its pixel-averaged curve."""
        return {k: two_component_fit(self.lag_s, c) for k, c in self.correlation.items()}

    def summary(self) -> dict:
        """JSON-ready dict (NaN -> None)."""
        def f(x):
            return None if not math.isfinite(x) else float(x)

        return {"lag_s": [float(v) for v in self.lag_s],
                "correlation": {k: [f(v) for v in c] for k, c in self.correlation.items()},
                "decorrelation_time_s": {k: f(v) for k, v in
                                         self.decorrelation_time_s.items()},
                "correlation_pooled": {k: [f(v) for v in c]
                                       for k, c in self.correlation_pooled.items()},
                "decorrelation_time_pooled_s": {k: f(v) for k, v in
                                                self.decorrelation_time_pooled_s.items()},
                "n_pixels": dict(self.n_pixels), "n_frames": self.n_frames,
                "frame_interval_s": self.frame_interval_s,
                "annuli_lambda_d": {k: list(v) for k, v in self.annuli_lambda_d.items()}}


class SpeckleObserver:
    """Loop observer (``science_frame`` hook of :func:`caosweep.engine.loop.simulate`)
    streaming the coronagraphic intensity of the pixels of each annulus into a
    :class:`StreamingAutocorrelation`.

    Parameters
    ----------
    radius_lambda_d : (m, m) radius of each science pixel [lambda/D]
        (``camera.radius_lambda_d``).
    frame_interval_s : time between two science frames [s]
        (``science.psf_every_steps / stage2.rate_hz``).
    max_lag_s : largest lag [s].
    annuli : name -> (r_in, r_out) [lambda/D]; default the paper's A1, A2, A3.
    block_frames : FFT block size (default: the number of lags).
    """

    def __init__(self, radius_lambda_d: np.ndarray, frame_interval_s: float,
                 max_lag_s: float = DEFAULT_MAX_LAG_S,
                 annuli: dict[str, tuple[float, float]] | None = None,
                 block_frames: int | None = None):
        if not frame_interval_s > 0:
            raise ValueError(f"frame_interval_s must be > 0, got {frame_interval_s}")
        if not max_lag_s >= 0:
            raise ValueError(f"max_lag_s must be >= 0, got {max_lag_s}")
        self.frame_interval_s = float(frame_interval_s)
        self.max_lag = int(round(max_lag_s / frame_interval_s))
        self.annuli = dict(annuli if annuli is not None else ANNULI_LAMBDA_D)
        self._masks = {k: annulus_mask(radius_lambda_d, a, b)
                       for k, (a, b) in self.annuli.items()}
        for k, m in self._masks.items():
            if not m.any():
                raise ValueError(f"annulus {k} {self.annuli[k]} lambda/D has no pixel in "
                                 "the science field")
        self._acf = {k: StreamingAutocorrelation(int(m.sum()), self.max_lag, block_frames)
                     for k, m in self._masks.items()}
        self.last_step: int | None = None

    def science_frame(self, step: int, psf: np.ndarray, coro: np.ndarray) -> None:
        for k, m in self._masks.items():
            self._acf[k].push(coro[m])
        self.last_step = step

    def result(self) -> SpeckleCurves:
        """The curves and decorrelation times of the frames seen so far."""
        lag = np.arange(self.max_lag + 1) * self.frame_interval_s
        corr = {k: a.mean_correlation() for k, a in self._acf.items()}
        pooled = {k: a.pooled_correlation() for k, a in self._acf.items()}
        n_frames = next(iter(self._acf.values())).n_frames if self._acf else 0
        return SpeckleCurves(
            lag_s=lag, correlation=corr,
            decorrelation_time_s={k: decorrelation_time(lag, c) for k, c in corr.items()},
            n_pixels={k: a.n_series for k, a in self._acf.items()}, n_frames=n_frames,
            frame_interval_s=self.frame_interval_s, annuli_lambda_d=dict(self.annuli),
            correlation_pooled=pooled,
            decorrelation_time_pooled_s={k: decorrelation_time(lag, c)
                                         for k, c in pooled.items()})


def frozen_residual_law(amplitude: np.ndarray, pixel_m: float, psd, velocity_mps,
                        lag_s: np.ndarray, annuli: dict[str, tuple[float, float]] | None = None,
                        px_per_lambda_d: float = 2.0, oversample: int = 4
                        ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Speckle intensity autocorrelation of a frozen residual pattern (theory).

    A residual ``psi(x - v t)`` (a Gaussian pattern translated at ``v``, e.g. the
    servo-lag residual of a linear shift-invariant loop on one frozen layer,
    ``psi^(k) = R(k.v) phi^(k)``) gives, for a small phase behind a perfect coronagraph,
    the focal field ``a(f, t) = i int psi^(k) A^(f - k) exp(-2 pi i k.v t) dk``, so

        <a(f, t) a*(f, t + tau)> = C_f(tau) = int P_psi(k) |A^(f - k)|^2 e^(2 pi i k.v tau) dk

    and, ``a`` being circular Gaussian, the intensity correlation at pixel ``f`` is
    ``|C_f(tau)|^2 / C_f(0)^2`` (Goodman, *Statistical Optics*, Sec. 3.8).  For a flat
    ``P_psi`` this is ``gamma(v tau)^2`` (gamma the normalised pupil autocorrelation); a
    spectrum that varies across the ~1 lambda/D width of ``|A^|^2`` (the servo-lag residual
    ``|R|^2 ~ (k.v)^2``, zero on the line ``k.v = 0``) decorrelates faster.  Evaluated on
    the grid of the pupil FFT padded ``oversample`` times (spacing 1/(oversample D)),
    one FFT convolution per lag.

    Parameters
    ----------
    amplitude : (n, n) pupil amplitude; pixel_m : its pixel [m].
    psd : callable ``psd(kx_cpm, ky_cpm)`` -> the residual's spatial PSD (any units;
        cycles/m).
    velocity_mps : (v_x, v_y) [m/s] (x = columns).
    lag_s : (n_lags,) lags [s].
    annuli : name -> (r_in, r_out) [lambda/D] (default the paper's A1, A2, A3); pixels
        on the science grid of ``px_per_lambda_d`` (``oversample`` must be a multiple).

    Returns
    -------
    name -> (per-pixel average of the normalised correlation (the paper's estimator),
    variance-weighted (pooled) correlation), each (n_lags,), without the finite-run bias
    (:func:`finite_run_bias`).
    """
    amp = np.asarray(amplitude, dtype=np.float64)
    n = amp.shape[0]
    step = oversample / px_per_lambda_d
    if abs(step - round(step)) > 1e-9 or step < 1:
        raise ValueError("oversample must be a multiple of px_per_lambda_d")
    step = int(round(step))
    big = oversample * n
    f_cpm = np.fft.fftfreq(big, d=pixel_m)
    kx, ky = np.meshgrid(f_cpm, f_cpm)
    psf = np.abs(np.fft.fft2(amp, s=(big, big))) ** 2
    psf_hat = np.fft.fft2(psf)
    p = np.asarray(psd(kx, ky), dtype=np.float64)
    # pixel f at grid index (iy, ix): C_f = sum_k P(k) E(k) psf(f - k) = (psf * (P E))(f)
    f_ld = np.fft.fftfreq(big, d=1.0 / big) / oversample         # lambda/D on the grid
    fx, fy = np.meshgrid(f_ld, f_ld)
    r = np.hypot(fx, fy)
    on_science = (np.abs(np.round(fx * oversample)) % step == 0) & \
        (np.abs(np.round(fy * oversample)) % step == 0)
    annuli = dict(annuli if annuli is not None else ANNULI_LAMBDA_D)
    masks = {k: on_science & (r >= a) & (r < b) for k, (a, b) in annuli.items()}
    vx, vy = (float(v) for v in velocity_mps)
    phase = kx * vx + ky * vy                                      # k.v [Hz]
    lag = np.asarray(lag_s, dtype=np.float64)
    c = {k: np.empty((int(m.sum()), lag.size), dtype=np.complex128) for k, m in masks.items()}
    for j, tau in enumerate(lag):
        conv = np.fft.ifft2(psf_hat * np.fft.fft2(p * np.exp(2j * np.pi * phase * tau)))
        for k, m in masks.items():
            c[k][:, j] = conv[m]
    out = {}
    for k, cf in c.items():
        i2 = np.abs(cf) ** 2
        out[k] = ((i2 / i2[:, :1]).mean(axis=0), i2.sum(axis=0) / i2[:, 0].sum())
    return out


def lowpassed_atmosphere(atm, cutoff_cpm: float):
    """A copy of the frozen-flow atmosphere ``atm`` whose periodic screens keep only the
    Fourier components with ``|k_x|, |k_y| < cutoff_cpm`` [cycles/m] (exact: the screens
    are periodic).  With ``cutoff_cpm = 1 / (2 d)`` (d the SH pitch) the WFS has nothing
    to alias: a perfect anti-aliasing filter on the turbulence (which also removes the
    fitting error, beyond the DM cut-off); used by the speckle-lifetime experiments
    (``benchmarks/speckle_causes.py``, ``docs/physics/speckle.md``)."""
    from caosweep.optics.atmosphere import FrozenFlowAtmosphere

    s = np.asarray(atm.screens_opd_m, dtype=np.float64)
    f = np.fft.fftfreq(s.shape[-1], d=atm.pixel_m)
    keep = (np.abs(f)[None, :] < cutoff_cpm) & (np.abs(f)[:, None] < cutoff_cpm)
    filt = np.real(np.fft.ifft2(np.fft.fft2(s, axes=(-2, -1)) * keep, axes=(-2, -1)))
    return FrozenFlowAtmosphere.from_screens(filt, atm.pupil_px, atm.pixel_m,
                                             atm.velocity_mps, atm.r0_m, atm.L0_m,
                                             atm.layer_weights, atm.altitude_m)


def finite_run_bias(correlation: np.ndarray, n_frames: int) -> np.ndarray:
    """Expected value of the mean-removed estimator for a true correlation ``rho``
    (sampled every frame, all lags up to where it has decayed) over ``n_frames`` frames:
    ``(rho - S/T) / (1 - S/T)``, ``S = 1 + 2 sum_{tau >= 1} rho`` (Priestley 1981,
    Sec. 5.3; the form the frozen-flow tests confirm)."""
    rho = np.asarray(correlation, dtype=np.float64)
    s = 1.0 + 2.0 * np.sum(rho[1:])
    b = s / n_frames
    return (rho - b) / (1.0 - b)


def science_radius_lambda_d(cfg: SystemConfig) -> np.ndarray:
    """(m, m) radius map of the science camera of ``cfg`` [lambda/D] (the same geometry
    as the loop's camera: :func:`caosweep.optics.science.make_science_camera`)."""
    from caosweep.optics.pupil import make_pupil
    from caosweep.optics.science import make_science_camera

    tel, sci = cfg.telescope, cfg.science
    pupil = make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px)
    cam = make_science_camera(pupil, sci.wavelength_m, sci.sampling_px_per_lambda_d,
                              sci.field_lambda_d)
    return cam.radius_lambda_d


def make_speckle_observer(cfg: SystemConfig, max_lag_s: float = DEFAULT_MAX_LAG_S,
                          block_frames: int | None = None) -> SpeckleObserver:
    """A :class:`SpeckleObserver` for the science frames of a run of ``cfg`` (cadence
    ``science.psf_every_steps`` stage-2 steps); usable by the sweep as an optional
    per-job output."""
    return SpeckleObserver(science_radius_lambda_d(cfg),
                           cfg.science.psf_every_steps * cfg.step_s, max_lag_s,
                           block_frames=block_frames)


def speckle_run_config(cfg: SystemConfig, stages: int, duration_s: float = PAPER_DURATION_S,
                       every_steps: int = 1, r0_m: float | None = PAPER_R0_M,
                       wind_scale: float | None = PAPER_WIND_SCALE) -> SystemConfig:
    """The configuration of the paper's speckle-lifetime run (Sec. 3.3) from ``cfg``:
    r0 = 0.157 m, wind x 1.5 (None keeps ``cfg``'s values), ``duration_s`` of analysed
    frames after the burn-in (``run.duration_s = burn-in + duration_s``), a science frame
    every ``every_steps`` stage-2 steps (1 = 4 kHz), and ``stages`` (1 or 2)."""
    if not duration_s > 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s}")
    given = {"stages": stages, "r0": r0_m}          # job parameters (caosweep.params)
    o = config_overrides({k: v for k, v in given.items() if v is not None})
    o.update({"run.duration_s": cfg.run.burn_in_s + duration_s,
              "science.psf_every_steps": every_steps})
    if wind_scale is not None:
        o["atmosphere.wind_scale"] = wind_scale
    return apply_overrides(cfg, o)


def run_speckle(cfg: SystemConfig, max_lag_s: float = DEFAULT_MAX_LAG_S, calibration=None,
                cache_dir=None, progress=None):
    """Run ``cfg`` with a :class:`SpeckleObserver`; return ``(SpeckleCurves, JobResult)``.
    Raises RuntimeError if the loop diverges."""
    from caosweep.engine.loop import simulate

    obs = make_speckle_observer(cfg, max_lag_s)
    res = simulate(cfg, calibration=calibration, cache_dir=cache_dir, observer=obs,
                   progress=progress)
    if res.status != "ok":
        raise RuntimeError(f"speckle run (stages = {cfg.run.stages}): {res.status} "
                           f"({res.message})")
    return obs.result(), res


def speckle_arrays(curves: SpeckleCurves) -> dict[str, np.ndarray]:
    """Plain arrays for a results file: ``speckle_lag_s`` (n_lags,), ``speckle_corr``
    (n_annuli, n_lags) in the order of ``speckle_annuli``, ``speckle_corr_pooled``
    (n_annuli, n_lags), ``speckle_annuli`` (n_annuli,) names,
    ``speckle_annuli_lambda_d`` (n_annuli, 2), ``decorrelation_time_s`` (n_annuli,),
    ``decorrelation_time_pooled_s`` (n_annuli,), ``speckle_n_pixels`` (n_annuli,)."""
    names = list(curves.correlation)
    return {"speckle_lag_s": np.asarray(curves.lag_s, dtype=np.float64),
            "speckle_corr": np.vstack([curves.correlation[k] for k in names])
            if names else np.zeros((0, curves.lag_s.size)),
            "speckle_corr_pooled": np.vstack([curves.correlation_pooled[k] for k in names])
            if names and curves.correlation_pooled else np.full((len(names),
                                                                  curves.lag_s.size), np.nan),
            "speckle_annuli": np.asarray(names, dtype=str),
            "speckle_annuli_lambda_d": np.asarray([curves.annuli_lambda_d.get(k, (np.nan,
                                                                                 np.nan))
                                                   for k in names], dtype=np.float64
                                                  ).reshape(len(names), 2),
            "decorrelation_time_s": np.asarray([curves.decorrelation_time_s[k]
                                                for k in names], dtype=np.float64),
            "decorrelation_time_pooled_s": np.asarray(
                [curves.decorrelation_time_pooled_s.get(k, np.nan) for k in names],
                dtype=np.float64),
            "speckle_n_pixels": np.asarray([curves.n_pixels[k] for k in names],
                                           dtype=np.int64)}
