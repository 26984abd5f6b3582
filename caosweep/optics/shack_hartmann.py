"""Diffractive Shack-Hartmann wavefront sensor (stage 1 of the paper: 36x36 subapertures,
6x6 detector pixels each, 216x216 px detector; Table 1 of
``cascade-ao-contrast-paper.tex``).

Model (details, choices and their accuracy in ``docs/physics/shack_hartmann.md``):

* Each lenslet of side ``d`` forms the Fraunhofer image of its part of the pupil field
  ``A exp(2 pi i opd / lambda)`` (Goodman, *Introduction to Fourier Optics*, ch. 4;
  Hardy 1998, *Adaptive Optics for Astronomical Telescopes*, ch. 5).  The OPD map may
  first be bilinearly interpolated onto a ``u`` times finer grid (``pupil_upsampling``);
  each (fine) pupil pixel of side ``dx`` is then a uniform square, so the lenslet field
  is the exact Fourier transform of that piecewise-constant field:
  ``U(ax, ay) = sinc(ax dx / lambda) sinc(ay dx / lambda)
  sum_n A_n exp(2 pi i opd_n / lambda) exp(-2 pi i (ax x_n + ay y_n) / lambda)``.
  For a flat, fully illuminated subaperture this is exactly the analytic square-lenslet
  spot ``I ~ sinc^2(ax d / lambda) sinc^2(ay d / lambda)``.
* ``U`` is evaluated by a matrix Fourier transform (MFT; Soummer et al. 2007, Opt.
  Express 15, 15935) at the ``s x s`` Gauss-Legendre nodes of every detector pixel, with
  sample positions symmetric about the lenslet axis, so that a flat wavefront's spot is
  centred on the corner between the 4 central pixels.  A pixel's value is the
  Gauss-Legendre quadrature of the intensity over its area (Abramowitz & Stegun 25.4.29).
  The field of view is the ``p x p`` pixel window; light outside it is lost (no
  cross-talk between subapertures).
* Pixel scale ``lambda / (nyquist d)``; with ``nyquist = 2`` and ``p = 6`` the field of
  view is ``3 lambda / d``.
* Slopes are centre-of-gravity (CoG) centroids (Rousset 1999, "Wave-front sensors", in
  *Adaptive Optics in Astronomy*, ed. Roddier, ch. 5; Thomas et al. 2006, MNRAS 371,
  323), in detector pixels, minus those of a flat wavefront.

Speed: :meth:`ShackHartmann.spots` runs :func:`spots_folded_numba`, which uses the mirror
symmetries of the MFT matrix (a quarter of the multiply-adds), a vectorised sine/cosine and
blocks of subapertures as the innermost loop; :func:`spots_numba` is the direct kernel and
:meth:`ShackHartmann.spots_reference` the plain numpy one (tests compare the three).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .detector import add_detector_noise
from .kernels import SINCOS_MAX_ARG, sincos
from .pupil import Pupil
from .spatial_filter import FieldStop, make_field_stop
from .wfs import place_on_grid

# ---- interpolation of the OPD map -----------------------------------------------------


def _linear_weights(n: int, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation from ``n`` coarse to ``factor * n`` fine pixel centres.

    Fine pixel ``g`` sits at coarse index ``c = (g + 1/2) / factor - 1/2`` (both grids
    centred on the axis, same extent).  Returns ``i0`` (int, clipped to ``[0, n - 2]``)
    and ``t = c - i0`` so that ``f(c) = (1 - t) f[i0] + t f[i0 + 1]``; outside the
    outermost coarse centres this extrapolates linearly (exact for a tilt).
    """
    c = (np.arange(factor * n) + 0.5) / factor - 0.5
    i0 = np.clip(np.floor(c).astype(np.int64), 0, max(n - 2, 0))
    return i0, c - i0


def upsample_opd(opd_m: np.ndarray, factor: int) -> np.ndarray:
    """Bilinear interpolation of an ``(n, n)`` OPD map [m] onto a ``factor`` times finer,
    co-centred ``(factor n, factor n)`` grid (linear extrapolation at the border).

    Separable form of the bilinear formula (Press et al., *Numerical Recipes*, 3rd ed.,
    Sec. 3.6); reference for the 4-point form inside :func:`spots_numba`.
    """
    opd = np.asarray(opd_m, dtype=np.float64)
    i0, t = _linear_weights(opd.shape[0], factor)
    rows = (1.0 - t)[:, None] * opd[i0] + t[:, None] * opd[i0 + 1]
    return (1.0 - t)[None, :] * rows[:, i0] + t[None, :] * rows[:, i0 + 1]


# ---- kernels ------------------------------------------------------------------------

def bin_intensity_numpy(field: np.ndarray, subpixels: int) -> np.ndarray:
    """Detector image from the quadrature-weighted complex field: ``sum of |U|^2`` over
    each ``s x s`` block of nodes (the quadrature weights are folded into ``U``).

    Together with :meth:`ShackHartmann.lenslet_field` this is the numpy reference of
    :func:`spots_numba`.

    Parameters
    ----------
    field : (n, p*s, p*s) complex array at the pixels' quadrature nodes.
    subpixels : s, nodes per detector pixel along each axis.

    Returns
    -------
    (n, p, p) float64 array.
    """
    n, q, _ = field.shape
    p = q // subpixels
    inten = field.real ** 2 + field.imag ** 2
    return inten.reshape(n, p, subpixels, p, subpixels).sum(axis=(2, 4))


