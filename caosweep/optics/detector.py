"""Detector noise shared by the wavefront sensors (Shack-Hartmann and pyramid).

A WFS detector pixel that receives a mean of ``N`` detected photo-electrons (quantum
efficiency already applied upstream) records ``Poisson(N) + Normal(0, ron_e^2)`` electrons:
photon (shot) noise is Poissonian (e.g. Hardy 1998, *Adaptive Optics for Astronomical
Telescopes*, ch. 5; Rousset 1999, "Wave-front sensors", in *Adaptive Optics in Astronomy*,
ed. Roddier, ch. 5) and the
read-out noise is additive, zero-mean Gaussian, independent from pixel to pixel.

Two streams of draws, one law: by default :func:`poisson_normal_lanes` (uniforms from the
vectorised xoshiro256+ lanes of :mod:`caosweep.optics.lanes`, seeded at each call from the
caller's numpy Generator; docs/PERFORMANCE.md, issue 21's fourth pass), and with
``numpy_stream=True`` :func:`poisson_normal_numba`, whose draws are those numpy's own
``poisson`` and ``normal`` would make from the Generator's stream.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .lanes import (
    add_box_muller,
    exp_fast,
    fill_unit_doubles,
    lane_state,
    log_fast,
    sincos_turn,
)

#: Below this mean the Poisson draw is by inversion of the CDF from one uniform (its cost
#: grows with the mean: ~25 ns at 10, ~40 ns at 30); from it on by numpy's own algorithm,
#: PTRS (:func:`_poisson_ptrs`, ~40 ns at any mean).  Must stay well below 745, where
#: exp(-lam) underflows.
POISSON_INVERSION_MAX = 30.0
#: 1 / k for the inversion's pmf recursion (a multiply instead of a divide: 2x faster);
#: its length bounds the search (P(X >= 4096) underflows for any mean below 30).
_INV_K = np.concatenate([[0.0], 1.0 / np.arange(1, 4096, dtype=np.float64)])
#: From this many pixels on (a SH frame, not a pyramid frame), :func:`add_detector_noise`
#: takes its uniforms from numpy's bulk ``rng.random(m)`` (~2.5 ns each against ~7 ns for
#: one call from numba; a fixed ~10 us to save and restore the generator's state).
BULK_UNIFORMS_MIN = 4096
#: numpy's largest accepted Poisson mean (``rng.poisson`` raises ValueError above it).
POISSON_LAM_MAX = float(np.iinfo(np.int64).max - np.sqrt(np.iinfo(np.int64).max) * 10)
#: Stirling-series coefficients of numpy's ``random_loggam`` (distributions.c).
_LOGGAM_A = np.array([8.333333333333333e-02, -2.777777777777778e-03,
                      7.936507936507937e-04, -5.952380952380952e-04,
                      8.417508417508418e-04, -1.917526917526918e-03,
                      6.410256410256410e-03, -2.955065359477124e-02,
                      1.796443723688307e-01, -1.39243221690590e+00])


@njit(inline="always")
def _loggam(x):
    """log Gamma(x) for x >= 1, numpy's ``random_loggam`` (Stirling series, shifted to
    x >= 7 by recursion) line for line."""
    a = _LOGGAM_A
    if x == 1.0 or x == 2.0:
        return 0.0
    n = int(7 - x) if x < 7.0 else 0
    x0 = x + n
    x2 = (1.0 / x0) * (1.0 / x0)
    gl0 = a[9]
    for k in range(9):
        gl0 *= x2
        gl0 += a[8 - k]
    gl = gl0 / x0 + 0.5 * 1.8378770664093453 + (x0 - 0.5) * np.log(x0) - x0
    if x < 7.0:
        for _ in range(n):
            gl = gl - np.log(x0 - 1.0)
            x0 = x0 - 1.0
    return gl


@njit(inline="always")
def _poisson_ptrs(rng, lam):
    """Poisson(lam) for lam >= 10 by transformed rejection with squeeze (PTRS; Hoermann
    1993, Insurance Math. Econom. 12, 39), numpy's ``random_poisson_ptrs`` line for line
    (same uniforms, same arithmetic: the same draws, tested), except that the constants
    of the rare slow path are computed only there.  (numba's own port truncates instead
    of flooring the candidate, which lets a negative candidate through as 0.)"""
    slam = np.sqrt(lam)
    b = 0.931 + 2.53 * slam
    a = -0.059 + 0.02483 * b
    vr = 0.9277 - 3.6224 / (b - 2)
    while True:
        u = rng.random() - 0.5
        v = rng.random()
        us = 0.5 - abs(u)
        k = np.int64(np.floor((2 * a / us + b) * u + lam + 0.43))
        if us >= 0.07 and v <= vr:
            return k
        if k < 0 or (us < 0.013 and v > us):
            continue
        inv_alpha = 1.1239 + 1.1328 / (b - 3.4)
        if (np.log(v) + np.log(inv_alpha) - np.log(a / (us * us) + b)
                <= -lam + k * np.log(lam) - _loggam(k + 1.0)):
            return k


@njit(inline="always")
def _poisson_ptrs_buffer(u, pos, lam, offset):
    """:func:`_poisson_ptrs` taking its uniforms from ``u[pos:] - offset``: returns
    ``(k, pos)`` after the draw, or ``(-1, pos)`` if ``u`` ran out.  ``offset`` 0 for
    uniforms in [0, 1) (numpy's), 1 for the ``[1, 2)`` lane doubles of ``lanes.py``; both
    subtractions are exact (Sterbenz), so ``u - 1 - 0.5`` is ``u - 1.5`` bit for bit.
    ``uu = -0.5`` exactly (probability 2^-52, where the hat's ``a / us`` divides by
    zero) is rejected and redrawn."""
    slam = np.sqrt(lam)
    b = 0.931 + 2.53 * slam
    a = -0.059 + 0.02483 * b
    vr = 0.9277 - 3.6224 / (b - 2)
    while True:
        if pos + 2 > u.size:
            return -1, pos
        uu = (u[pos] - offset) - 0.5
        v = u[pos + 1] - offset
        pos += 2
        us = 0.5 - abs(uu)
        if us == 0.0:
            continue
        k = np.int64(np.floor((2 * a / us + b) * uu + lam + 0.43))
        if us >= 0.07 and v <= vr:
            return k, pos
        if k < 0 or (us < 0.013 and v > us):
            continue
        inv_alpha = 1.1239 + 1.1328 / (b - 3.4)
        if (np.log(v) + np.log(inv_alpha) - np.log(a / (us * us) + b)
                <= -lam + k * np.log(lam) - _loggam(k + 1.0)):
            return k, pos


@njit(inline="always")
def _inverse_cdf_draw(u, v, p0, inv_k, k_max):
    """Poisson(v) by inversion of its CDF from the uniform ``u`` (``p0 = exp(-v)``): the
    first four terms without branches (the data-dependent exit of the search costs a
    mispredicted branch, ~7 ns, at every pixel otherwise), then the sequential search."""
    c0 = p0
    p1 = p0 * (v * inv_k[1])
    c1 = c0 + p1
    p2 = p1 * (v * inv_k[2])
    c2 = c1 + p2
    p3 = p2 * (v * inv_k[3])
    c3 = c2 + p3
    k = np.int64(u > c0) + np.int64(u > c1) + np.int64(u > c2) + np.int64(u > c3)
    if k == 4:
        k = 3
        pk = p3
        cdf = c3
        while u > cdf and pk > 0.0 and k < k_max:
            k += 1
            pk *= v * inv_k[k]
            cdf += pk
    return k


@njit(cache=True)
def poisson_buffer_numba(lam, exp_neg_lam, u, out):
    """The Poisson stage of :func:`poisson_normal_numba` (without the fast path's Gaussian
    branch) with its uniforms taken in order from ``u`` (numpy's bulk ``rng.random(m)``:
    the same doubles the one-at-a-time calls would return) instead of from the generator:
    the same draws.  Returns the number of uniforms used, or -1 if ``u`` ran out (``out``
    then incomplete).  ``lam`` must be valid (finite, >= 0, <= :data:`POISSON_LAM_MAX`)."""
    inv_k = _INV_K
    k_max = inv_k.size - 1
    pos = 0
    m = u.size
    for i in range(lam.size):
        v = lam[i]
        if v < POISSON_INVERSION_MAX:
            if pos >= m:
                return -1
            out[i] = _inverse_cdf_draw(u[pos], v, exp_neg_lam[i], inv_k, k_max)
            pos += 1
        else:
            k, pos = _poisson_ptrs_buffer(u, pos, v, 0.0)
            if k < 0:
                return -1
            out[i] = k
    return pos


@njit(cache=True)
def add_read_noise_numba(out, ron_e, rng):
    """``out[i] += ron_e N(0, 1)`` in index order (numba's port of numpy's ziggurat)."""
    for i in range(out.size):
        out[i] += ron_e * rng.standard_normal()


@njit(cache=True)
def poisson_normal_numba(lam, exp_neg_lam, ron_e, rng, out, gaussian_above_e=0.0):
    """``out[i] = Poisson(lam[i]) + ron_e N(0, 1)``, all Poisson draws first, then (if
    ``ron_e > 0``) all normal draws, in index order from ``rng`` (a numpy Generator).

    ``gaussian_above_e > 0`` (the fast path only, docs/FASTPATH.md): a mean at or above it
    gets ``lam + sqrt(lam) N(0, 1)`` instead of a Poisson draw (the normal approximation of
    the Poisson law: same mean and variance, skewness ``lam**-0.5``).

    A mean below :data:`POISSON_INVERSION_MAX` is drawn by inversion of its CDF by sequential
    search (Devroye 1986, *Non-Uniform Random Variate Generation*, chs. III and X): one uniform
    ``u`` and the smallest ``k`` with ``F(k) = sum_{j<=k} e^-lam lam^j / j! >= u``, the pmf by
    the recursion ``p_j = p_{j-1} lam (1 / j)`` from ``p_0 = exp_neg_lam[i]``; a larger mean by
    :func:`_poisson_ptrs` (numpy's PTRS).  The normals are numba's port of numpy's ziggurat, so
    those stages consume the bit stream exactly as numpy's ``poisson`` and ``normal`` would.
    Returns 0, or 1 (a mean not finite or negative) / 2 (above :data:`POISSON_LAM_MAX`), in
    which case ``rng`` has not been used.

    1-D float64 arrays of one length; ``exp_neg_lam = exp(-lam)``.
    """
    n = lam.size
    inv_k = _INV_K
    k_max = inv_k.size - 1
    for i in range(n):
        v = lam[i]
        if not (v >= 0.0 and v < np.inf):
            return 1
        if v > POISSON_LAM_MAX:
            return 2
    for i in range(n):
        v = lam[i]
        if gaussian_above_e > 0.0 and v >= gaussian_above_e:
            out[i] = v + np.sqrt(v) * rng.standard_normal()
        elif v < POISSON_INVERSION_MAX:
            out[i] = _inverse_cdf_draw(rng.random(), v, exp_neg_lam[i], inv_k, k_max)
        else:
            out[i] = _poisson_ptrs(rng, v)
    if ron_e > 0.0:
        for i in range(n):
            out[i] += ron_e * rng.standard_normal()
    return 0


#: Terms of the CDF the vectorised first pass of :func:`poisson_normal_lanes` sums for
#: every faint pixel (``k < INVERSION_TERMS`` found there; beyond, the scalar search goes
#: on from that term).
INVERSION_TERMS = 12


@njit(cache=True, error_model="numpy")
def _inversion_first_terms(lam, d, out):
    """Vectorised, branch-free: for each pixel the inversion of the Poisson CDF from the
    uniform ``d[i] - 1`` over its first :data:`INVERSION_TERMS` terms (``p_0 =
    exp(-lam)`` by :func:`~caosweep.optics.lanes.exp_fast`, ``p_j = p_{j-1} lam / j``):
    ``out[i]`` = the number of those CDF values below the uniform (the draw), or -1 when
    all are (the search goes on in the caller).  Means at or above
    :data:`POISSON_INVERSION_MAX` give values the caller overwrites.  One store stream
    (storing the last term and CDF value too, for the search to resume, made the pass
    1-3x slower depending on the arrays' addresses)."""
    inv_k = _INV_K
    for i in range(lam.size):
        v = min(lam[i], POISSON_INVERSION_MAX)
        u = d[i] - 1.0
        p = exp_fast(-v)
        c = p
        k = 1.0 if u > c else 0.0
        for j in range(1, INVERSION_TERMS):
            p = p * (v * inv_k[j])
            c = c + p
            k += 1.0 if u > c else 0.0
        out[i] = -1.0 if k == INVERSION_TERMS else k


@njit(cache=True)
def poisson_normal_lanes(lam, ron_e, state, out, gaussian_above_e=0.0):
    """``out[i] = Poisson(lam[i]) + ron_e N(0, 1)`` as :func:`poisson_normal_numba` (the
    same algorithms: inversion of the CDF below :data:`POISSON_INVERSION_MAX`, PTRS above,
    the fast path's ``lam + sqrt(lam) N(0, 1)`` at or above ``gaussian_above_e > 0``), with
    the uniforms from the vectorised xoshiro256+ lanes ``state``
    (:mod:`caosweep.optics.lanes`, advanced in place) instead of numpy's generator, the
    inversion's first :data:`INVERSION_TERMS` terms in a vectorised pass
    (:func:`_inversion_first_terms`) and the read noise by a vectorised Box-Muller
    transform (:func:`~caosweep.optics.lanes.add_box_muller`).  The same laws, other
    draws.

    Uniforms: one lane value per pixel for the inversion (value ``i`` for pixel ``i``,
    drawn for every pixel), then a buffer of ``3 n_bright + 64`` values (``n_bright``: the
    pixels drawn by PTRS or the Gaussian branch) taken in pixel order, refilled from the
    lanes if PTRS's rejections exhaust it; the read noise then takes ``2 ceil(n / 2)`` new
    values.  Returns 0, or 1 (a mean not finite or negative) / 2 (above
    :data:`POISSON_LAM_MAX`), in which case ``state`` has not been used.  1-D float64
    ``lam`` and ``out`` of one length."""
    n = lam.size
    inv_k = _INV_K
    k_max = inv_k.size - 1
    n_big = 0
    for i in range(n):
        v = lam[i]
        if not (v >= 0.0 and v < np.inf):
            return 1
        if v > POISSON_LAM_MAX:
            return 2
        if v >= POISSON_INVERSION_MAX or (gaussian_above_e > 0.0 and v >= gaussian_above_e):
            n_big += 1
    d = np.empty(n)
    fill_unit_doubles(state, d)
    _inversion_first_terms(lam, d, out)
    m = 3 * n_big + 64
    e = np.empty(m)
    if n_big:
        fill_unit_doubles(state, e)
    pos = 0
    gauss = gaussian_above_e if gaussian_above_e > 0.0 else np.inf
    for i in range(n):
        v = lam[i]
        if out[i] >= 0.0 and v < POISSON_INVERSION_MAX and v < gauss:
            continue                            # drawn by the vectorised pass (most pixels)
        if v >= gauss:
            if pos + 2 > m:
                fill_unit_doubles(state, e)
                pos = 0
            u1 = 2.0 - e[pos]
            s, c = sincos_turn(e[pos + 1] - 1.0)
            pos += 2
            out[i] = v + np.sqrt(v) * (np.sqrt(-2.0 * log_fast(u1)) * c)
        elif v < POISSON_INVERSION_MAX:         # the sequential search, from k = 0
            u = d[i] - 1.0
            k = 0
            p = exp_fast(-v)
            c = p
            while u > c and p > 0.0 and k < k_max:
                k += 1
                p *= v * inv_k[k]
                c += p
            out[i] = k
        else:
            while True:                         # PTRS, refilling the buffer if it runs out
                k, pos = _poisson_ptrs_buffer(e, pos, v, 1.0)
                if k >= 0:
                    break
                fill_unit_doubles(state, e)
                pos = 0
            out[i] = k
    if ron_e > 0.0:
        dn = np.empty(n + (n % 2))
        fill_unit_doubles(state, dn)
        add_box_muller(dn, ron_e, out)
    return 0


def add_detector_noise(photons: np.ndarray, ron_e: float,
                       rng: np.random.Generator | None,
                       gaussian_above_e: float = 0.0, numpy_stream: bool = False
                       ) -> np.ndarray:
    """Detector frame [e-] from expected detected photo-electrons per pixel.

    Implements ``e = Poisson(photons) + N(0, ron_e^2)`` per pixel, independently
    (Poisson photon noise plus Gaussian read-out noise; Rousset 1999, ch. 5), by
    :func:`poisson_normal_lanes`: the uniforms from vectorised xoshiro256+ lanes seeded
    from ``rng`` (``rng`` advances by :data:`~caosweep.optics.lanes.N_LANES` x 4 raw
    64-bit values per call), the read noise by a vectorised Box-Muller transform.
    ``numpy_stream=True``: the draws of :func:`poisson_normal_numba` instead, which
    consume ``rng``'s own stream as numpy's ``poisson`` and ``normal`` would (same
    algorithms as the default, ~1.7x slower on a SH frame; issue 21).

    Parameters
    ----------
    photons : array_like
        Expected number of detected photo-electrons per pixel (QE applied upstream),
        any shape, must be >= 0 and finite when ``rng`` is given.
    ron_e : float
        Read-out noise standard deviation [e- rms per pixel], >= 0.
    rng : numpy.random.Generator or None
        Source of randomness; ``None`` means noiseless (a float64 copy of ``photons``).
    gaussian_above_e : float
        0 (default): Poisson everywhere.  > 0 (the fast path): pixels whose mean is at
        least this get Gaussian photon noise ``N(lam, lam)`` (see
        :func:`poisson_normal_numba`).

    Returns
    -------
    numpy.ndarray
        New float64 array of the same shape, in electrons.  The input is not modified.
    """
    lam = np.asarray(photons, dtype=np.float64)
    if ron_e < 0:
        raise ValueError(f"ron_e must be >= 0, got {ron_e}")
    if rng is None:
        return lam.copy()
    flat = np.ascontiguousarray(lam).ravel()
    out = np.empty(flat.shape)
    if not numpy_stream:
        before = rng.bit_generator.state
        status = poisson_normal_lanes(flat, float(ron_e), lane_state(rng), out,
                                      float(gaussian_above_e))
        if status:
            rng.bit_generator.state = before           # invalid means: rng untouched
            _raise_for(status)
        return out.reshape(lam.shape)
    with np.errstate(invalid="ignore", over="ignore"):
        p0 = np.exp(-flat)                      # numpy's vectorised exp: 5x numba's scalar
    if (flat.size >= BULK_UNIFORMS_MIN and gaussian_above_e == 0
            and type(rng.bit_generator) is np.random.PCG64
            and _poisson_bulk(flat, p0, rng, out)):
        if ron_e > 0:
            add_read_noise_numba(out, float(ron_e), rng)
        return out.reshape(lam.shape)
    status = poisson_normal_numba(flat, p0, float(ron_e), rng, out, float(gaussian_above_e))
    _raise_for(status)
    return out.reshape(lam.shape)


def _raise_for(status: int) -> None:
    if status == 1:
        raise ValueError("photons must be finite and >= 0")
    if status == 2:
        raise ValueError("photons: a mean above the Poisson limit (~9.2e18)")


def _poisson_bulk(flat: np.ndarray, p0: np.ndarray, rng: np.random.Generator,
                  out: np.ndarray) -> bool:
    """The Poisson stage with numpy's bulk uniforms (:func:`poisson_buffer_numba`), for a
    PCG64 generator: the uniforms are drawn ahead (one per faint pixel, ~2.2 per bright
    one for PTRS, plus a margin), the generator is then put back to its state before and
    advanced by exactly the number used, so it ends where the one-at-a-time draws would
    have left it (the same draws and the same state: tested).  False, with ``rng``
    untouched, for invalid means (the caller's kernel then reports them) or if the
    uniforms ran out."""
    if not (np.isfinite(flat).all() and flat.min() >= 0 and flat.max() <= POISSON_LAM_MAX):
        return False
    n_big = int(np.count_nonzero(flat >= POISSON_INVERSION_MAX))
    bg = rng.bit_generator
    state = bg.state
    u = rng.random(flat.size + 2 * n_big + n_big // 2 + 64)
    used = poisson_buffer_numba(flat, p0, u, out)
    bg.state = state
    if used < 0:
        return False
    bg.advance(used)
    if state["has_uint32"]:                 # advance() drops the buffered 32-bit half
        st = bg.state
        st["has_uint32"], st["uinteger"] = state["has_uint32"], state["uinteger"]
        bg.state = st
    return True


def add_detector_noise_reference(photons: np.ndarray, ron_e: float,
                                 rng: np.random.Generator) -> np.ndarray:
    """Plain numpy version of :func:`add_detector_noise` with noise (the law it must
    follow; tests compare the two statistically): ``rng.poisson`` then ``rng.normal``."""
    lam = np.asarray(photons, dtype=np.float64)
    out = rng.poisson(lam).astype(np.float64)
    if ron_e > 0:
        out += rng.normal(0.0, ron_e, size=lam.shape)
    return out