@njit(cache=True)
def spots_numba(opd_m, row_i0, row_t, col_i0, col_t, amplitude, mft_re, mft_im,
                k_rad_per_m, subpixels):
    """Fused numba kernel for the noise-free detector images.

    Same formulas and output as ``bin_intensity_numpy(U, subpixels)`` with
    ``U = W E W^T`` (:meth:`ShackHartmann.lenslet_field`): bilinear OPD interpolation
    (4-point form), ``E = A exp(i k opd)``, two MFT products, ``|U|^2`` summed per pixel.

    Parameters
    ----------
    opd_m : (n, n) pupil OPD [m], C-contiguous.
    row_i0, row_t : (nv, M) coarse row index and weight of each fine row of each valid
        subaperture (M = fine pupil samples per subaperture side); col_i0, col_t likewise.
    amplitude : (nv, M, M) pupil amplitude on the fine grid.
    mft_re, mft_im : (Q, M) real and imaginary parts of the scaled MFT matrix ``W``.
    k_rad_per_m : 2 pi / wavelength [rad/m].
    subpixels : s, quadrature nodes per detector pixel side (Q = p s).

    Returns
    -------
    (nv, p, p) float64 images.
    """
    nv, m, _ = amplitude.shape
    q = mft_re.shape[0]
    p = q // subpixels
    out = np.zeros((nv, p, p))
    er = np.empty((m, m))
    ei = np.empty((m, m))
    tr = np.empty((m, q))
    ti = np.empty((m, q))
    for v in range(nv):
        for i in range(m):
            i0 = row_i0[v, i]
            ty = row_t[v, i]
            for j in range(m):
                j0 = col_i0[v, j]
                tx = col_t[v, j]
                o = ((1.0 - ty) * ((1.0 - tx) * opd_m[i0, j0] + tx * opd_m[i0, j0 + 1])
                     + ty * ((1.0 - tx) * opd_m[i0 + 1, j0] + tx * opd_m[i0 + 1, j0 + 1]))
                ph = o * k_rad_per_m
                a = amplitude[v, i, j]
                er[i, j] = a * np.cos(ph)
                ei[i, j] = a * np.sin(ph)
        # transform along x: T[i, c] = sum_j E[i, j] W[c, j]
        for i in range(m):
            for c in range(q):
                sr = 0.0
                si = 0.0
                for j in range(m):
                    sr += er[i, j] * mft_re[c, j] - ei[i, j] * mft_im[c, j]
                    si += er[i, j] * mft_im[c, j] + ei[i, j] * mft_re[c, j]
                tr[i, c] = sr
                ti[i, c] = si
        # transform along y: U[r, c] = sum_i W[r, i] T[i, c]; accumulate |U|^2 per pixel
        for r in range(q):
            rr = r // subpixels
            for c in range(q):
                sr = 0.0
                si = 0.0
                for i in range(m):
                    sr += mft_re[r, i] * tr[i, c] - mft_im[r, i] * ti[i, c]
                    si += mft_re[r, i] * ti[i, c] + mft_im[r, i] * tr[i, c]
                out[v, rr, c // subpixels] += sr * sr + si * si
    return out


@njit(inline="always", fastmath={"contract"})
def _fold3(f, k, t, w0, w1, w2):
    """``sum_j w_j f[k, j, t]`` over ``j < 3``, from 0.0 in order (the sums of
    :func:`spots_folded_numba`'s general loop, term for term, kept in registers)."""
    s = 0.0
    s += w0 * f[k, 0, t]
    s += w1 * f[k, 1, t]
    s += w2 * f[k, 2, t]
    return s


#: Subapertures processed together by :func:`spots_folded_numba` (structure of arrays:
#: the innermost loops run over the subapertures of a block and vectorise).
SPOT_BLOCK = 64


@njit(cache=True, fastmath={"contract"})
def spots_folded_numba(opd_m, direct, base, row_i0, row_t, col_i0, col_t, amplitude_t,  # noqa: C901
                       w_re, w_im, k_rad_per_m, n_nodes, subpixels, unrolled=True):
    """Fast form of :func:`spots_numba` (same formulas, same output up to rounding),
    using the mirror symmetries of the MFT matrix and vectorising across subapertures.

    The sample positions are symmetric about the lenslet axis in the pupil (``x_{m-1-j} =
    -x_j``) and in the focal plane (``a_{Q-1-c} = -a_c``), so ``W[c, m-1-j] = W[Q-1-c, j]
    = conj(W[c, j])``.  Writing each row of ``E`` as even and odd parts,
    ``E_j +- E_{m-1-j}`` for ``j < m/2``, one transform is
    ``T[c] = P + i Qo`` and ``T[Q-1-c] = P - i Qo`` with ``P = sum_j (E_j + E_{m-1-j})
    Re W[c, j]`` and ``Qo = sum_j (E_j - E_{m-1-j}) Im W[c, j]`` over ``j < ceil(m/2)``,
    ``c < ceil(Q/2)``: a quarter of the real multiply-adds of the direct product.  Both
    transforms (x, then y) are folded so.  Phases go through
    :func:`caosweep.optics.kernels.sincos` (libm beyond its range).  With ``ceil(m/2) =
    3`` (the default 6-pixel lenslet, and 5) and ``unrolled``, each folded sum is kept in
    a register (:func:`_fold3`) instead of a block-long accumulator in memory (a load
    and a store per multiply-add): the same multiply-adds in the same order, the same
    bits (tested against ``unrolled=False``), x0.7 of the kernel's time.

    Parameters
    ----------
    opd_m : (n, n) pupil OPD [m], C-contiguous.
    direct : True when the pupil is not upsampled (u = 1): subaperture ``v``'s sample
        ``(i, j)`` is then ``opd_m.flat[base[v] + i n + j]``; else the 4-point bilinear
        form with ``row_i0, row_t, col_i0, col_t`` as in :func:`spots_numba`.
    base : (nv,) int64 flat index of each subaperture's first pupil pixel (direct only).
    amplitude_t : (M, M, nv) pupil amplitude on the fine grid, subaperture axis last.
    w_re, w_im : (ceil(Q/2), ceil(M/2)) the quarter of ``W`` used (``w_im`` is 0 on a
        middle row or column, where ``W`` is real).
    k_rad_per_m : 2 pi / wavelength [rad/m].
    n_nodes : Q = p s, quadrature nodes per lenslet side.
    subpixels : s, nodes per detector pixel side.
    unrolled : the register form for ``ceil(m/2) = 3`` (False: the general loops).

    Returns
    -------
    (nv, p, p) float64 images.
    """
    nv = amplitude_t.shape[2]
    m = amplitude_t.shape[0]
    q = n_nodes
    qh, mh = w_re.shape
    mf = m // 2
    p = q // subpixels
    npx = opd_m.shape[1]
    flat = opd_m.ravel()
    blk = SPOT_BLOCK
    out = np.empty((nv, p, p))
    ph = np.zeros((m, m, blk))
    e = np.empty((2, m, m, blk))         # E = A exp(i phase): real, imaginary
    tt = np.empty((2, m, q, blk))        # after the x transform: real, imaginary
    f = np.zeros((4, mh, blk))           # even real, even imag, odd real, odd imag
    a = np.empty((4, blk))
    acc = np.empty((p, p, blk))
    for b0 in range(0, nv, blk):
        nb = min(blk, nv - b0)
        n_big = 0
        for i in range(m):
            for j in range(m):
                if direct:
                    for t in range(nb):
                        x = flat[base[b0 + t] + i * npx + j] * k_rad_per_m
                        ph[i, j, t] = x
                        n_big += abs(x) > SINCOS_MAX_ARG
                else:
                    for t in range(nb):
                        v = b0 + t
                        i0 = row_i0[v, i]
                        ty = row_t[v, i]
                        j0 = col_i0[v, j]
                        tx = col_t[v, j]
                        o = ((1.0 - ty) * ((1.0 - tx) * opd_m[i0, j0] + tx * opd_m[i0, j0 + 1])
                             + ty * ((1.0 - tx) * opd_m[i0 + 1, j0]
                                     + tx * opd_m[i0 + 1, j0 + 1]))
                        x = o * k_rad_per_m
                        ph[i, j, t] = x
                        n_big += abs(x) > SINCOS_MAX_ARG
        for i in range(m):
            for j in range(m):
                if n_big == 0:
                    for t in range(nb):
                        sn, cs = sincos(ph[i, j, t])
                        am = amplitude_t[i, j, b0 + t]
                        e[0, i, j, t] = am * cs
                        e[1, i, j, t] = am * sn
                else:
                    for t in range(nb):
                        am = amplitude_t[i, j, b0 + t]
                        e[0, i, j, t] = am * np.cos(ph[i, j, t])
                        e[1, i, j, t] = am * np.sin(ph[i, j, t])
        # transform along x: T[i, c] = sum_j E[i, j] W[c, j], folded in j and in c
        for i in range(m):
            for j in range(mf):
                j2 = m - 1 - j
                for t in range(nb):
                    f[0, j, t] = e[0, i, j, t] + e[0, i, j2, t]
                    f[1, j, t] = e[1, i, j, t] + e[1, i, j2, t]
                    f[2, j, t] = e[0, i, j, t] - e[0, i, j2, t]
                    f[3, j, t] = e[1, i, j, t] - e[1, i, j2, t]
            if mh > mf:                                  # odd m: the middle sample
                for t in range(nb):
                    f[0, mf, t] = e[0, i, mf, t]
                    f[1, mf, t] = e[1, i, mf, t]
            for c in range(qh):
                c2 = q - 1 - c
                if mh == 3 and unrolled:        # the default lenslet (m = 5, 6)
                    wr0, wr1, wr2 = w_re[c, 0], w_re[c, 1], w_re[c, 2]
                    wi0, wi1, wi2 = w_im[c, 0], w_im[c, 1], w_im[c, 2]
                    for t in range(nb):
                        a0 = _fold3(f, 0, t, wr0, wr1, wr2)
                        a1 = _fold3(f, 1, t, wr0, wr1, wr2)
                        a2 = _fold3(f, 2, t, wi0, wi1, wi2)
                        a3 = _fold3(f, 3, t, wi0, wi1, wi2)
                        tt[0, i, c, t] = a0 - a3
                        tt[1, i, c, t] = a1 + a2
                        if c2 != c:
                            tt[0, i, c2, t] = a0 + a3
                            tt[1, i, c2, t] = a1 - a2
                    continue
                for t in range(nb):
                    a[0, t] = 0.0
                    a[1, t] = 0.0
                    a[2, t] = 0.0
                    a[3, t] = 0.0
                for j in range(mh):
                    wr = w_re[c, j]
                    wi = w_im[c, j]
                    for t in range(nb):
                        a[0, t] += wr * f[0, j, t]
                        a[1, t] += wr * f[1, j, t]
                        a[2, t] += wi * f[2, j, t]
                        a[3, t] += wi * f[3, j, t]
                for t in range(nb):
                    tt[0, i, c, t] = a[0, t] - a[3, t]
                    tt[1, i, c, t] = a[1, t] + a[2, t]
                if c2 != c:
                    for t in range(nb):
                        tt[0, i, c2, t] = a[0, t] + a[3, t]
                        tt[1, i, c2, t] = a[1, t] - a[2, t]
        for y in range(p):
            for x in range(p):
                for t in range(nb):
                    acc[y, x, t] = 0.0
        # transform along y: U[r, c] = sum_i W[r, i] T[i, c], folded in i and in r;
        # |U|^2 summed over the nodes of each detector pixel
        for c in range(q):
            pc = c // subpixels
            for i in range(mf):
                i2 = m - 1 - i
                for t in range(nb):
                    f[0, i, t] = tt[0, i, c, t] + tt[0, i2, c, t]
                    f[1, i, t] = tt[1, i, c, t] + tt[1, i2, c, t]
                    f[2, i, t] = tt[0, i, c, t] - tt[0, i2, c, t]
                    f[3, i, t] = tt[1, i, c, t] - tt[1, i2, c, t]
            if mh > mf:
                for t in range(nb):
                    f[0, mf, t] = tt[0, mf, c, t]
                    f[1, mf, t] = tt[1, mf, c, t]
            for r in range(qh):
                if mh == 3 and unrolled:        # as in the x transform
                    wr0, wr1, wr2 = w_re[r, 0], w_re[r, 1], w_re[r, 2]
                    wi0, wi1, wi2 = w_im[r, 0], w_im[r, 1], w_im[r, 2]
                    pr = r // subpixels
                    r2 = q - 1 - r
                    pr2 = r2 // subpixels
                    for t in range(nb):
                        a[0, t] = _fold3(f, 0, t, wr0, wr1, wr2)
                        a[1, t] = _fold3(f, 1, t, wr0, wr1, wr2)
                        a[2, t] = _fold3(f, 2, t, wi0, wi1, wi2)
                        a[3, t] = _fold3(f, 3, t, wi0, wi1, wi2)
                    for t in range(nb):
                        u_re = a[0, t] - a[3, t]
                        u_im = a[1, t] + a[2, t]
                        acc[pr, pc, t] += u_re * u_re + u_im * u_im
                    if r2 != r:
                        for t in range(nb):
                            u_re = a[0, t] + a[3, t]
                            u_im = a[1, t] - a[2, t]
                            acc[pr2, pc, t] += u_re * u_re + u_im * u_im
                    continue
                for t in range(nb):
                    a[0, t] = 0.0
                    a[1, t] = 0.0
                    a[2, t] = 0.0
                    a[3, t] = 0.0
                for i in range(mh):
                    wr = w_re[r, i]
                    wi = w_im[r, i]
                    for t in range(nb):
                        a[0, t] += wr * f[0, i, t]
                        a[1, t] += wr * f[1, i, t]
                        a[2, t] += wi * f[2, i, t]
                        a[3, t] += wi * f[3, i, t]
                pr = r // subpixels
                for t in range(nb):
                    u_re = a[0, t] - a[3, t]
                    u_im = a[1, t] + a[2, t]
                    acc[pr, pc, t] += u_re * u_re + u_im * u_im
                r2 = q - 1 - r
                if r2 != r:
                    pr = r2 // subpixels
                    for t in range(nb):
                        u_re = a[0, t] + a[3, t]
                        u_im = a[1, t] - a[2, t]
                        acc[pr, pc, t] += u_re * u_re + u_im * u_im
        for t in range(nb):
            for y in range(p):
                for x in range(p):
                    out[b0 + t, y, x] = acc[y, x, t]
    return out


def mft_quarter(mft: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(Re, Im)`` of ``mft[:ceil(Q/2), :ceil(M/2)]`` for :func:`spots_folded_numba`
    (the imaginary part zeroed on a middle row/column), or None if ``mft`` lacks the
    mirror symmetries ``W[Q-1-c, j] = W[c, M-1-j] = conj(W[c, j])`` (exactly, as the
    symmetric sample positions of :func:`make_shack_hartmann` give)."""
    q, m = mft.shape
    if not (np.array_equal(mft[::-1, :], mft.conj())
            and np.array_equal(mft[:, ::-1], mft.conj())):
        return None
    qh, mh = (q + 1) // 2, (m + 1) // 2
    w_re = np.ascontiguousarray(mft.real[:qh, :mh])
    w_im = np.ascontiguousarray(mft.imag[:qh, :mh])
    if q % 2:
        w_im[q // 2, :] = 0.0
    if m % 2:
        w_im[:, m // 2] = 0.0
    return w_re, w_im


def cog_numpy(frame: np.ndarray, coord_px: np.ndarray, threshold_e: float) -> np.ndarray:
    """Centre-of-gravity centroids of every image (Rousset 1999, ch. 5; Thomas et al.
    2006, Sec. 2).

    ``cx = sum_ij w_ij x_j / sum_ij w_ij`` and ``cy = sum_ij w_ij y_i / sum_ij w_ij``
    with ``w = frame`` when ``threshold_e < 0`` (plain CoG, negative read-noise values
    kept), else ``w = max(frame - threshold_e, 0)`` (thresholded CoG).  An image whose
    weight sum is <= 0 gets centroid 0.  Reference implementation of :func:`cog_numba`.

    Parameters
    ----------
    frame : (n, p, p) float array [e-]; axis 1 is y (rows), axis 2 is x (columns).
    coord_px : (p,) pixel-centre coordinates [px].
    threshold_e : threshold [e-]; a negative value disables thresholding.

    Returns
    -------
    (3, n) float64: x centroids [px], y centroids [px], weight sums ``sum w`` [e-].
    """
    w = np.asarray(frame, dtype=np.float64)
    if threshold_e >= 0:
        w = np.maximum(w - threshold_e, 0.0)
    tot = w.sum(axis=(1, 2))
    sx = (w.sum(axis=1) * coord_px).sum(axis=1)
    sy = (w.sum(axis=2) * coord_px).sum(axis=1)
    ok = tot > 0
    safe = np.where(ok, tot, 1.0)
    return np.stack([np.where(ok, sx / safe, 0.0), np.where(ok, sy / safe, 0.0), tot])


@njit(cache=True)
def cog_numba(frame, coord_px, threshold_e):
    """numba version of :func:`cog_numpy` (same formula, same output)."""
    n, p, _ = frame.shape
    out = np.zeros((3, n))
    for k in range(n):
        tot = 0.0
        sx = 0.0
        sy = 0.0
        for i in range(p):
            for j in range(p):
                v = frame[k, i, j]
                if threshold_e >= 0:
                    v = max(v - threshold_e, 0.0)
                tot += v
                sx += v * coord_px[j]
                sy += v * coord_px[i]
        out[2, k] = tot
        if tot > 0.0:
            out[0, k] = sx / tot
            out[1, k] = sy / tot
    return out


#: Windows narrower than this are summed by :func:`window_sums_numba` (numpy sums a
#: contiguous run of fewer than 8 values in order; from 8 on pairwise, in another order).
_SEQUENTIAL_SUM_MAX_PX = 7


@njit(cache=True)
def window_sums_numba(frame):
    """``(frame.sum(axis=1), frame.sum(axis=2))`` of an ``(n, p, p)`` float64 array, each
    sum in index order: the values numpy returns for ``p`` < 8 (tested), ~8x faster than
    numpy's reductions over these tiny axes."""
    n, p, _ = frame.shape
    cols = np.empty((n, p))
    rows = np.empty((n, p))
    for k in range(n):
        for j in range(p):
            cols[k, j] = frame[k, 0, j]
        for i in range(1, p):
            for j in range(p):
                cols[k, j] += frame[k, i, j]
        for i in range(p):
            s = frame[k, i, 0]
            for j in range(1, p):
                s += frame[k, i, j]
            rows[k, i] = s
    return cols, rows


def expected_flux_cog(frame: np.ndarray, coord_px: np.ndarray,
                      expected_e: np.ndarray) -> np.ndarray:
    """Expected-flux centroids: ``cx = sum_ij v_ij x_j / N_k`` and ``cy = sum_ij v_ij y_i
    / N_k`` with the raw frame ``v`` (no threshold, negative values kept) and
    ``N_k = expected_e[k]`` the expected photo-electrons in window ``k``.

    The numerator is linear in the pixels and the denominator is not measured, so for
    zero-mean read noise and Poisson photon noise ``E[cx] = sum s x / N`` exactly: the
    slope gain does not depend on the flux (the measured CoG's does, through the noise in
    its denominator and, with clipping, the positive pedestal; the measurement is in
    docs/physics/shack_hartmann.md).  A window with ``N_k <= 0`` gets centroid 0.

    Returns (3, n): x centroids [px], y centroids [px], ``N_k`` [e-] (as :func:`cog_numpy`).
    """
    f = np.asarray(frame, dtype=np.float64)
    if f.ndim == 3 and f.shape[1] == f.shape[2] <= _SEQUENTIAL_SUM_MAX_PX:
        cols, rows = window_sums_numba(np.ascontiguousarray(f))
    else:
        cols, rows = f.sum(axis=1), f.sum(axis=2)
    sx = cols @ coord_px
    sy = rows @ coord_px
    ok = expected_e > 0
    safe = np.where(ok, expected_e, 1.0)
    return np.stack([np.where(ok, sx / safe, 0.0), np.where(ok, sy / safe, 0.0),
                     np.asarray(expected_e, dtype=np.float64)])


# ---- sensor -------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)   # identity equality/hash: fields hold arrays
class ShackHartmann:
    """A Shack-Hartmann WFS with everything precomputed; build with
    :func:`make_shack_hartmann`.

    Valid subapertures are ordered row-major over ``valid`` (``np.nonzero(valid)``);
    slope vectors are ``[x_1..x_nv, y_1..y_nv]`` in detector pixels, x along the pupil's
    columns (last axis), y along its rows.  A positive OPD gradient along x gives a
    positive x slope.

    Attributes
    ----------
    n_subap : subapertures across the pupil.
    valid : (n_subap, n_subap) bool, subapertures used.
    illumination : (n_subap, n_subap) illuminated fraction of each subaperture.
    wavelength_m : WFS wavelength [m].
    subap_m : lenslet side d [m].
    pixel_scale_rad : detector pixel angular size [rad] = lambda / (nyquist d).
    px_per_subap : detector pixels p per subaperture side.
    subpixels : Gauss-Legendre nodes s per detector pixel side (pixel integral).
    pupil_upsampling : u, OPD interpolation factor (1 = pupil pixels as they are).
    threshold_e : CoG threshold [e-], or None (plain CoG).
    expected_flux : None (the measured CoG), or the expected-flux centroid's denominator
        per photon (:meth:`slopes`).
    reference_slopes : (n_meas,) noise-free raw centroids of a flat wavefront [px].
    """

    n_subap: int
    valid: np.ndarray
    illumination: np.ndarray
    wavelength_m: float
    subap_m: float
    pixel_scale_rad: float
    px_per_subap: int
    subpixels: int
    pupil_upsampling: int
    threshold_e: float | None
    reference_slopes: np.ndarray
    _n_pupil: int
    _rows: np.ndarray          # (nv, M) fine-grid row indices of each valid subaperture
    _cols: np.ndarray          # (nv, M) fine-grid column indices
    _row_i0: np.ndarray        # (nv, M) coarse interpolation index / weight, rows
    _row_t: np.ndarray
    _col_i0: np.ndarray        # (nv, M) same for columns
    _col_t: np.ndarray
    _amplitude: np.ndarray     # (nv, M, M) pupil amplitude on the fine grid
    _mft: np.ndarray           # (p*s, M) complex scaled matrix Fourier transform
    _mft_re: np.ndarray        # its real part, contiguous (numba kernel)
    _mft_im: np.ndarray        # its imaginary part, contiguous (numba kernel)
    _coord_px: np.ndarray      # (p,) pixel-centre coordinates [px]
    _base: np.ndarray          # (nv,) flat pupil index of each subaperture's first pixel
    _amplitude_t: np.ndarray   # (M, M, nv) amplitude, subaperture axis last (fast kernel)
    _w_re: np.ndarray | None   # quarter of the MFT for the folded kernel (mft_quarter),
    _w_im: np.ndarray | None   # None: no mirror symmetry, spots_numba is used
    # focal-plane field stop before the lenslets (stage1.spatial_filter_lambda_d), or None
    spatial_filter: FieldStop | None = None
    _pupil_amplitude: np.ndarray | None = None   # (n, n) full pupil (spatial filter only)
    #: (n_valid,) noise-free flat-wavefront energy in each window per photon (the
    #: denominator of the expected-flux centroid; includes a field stop's flux loss), or
    #: None: the measured CoG.
    expected_flux: np.ndarray | None = None
    #: (n, n) bool pupil pixels of the OPD vectors :meth:`measure` takes
    #: (:class:`caosweep.optics.wfs.WavefrontSensor`), and the scratch grid they are placed
    #: on (zeros outside the pupil; one instance per thread, like the pyramid's buffers).
    pupil_mask: np.ndarray | None = None
    _grid: np.ndarray | None = None

    @property
    def n_valid(self) -> int:
        return int(self._amplitude.shape[0])

    @property
    def n_meas(self) -> int:
        return 2 * self.n_valid

    @property
    def _kernel_threshold(self) -> float:
        return -1.0 if self.threshold_e is None else float(self.threshold_e)

    def _check_opd(self, opd_m: np.ndarray) -> np.ndarray:
        opd = np.ascontiguousarray(opd_m, dtype=np.float64)
        if opd.shape != (self._n_pupil, self._n_pupil):
            raise ValueError(f"opd_m must have shape {(self._n_pupil, self._n_pupil)}, "
                             f"got {opd.shape}")
        return opd

    def lenslet_field(self, opd_m: np.ndarray) -> np.ndarray:
        """Complex lenslet fields at the pixels' quadrature nodes, ``(n_valid, ps, ps)``
        (plain numpy; the reference of :meth:`spots`).

        ``U = W E W^T`` with ``E = A exp(2 pi i opd / lambda)`` per subaperture on the
        (upsampled) pupil grid and ``W`` the scaled MFT matrix (module docstring).
        """
        opd = self._check_opd(opd_m)
        if self.pupil_upsampling > 1:
            opd = upsample_opd(opd, self.pupil_upsampling)
        sub = opd[self._rows[:, :, None], self._cols[:, None, :]]
        e = self._amplitude * np.exp(1j * (2.0 * np.pi / self.wavelength_m) * sub)
        w = self._mft
        return np.matmul(w, e @ w.T)

    def spots(self, opd_m: np.ndarray) -> np.ndarray:
        """Noise-free detector images ``(n_valid, p, p)`` for the pupil OPD map ``opd_m``
        (``(n, n)`` metres, the pupil's grid).

        Each pixel holds its fraction of the light a fully illuminated subaperture
        collects: a flat, fully illuminated subaperture sums to the energy of the
        analytic ``sinc^2`` spot inside the field of view (0.867 for 3 lambda/d); a
        partially illuminated one carries its illumination fraction.
        """
        opd = self._check_opd(opd_m)
        k = 2.0 * np.pi / self.wavelength_m
        if self.spatial_filter is not None:
            return self.spots_filtered(opd)
        if self._w_re is None:
            return self.spots_direct(opd)
        return spots_folded_numba(opd, self.pupil_upsampling == 1, self._base, self._row_i0,
                                  self._row_t, self._col_i0, self._col_t, self._amplitude_t,
                                  self._w_re, self._w_im, k, self._mft.shape[0],
                                  self.subpixels)

    def spots_filtered(self, opd_m: np.ndarray) -> np.ndarray:
        """:meth:`spots` behind the focal-plane field stop ``spatial_filter``
        (:class:`caosweep.optics.spatial_filter.FieldStop`; Poyneer & Macintosh 2004): the
        full-pupil field ``A exp(2 pi i opd / lambda)`` is filtered (FFT, square mask,
        inverse FFT), then each lenslet images the filtered field over its whole square
        (the stop spreads light beyond the pupil edge; light it blocks is lost) by the same
        MFT as :meth:`lenslet_field` (numpy; pupil_upsampling must be 1)."""
        opd = self._check_opd(opd_m)
        field = self._pupil_amplitude * np.exp(1j * (2.0 * np.pi / self.wavelength_m) * opd)
        filtered = self.spatial_filter.filter_field(field)
        sub = filtered[self._rows[:, :, None], self._cols[:, None, :]]
        w = self._mft
        return bin_intensity_numpy(np.matmul(w, sub @ w.T), self.subpixels)

    def spots_direct(self, opd_m: np.ndarray) -> np.ndarray:
        """:meth:`spots` by the unfolded kernel :func:`spots_numba` (the fallback when the
        MFT lacks its mirror symmetries; tests compare the two)."""
        opd = self._check_opd(opd_m)
        return spots_numba(opd, self._row_i0, self._row_t, self._col_i0, self._col_t,
                           self._amplitude, self._mft_re, self._mft_im,
                           2.0 * np.pi / self.wavelength_m, self.subpixels)

    def spots_reference(self, opd_m: np.ndarray) -> np.ndarray:
        """Plain-numpy implementation of :meth:`spots` (tests compare the two)."""
        return bin_intensity_numpy(self.lenslet_field(opd_m), self.subpixels)

    def frame(self, opd_m: np.ndarray, photons_per_subap: float,
              rng: np.random.Generator | None = None, ron_e: float = 0.0,
              gaussian_above_e: float = 0.0) -> np.ndarray:
        """Detector frame ``(n_valid, p, p)`` [e-]: ``photons_per_subap * spots`` with
        Poisson and read-out noise (:func:`caosweep.optics.detector.add_detector_noise`;
        noiseless when ``rng`` is None).  ``photons_per_subap`` are detected
        photo-electrons per fully illuminated subaperture per frame; ``gaussian_above_e``:
        the fast path's Gaussian photon noise on bright pixels (0: none)."""
        if not photons_per_subap >= 0:
            raise ValueError(f"photons_per_subap must be >= 0, got {photons_per_subap}")
        return add_detector_noise(photons_per_subap * self.spots(opd_m), ron_e, rng,
                                  gaussian_above_e)

    def _cog(self, frame: np.ndarray, photons_per_subap: float | None = None) -> np.ndarray:
        f = np.ascontiguousarray(frame, dtype=np.float64)
        shape = (self.n_valid, self.px_per_subap, self.px_per_subap)
        if f.shape != shape:
            raise ValueError(f"frame must have shape {shape}, got {f.shape}")
        if self.expected_flux is None:
            return cog_numba(f, self._coord_px, self._kernel_threshold)
        if photons_per_subap is None or not photons_per_subap >= 0:
            raise ValueError("the expected-flux centroid needs photons_per_subap >= 0, "
                             f"got {photons_per_subap}")
        return expected_flux_cog(f, self._coord_px, photons_per_subap * self.expected_flux)

    def centroids(self, frame: np.ndarray, photons_per_subap: float | None = None
                  ) -> np.ndarray:
        """Raw centroids ``(n_meas,)`` [px] of a frame (x block, then y block),
        reference not subtracted; 0 where the subaperture has no positive flux.
        ``photons_per_subap``: the frame's flux, needed by the expected-flux centroid."""
        return self._cog(frame, photons_per_subap)[:2].ravel()

    def slopes(self, frame: np.ndarray, photons_per_subap: float | None = None
               ) -> np.ndarray:
        """Slopes ``(n_meas,)`` [px]: centroids (x block, then y block) minus the
        flat-wavefront reference.  A subaperture with no positive flux gives 0.

        The centroid is the CoG ``sum w x / sum w`` (:func:`cog_numba`, with the
        threshold) unless the sensor was built with ``expected_flux=True``: then
        ``sum v x / N_exp`` with the raw pixel values ``v`` (negative read-noise values
        kept) and ``N_exp = photons_per_subap x`` the noise-free flat-spot energy in the
        window (:func:`expected_flux_cog`), which ``photons_per_subap`` must give."""
        c = self._cog(frame, photons_per_subap)
        ok = np.concatenate([c[2] > 0, c[2] > 0])
        return np.where(ok, c[:2].ravel() - self.reference_slopes, 0.0)

    def measure(self, opd_m: np.ndarray, photons_per_subap: float,
                rng: np.random.Generator | None = None, ron_e: float = 0.0,
                gaussian_above_e: float = 0.0) -> np.ndarray:
        """``slopes(frame(opd, photons_per_subap, rng, ron_e), photons_per_subap)`` [px]
        of the OPD ``opd_m`` over the pupil pixels (``pupil_mask`` order; the
        :class:`caosweep.optics.wfs.WavefrontSensor` interface), placed on the pupil grid
        with zeros outside the pupil."""
        opd = place_on_grid(opd_m, self.pupil_mask, self._grid)
        return self.slopes(self.frame(opd, photons_per_subap, rng, ron_e,
                                      gaussian_above_e), photons_per_subap)

    def tilt_to_pixels(self, tilt_rad: float) -> float:
        """Geometric spot displacement [px] for a wavefront tilt ``tilt_rad`` [rad]
        (OPD gradient = angle of arrival; Hardy 1998, ch. 5):
        ``tilt_rad / pixel_scale_rad``.  The CoG slope is this times the
        truncated-field CoG gain (about 0.82 by default; docs/physics/shack_hartmann.md).
        """
        return tilt_rad / self.pixel_scale_rad


def _mft_matrix(x_m: np.ndarray, dx_m: float, angles_rad: np.ndarray,
                wavelength_m: float) -> np.ndarray:
    """MFT of a pupil of uniform square pixels (Soummer et al. 2007):
    ``W[j, n] = sinc(a_j dx / lambda) exp(-2 pi i a_j x_n / lambda)``."""
    return np.sinc(angles_rad * dx_m / wavelength_m)[:, None] * np.exp(
        -2j * np.pi * np.outer(angles_rad, x_m) / wavelength_m)


def make_shack_hartmann(pupil: Pupil, n_subap: int, wavelength_m: float,
                        px_per_subap: int = 6, nyquist: float = 2.0,
                        min_illumination: float = 0.5, subpixels: int | None = None,
                        pupil_upsampling: int = 1,
                        threshold_e: float | None = None,
                        spatial_filter_lambda_d: float = 0.0,
                        expected_flux: bool = False) -> ShackHartmann:
    """Build a diffractive Shack-Hartmann WFS on ``pupil``.

    Parameters
    ----------
    pupil : the telescope pupil; ``pupil.n`` must be a multiple of ``n_subap``.
    n_subap : lenslets across the pupil (paper: 36).
    wavelength_m : WFS wavelength [m] (I: 790e-9 grey split, J: 1215e-9 dichroic).
    px_per_subap : detector pixels p per subaperture side (paper: 216 / 36 = 6).
    nyquist : detector pixels per lambda/d; pixel scale = lambda / (nyquist d).
    min_illumination : a subaperture is valid if its illuminated fraction is >= this.
    subpixels : Gauss-Legendre nodes per pixel side for the pixel integral; default
        ``max(2, ceil(4 / nyquist))`` (2 at Nyquist: CoG gain of the flat spot within
        0.2 % of the exact pixel integral).
    pupil_upsampling : u >= 1; the OPD is bilinearly interpolated onto a u times finer
        grid inside each subaperture (amplitude replicated) before the transform.  1 (the
        default, fastest) leaves a ~3 % lower tilt gain than a continuous lenslet; 2 cuts
        it to ~0.7 % at ~2.5x the cost (docs/physics/shack_hartmann.md).
    threshold_e : CoG threshold [e-] subtracted from every pixel (negatives clipped);
        None (default) = plain CoG on the raw frame.
    spatial_filter_lambda_d : full width of a square field stop in a focal plane before
        the lenslets [lambda/d at ``wavelength_m``, d the lenslet side]; 0 (default) = none
        (:meth:`ShackHartmann.spots_filtered`; requires ``pupil_upsampling = 1``).
    expected_flux : True: the expected-flux centroid (:func:`expected_flux_cog`; the
        threshold is then not used), flux-independent in gain; False: the CoG.

    Returns
    -------
    ShackHartmann, with the noise-free reference centroids of a flat wavefront.
    """
    n = pupil.n
    if n_subap < 1 or n % n_subap:
        raise ValueError(f"pupil.n = {n} must be a multiple of n_subap = {n_subap}")
    if px_per_subap < 1:
        raise ValueError(f"px_per_subap must be >= 1, got {px_per_subap}")
    if not (nyquist > 0 and wavelength_m > 0):
        raise ValueError("nyquist and wavelength_m must be > 0")
    if not 0 < min_illumination <= 1:
        raise ValueError(f"min_illumination must be in (0, 1], got {min_illumination}")
    if subpixels is None:
        subpixels = max(2, math.ceil(4.0 / nyquist))
    if subpixels < 1 or pupil_upsampling < 1:
        raise ValueError("subpixels and pupil_upsampling must be >= 1")
    if spatial_filter_lambda_d and pupil_upsampling != 1:
        raise ValueError("spatial_filter_lambda_d needs pupil_upsampling = 1")
    if threshold_e is not None and not threshold_e >= 0:
        raise ValueError(f"threshold_e must be >= 0 or None, got {threshold_e}")
    u = int(pupil_upsampling)
    n_ph = n // n_subap                      # coarse pupil pixels per subaperture side
    m = u * n_ph                             # fine samples per subaperture side
    subap_m = n_ph * pupil.pixel_m
    blocks = pupil.amplitude.reshape(n_subap, n_ph, n_subap, n_ph).transpose(0, 2, 1, 3)
    illumination = blocks.mean(axis=(2, 3))
    valid = illumination >= min_illumination - 1e-12
    iy, ix = np.nonzero(valid)
    fine_amp = np.kron(pupil.amplitude, np.ones((u, u)))
    rows = iy[:, None] * m + np.arange(m)[None, :]
    cols = ix[:, None] * m + np.arange(m)[None, :]
    amplitude = fine_amp[rows[:, :, None], cols[:, None, :]]
    i0, t = _linear_weights(n, u)
    pixel_scale = wavelength_m / (nyquist * subap_m)
    # Quadrature nodes/weights on [-1/2, 1/2] pixel, weights summing to 1.
    nodes, weights = np.polynomial.legendre.leggauss(int(subpixels))
    centres_px = np.arange(px_per_subap) - (px_per_subap - 1) / 2.0
    angles = ((centres_px[:, None] + nodes[None, :] / 2.0) * pixel_scale).ravel()
    sqrt_w = np.tile(np.sqrt(weights / 2.0), px_per_subap)
    dx = pupil.pixel_m / u
    x = (np.arange(m) - (m - 1) / 2.0) * dx
    # Normalisation: I(0) = m^4 for a flat full subaperture, the pixel solid angle over
    # (lambda/d)^2 is 1/nyquist^2, and the node weights sum to 1 per pixel, so
    # sum_nodes |W E W^T|^2 = (pixel energy) / (full-subaperture energy).
    mft = (sqrt_w / (m * math.sqrt(nyquist)))[:, None] * _mft_matrix(
        x, dx, angles, wavelength_m)
    mft_re = np.ascontiguousarray(mft.real)
    mft_im = np.ascontiguousarray(mft.imag)
    quarter = mft_quarter(mft)
    arrays = {"_rows": rows, "_cols": cols, "_row_i0": i0[rows], "_row_t": t[rows],
              "_col_i0": i0[cols], "_col_t": t[cols], "_amplitude": amplitude,
              "_mft": mft, "_mft_re": mft_re, "_mft_im": mft_im, "_coord_px": centres_px,
              "_base": np.ascontiguousarray(rows[:, 0] * n + cols[:, 0], dtype=np.int64),
              "_amplitude_t": np.ascontiguousarray(amplitude.transpose(1, 2, 0))}
    for a in (valid, illumination, *arrays.values(), *(quarter or ())):
        a.setflags(write=False)
    w_re, w_im = quarter if quarter is not None else (None, None)
    sh = ShackHartmann(n_subap=n_subap, valid=valid, illumination=illumination,
                       wavelength_m=float(wavelength_m), subap_m=float(subap_m),
                       pixel_scale_rad=float(pixel_scale), px_per_subap=int(px_per_subap),
                       subpixels=int(subpixels), pupil_upsampling=u,
                       threshold_e=None if threshold_e is None else float(threshold_e),
                       reference_slopes=np.zeros(2 * len(iy)), _n_pupil=n,
                       _w_re=w_re, _w_im=w_im,
                       spatial_filter=make_field_stop(n, pupil.pixel_m, subap_m,
                                                      spatial_filter_lambda_d)
                       if spatial_filter_lambda_d > 0 else None,
                       _pupil_amplitude=pupil.amplitude, pupil_mask=pupil.mask,
                       _grid=np.zeros((n, n)), **arrays)
    flat = sh.spots(np.zeros((n, n)))
    if expected_flux:
        energy = flat.sum(axis=(1, 2))
        energy.setflags(write=False)
        object.__setattr__(sh, "expected_flux", energy)
    ref = sh.centroids(flat, 1.0)
    ref.setflags(write=False)
    object.__setattr__(sh, "reference_slopes", ref)
    return sh
