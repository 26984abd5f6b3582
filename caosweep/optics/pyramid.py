"""Unmodulated four-faced pyramid wavefront sensor (stage 2 of the paper: 18x18
subapertures at 4 kHz, WFS wavelength I = 790 nm; Table 1 of
``cascade-ao-contrast-paper.tex``; Ragazzoni 1996, J. Mod. Opt. 43, 289).

Model (details, choices and numbers in ``docs/physics/pyramid.md``):

* Fourier-filtering model (Ragazzoni 1996; Verinaud 2004, Opt. Commun. 233, 27;
  Guyon 2005, ApJ 629, 592; Fauvarque et al. 2017, JATIS 3, 019001): the pupil field
  ``E = A exp(2 pi i opd / lambda)`` is zero-padded to ``M x M``, Fourier transformed to
  the focal plane, multiplied by the pyramid phase mask, transformed back to the pupil
  plane and ``|.|^2`` is taken; the four pupil images are windows of that plane, each
  binned to ``n_subap x n_subap`` detector pixels.
* Focal plane: ``M`` samples of pitch ``lambda / (M dx) = (n / M) lambda / D`` (``M / n``
  samples per lambda/D), field of view ``n lambda / D`` across (``n`` pupil pixels).  The
  grid is offset by half a sample (a half-pixel tilt of the pupil field), so the focal
  frequencies are ``f = k + 1/2`` and the PSF of a flat wavefront is centred between the
  four central samples, on the pyramid apex.
* Mask: ``m(f_u, f_v) = exp(-2 pi i c (|f_u| + |f_v|) / M)``: four plane facets whose tilt
  shifts each quadrant's beam by ``(+-c, +-c)`` pupil pixels; ``c = (n + gap) / 2`` so
  adjacent pupil images are ``gap`` pixels apart.
* The mask is separable, ``m = m1(f_u) m1(f_v)``, so the whole sensor is the separable
  linear map ``E -> B_sy E B_sx^T`` per pupil image, where ``B_s`` (``n x n``) is the
  1-D operator "pad, FFT, multiply by ``m1``, inverse FFT, take the window ``s``".
  With half-integer focal frequencies ``B_s = (I + i R_s) / 2`` exactly, with ``R_s`` real:
  ``R_s`` is the discrete Hilbert transform (the knife-edge / sign filter; Bracewell,
  *The Fourier Transform and its Applications*, ch. 12) plus the halo that reaches window
  ``s`` from the other image.  :meth:`Pyramid.images` evaluates
  ``|(I + i R_sy) E (I + i R_sx)^T|^2 / 16`` with two stacked real float32 matrix products
  (exactly the FFT model, at a cost independent of ``M``); :meth:`Pyramid.images_reference`
  is the literal 2-D FFT computation in complex128 that tests compare it with.  In the
  default limit below the ``R_s`` vanish at even lags, so each product runs on the even /
  odd pixels with half the multiply-adds (:func:`checkerboard_blocks`,
  ``Pyramid.checkerboard``; the dense products' terms in the same order: their results
  to float32 rounding, to the bit with a BLAS that sums in order).
* Default: the limit ``M -> infinity`` in closed form (continuous focal plane, no
  periodic copies of the images), ``R_+(D) = h(D) - h(D + 2c)``,
  ``R_-(D) = -h(D) + h(D - 2c)`` with ``h`` the discrete Hilbert kernel; the smallest
  FFT grid ``M = 2 n + 2 gap`` differs from it by 10-20 % in the signals.
* Images are normalised so that their sum over the four windows is the light in units of
  one full ``d x d`` subaperture (``pupil area / d^2`` for no loss); light diffracted
  outside the four windows is lost.
* Signals (open choice, global normalisation): ``Sx = (I1 + I2 - I3 - I4) / <I>``,
  ``Sy = (I1 - I2 + I3 - I4) / <I>`` on valid subapertures, ``<I>`` = mean over valid
  subapertures of the 4-image flux of the current frame, minus the flat-wavefront
  reference.  ``I1 = (+x, +y)``, ``I2 = (+x, -y)``, ``I3 = (-x, +y)``, ``I4 = (-x, -y)``
  where ``+x`` is the image fed by the focal-plane half ``f_u > 0`` (x along columns,
  y along rows); an OPD increasing along +x gives ``Sx > 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .detector import add_detector_noise
from .pupil import Pupil
from .wfs import place_on_grid

# ---- 1-D pyramid operator -----------------------------------------------------------


def pyramid_mask_1d(fft_px: int, shift_px: int) -> np.ndarray:
    """One factor of the separable pyramid phase mask, in FFT order.

    ``m1(f) = exp(-2 pi i c |f| / M)`` at the half-integer focal frequencies
    ``f = k + 1/2`` (``k`` in ``numpy.fft.fftfreq`` order times ``M``): a roof of two plane
    facets whose tilts shift the beam of ``f > 0`` by ``+c`` and of ``f < 0`` by ``-c``
    pupil pixels (Fourier shift theorem; Ragazzoni 1996).  The 2-D four-facet pyramid is
    ``m1(f_u) m1(f_v)``, i.e. the phase ``-2 pi c (|f_u| + |f_v|) / M``.

    Parameters
    ----------
    fft_px : M, focal-plane samples (even).
    shift_px : c, image shift in pupil pixels.

    Returns
    -------
    (M,) complex128.
    """
    f = np.fft.fftfreq(fft_px) * fft_px + 0.5
    return np.exp(-2j * np.pi * shift_px * np.abs(f) / fft_px)


def hilbert_kernel(d: np.ndarray) -> np.ndarray:
    """Impulse response of the ideal discrete Hilbert transformer,
    ``h(d) = (1 - cos(pi d)) / (pi d) = 2 sin^2(pi d / 2) / (pi d)``, ``h(0) = 0``
    (Oppenheim & Schafer, *Discrete-Time Signal Processing*, Sec. 12.2): ``2 / (pi d)``
    for odd ``d``, 0 for even ``d``; the sampled version of the continuous kernel
    ``1 / (pi x)`` (Bracewell, *The Fourier Transform and its Applications*, ch. 12).
    """
    d = np.asarray(d, dtype=np.float64)
    out = np.zeros_like(d)
    nz = d != 0
    out[nz] = (1.0 - np.cos(np.pi * d[nz])) / (np.pi * d[nz])
    return out


def pyramid_operators(n: int, shift_px: int,
                      fft_px: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Real parts ``R_+, R_-`` of the 1-D pyramid operators ``C_s = (I + i R_s) / 2``.

    ``C_s`` maps the pupil field (pixel ``j``) to the field of pupil-image window ``s``
    (pixel ``j'``, window centred at ``s c``), up to an output phase that ``|.|^2``
    removes: the 1-D "pad to M, FFT, multiply by the mask, inverse FFT, take the window"
    of the Fourier-filtering model (Verinaud 2004; Fauvarque et al. 2017).

    * finite ``fft_px = M``: ``C_s[j', j] = k(s c + j' - j)`` with
      ``k(d) = (1/M) sum_f m1(f) exp(2 pi i d f / M)`` over the half-integer focal grid
      (inverse DFT of :func:`pyramid_mask_1d`); the real part of ``2 C_s`` is the identity
      to rounding error (checked).
    * ``fft_px = None``: the limit M -> infinity (continuous focal plane, no periodic
      copies of the pupil images), in closed form:
      ``R_+(D) = h(D) - h(D + 2c)`` and ``R_-(D) = -h(D) + h(D - 2c)`` with
      ``D = j' - j`` and ``h`` the discrete Hilbert kernel (:func:`hilbert_kernel`):
      each facet passes half the spectrum (``(delta +- i h) / 2``, knife-edge / sign
      filter) and the facet of the other image adds the tail of its own halo.

    Parameters
    ----------
    n : pupil pixels across.
    shift_px : c > n / 2, offset of each image centre from the axis [pupil px].
    fft_px : M >= 4 c (even), or None for the continuous limit.

    Returns
    -------
    (R_plus, R_minus), each (n, n) float64.
    """
    delta = np.arange(n)[:, None] - np.arange(n)[None, :]
    if fft_px is None:
        return (hilbert_kernel(delta) - hilbert_kernel(delta + 2 * shift_px),
                -hilbert_kernel(delta) + hilbert_kernel(delta - 2 * shift_px))
    m1 = pyramid_mask_1d(fft_px, shift_px)
    d = np.arange(-(n - 1) - shift_px, n + shift_px)       # every d needed below
    kern = np.fft.ifft(m1)[d % fft_px] * np.exp(1j * np.pi * d / fft_px)
    out = []
    for sgn in (1, -1):
        c2 = 2.0 * kern[delta + sgn * shift_px - d[0]]
        err = np.abs(c2.real - np.eye(n)).max()
        if err > 1e-9:
            raise RuntimeError(f"pyramid operator lost its structure (error {err:.1e})")
        out.append(c2.imag)
    return out[0], out[1]


# ---- kernels ------------------------------------------------------------------------

#: Smallest half-block size ``h`` for which the checkerboard products use the Karatsuba
#: split (:func:`karatsuba_blocks`): below it the smaller BLAS calls and the extra passes
#: cost more than the quarter of the multiply-adds they save (measured on this machine:
#: x0.92 of the images' time at 216 px, ``h = 54``; x1.10 at 108 px, x1.20 at 72 px;
#: docs/PERFORMANCE.md).
KARATSUBA_MIN_HALF = 48


@njit(cache=True)
def _row_transform_numba(s, g, out):
    """``T_sx = E (I + i R_sx)^T`` from ``S = [Er; Ei]`` and ``G = S R^T`` (``R`` =
    ``[R_+; R_-]``): ``out = [Tr_+, Tr_-, Ti_+, Ti_-]`` with ``Tr = Er - Ei R^T`` and
    ``Ti = Ei + Er R^T`` (``(n, 4n)``)."""
    n = s.shape[1]
    for i in range(n):
        for b in range(2):
            for j in range(n):
                er = s[i, j]
                ei = s[n + i, j]
                out[i, b * n + j] = er - g[n + i, b * n + j]
                out[i, (2 + b) * n + j] = ei + g[i, b * n + j]


def bin_images_numpy(t: np.ndarray, q: np.ndarray, px_per_subap: int) -> np.ndarray:
    """Binned pupil images from the row-transformed field (numpy reference of
    :func:`bin_images_numba`).

    The field of image ``(sy, sx)`` is ``F = (I + i R_sy) T_sx``, i.e.
    ``Fr = Tr_sx - R_sy Ti_sx`` and ``Fi = Ti_sx + R_sy Tr_sx`` with ``Q = R T``; the
    image is ``|F|^2 / 16`` (``B_s = (I + i R_s) / 2`` on each axis) summed over
    ``p x p`` pupil pixels and divided by ``p^2`` (units of one full subaperture's light).

    Parameters
    ----------
    t : (n, 4n) ``[Tr_+, Tr_-, Ti_+, Ti_-]``.
    q : (2n, 4n) ``[R_+; R_-] @ t``.
    px_per_subap : p, pupil pixels per subaperture side.

    Returns
    -------
    (4, n/p, n/p) float64, order ``(+x,+y), (+x,-y), (-x,+y), (-x,-y)``.
    """
    n = t.shape[0]
    p = px_per_subap
    ns = n // p
    t = t.astype(np.float64)
    q = q.astype(np.float64)
    out = np.empty((4, ns, ns))
    for k, (by, bx) in enumerate(((0, 0), (1, 0), (0, 1), (1, 1))):
        tr = t[:, bx * n:(bx + 1) * n]
        ti = t[:, (2 + bx) * n:(3 + bx) * n]
        fr = tr - q[by * n:(by + 1) * n, (2 + bx) * n:(3 + bx) * n]
        fi = ti + q[by * n:(by + 1) * n, bx * n:(bx + 1) * n]
        inten = (fr ** 2 + fi ** 2) / 16.0
        out[k] = inten.reshape(ns, p, ns, p).sum(axis=(1, 3)) / p ** 2
    return out


@njit(inline="always")
def _bin_row_segments(row, p, zero, out_row):
    """Add the sums of ``row``'s consecutive ``p``-pixel segments (each summed in pixel
    order from ``zero``, in the precision of ``row``) to ``out_row`` (one detector row of
    one image): the binning step shared by :func:`bin_images_numba` and
    :func:`bin_images_split_numba` (inlined, so both compile the same loop)."""
    for b in range(out_row.shape[0]):
        acc = zero
        for jj in range(p):
            acc += row[b * p + jj]
        out_row[b] += acc


@njit(inline="always")
def _scale_images(out, scale):
    """``out *= scale`` element by element (the binned images' ``1 / (16 p^2)``)."""
    for k in range(out.shape[0]):
        for a in range(out.shape[1]):
            for b in range(out.shape[2]):
                out[k, a, b] *= scale


@njit(cache=True, fastmath=True)
def bin_images_numba(t, q, px_per_subap):
    """numba version of :func:`bin_images_numpy` (same formula and output; intensities
    summed per detector-pixel row segment in the precision of ``t``, float64
    accumulation)."""
    n = t.shape[0]
    p = px_per_subap
    ns = n // p
    out = np.zeros((4, ns, ns))
    row = np.empty(n, t.dtype)
    zero = np.zeros(1, t.dtype)[0]
    for k in range(4):
        by = k % 2
        bx = k // 2
        c0 = bx * n
        c1 = (2 + bx) * n
        for i in range(n):
            ri = by * n + i
            bi = i // p
            for j in range(n):
                fr = t[i, c0 + j] - q[ri, c1 + j]
                fi = t[i, c1 + j] + q[ri, c0 + j]
                row[j] = fr * fr + fi * fi
            _bin_row_segments(row, p, zero, out[k, bi])
    _scale_images(out, 1.0 / (16.0 * p * p))
    return out


@njit(cache=True)
def _row_transform_split_numba(se, so, g_even, g_odd, t_even, t_odd):
    """:func:`_row_transform_numba` for the checkerboard operators (``R_s[j', j] = 0`` for
    even ``j' - j``, :func:`checkerboard_blocks`), on the even / odd columns
    ``se, so`` of ``S = [Er; Ei]``: ``g_even = so [B_+; B_-]^T`` holds the output columns
    ``j'`` even and ``g_odd = se [A_+; A_-]^T`` the odd ones.  Row ``i`` of ``T`` goes to
    ``t_even[i // 2]`` (even ``i``) or ``t_odd[i // 2]`` (odd ``i``); each of its four
    blocks ``[Tr_+, Tr_-, Ti_+, Ti_-]`` holds the even columns, then the odd ones (same
    values as the dense kernel, contiguous loops)."""
    n = se.shape[0] // 2
    ne = se.shape[1]
    no = so.shape[1]
    for i in range(n):
        row = t_even[i // 2] if i % 2 == 0 else t_odd[i // 2]
        for b in range(2):
            cr = b * n
            ci = (2 + b) * n
            for jj in range(ne):
                row[cr + jj] = se[i, jj] - g_even[n + i, b * ne + jj]
                row[ci + jj] = se[n + i, jj] + g_even[i, b * ne + jj]
            for jj in range(no):
                row[cr + ne + jj] = so[i, jj] - g_odd[n + i, b * no + jj]
                row[ci + ne + jj] = so[n + i, jj] + g_odd[i, b * no + jj]


@njit(cache=True, fastmath=True)
def bin_images_split_numba(t_even, t_odd, q_even, q_odd, px_per_subap):
    """:func:`bin_images_numba` on the layout of :func:`_row_transform_split_numba`:
    ``T`` row ``i`` is ``t_even[i // 2]`` / ``t_odd[i // 2]`` (even / odd ``i``), its
    column blocks even columns first; ``Q = [R_+; R_-] T`` row ``(b, i)`` is
    ``q_even[b ne + i // 2]`` / ``q_odd[b no + i // 2]`` (``ne, no`` = numbers of even,
    odd pixels).  Same formula, order of operations and output as
    :func:`bin_images_numba` (each detector pixel's row segment summed in pixel order)."""
    n = t_even.shape[1] // 4
    ne = (n + 1) // 2
    no = n // 2
    p = px_per_subap
    ns = n // p
    out = np.zeros((4, ns, ns))
    row_eo = np.empty(n, t_even.dtype)    # intensities, even columns then odd ones
    row = np.empty(n, t_even.dtype)       # the same in column order
    zero = np.zeros(1, t_even.dtype)[0]
    for k in range(4):
        by = k % 2
        bx = k // 2
        c0 = bx * n
        c1 = (2 + bx) * n
        for i in range(n):
            if i % 2 == 0:
                trow = t_even[i // 2]
                qrow = q_even[by * ne + i // 2]
            else:
                trow = t_odd[i // 2]
                qrow = q_odd[by * no + i // 2]
            bi = i // p
            for jj in range(n):
                fr = trow[c0 + jj] - qrow[c1 + jj]
                fi = trow[c1 + jj] + qrow[c0 + jj]
                row_eo[jj] = fr * fr + fi * fi
            for jj in range(no):
                row[2 * jj] = row_eo[jj]
                row[2 * jj + 1] = row_eo[ne + jj]
            if ne > no:
                row[n - 1] = row_eo[ne - 1]
            _bin_row_segments(row, p, zero, out[k, bi])
    _scale_images(out, 1.0 / (16.0 * p * p))
    return out


def checkerboard_blocks(r_plus: np.ndarray, r_minus: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray] | None:
    """The nonzero blocks of the operators when they are checkerboards, else None.

    The discrete Hilbert kernel vanishes at even lags (:func:`hilbert_kernel`) and the
    image shift ``2 c`` is even, so the closed-form operators satisfy ``R_s[j', j] = 0``
    whenever ``j' - j`` is even: an odd output pixel depends only on the even input
    pixels and vice versa.  Each product with ``R`` then splits into two products of half
    the inner length (half the multiply-adds), with the terms of every sum in the same
    order as in the dense product.

    Returns
    -------
    ``(A, B)``: ``A = [R_+[odd, even]; R_-[odd, even]]`` (``2 no x ne``) and
    ``B = [R_+[even, odd]; R_-[even, odd]]`` (``2 ne x no``), float64, with ``ne, no`` the
    numbers of even and odd pixels; None when some entry at an even lag is nonzero (the
    finite-``M`` operators).
    """
    n = r_plus.shape[0]
    even_lag = (np.arange(n)[:, None] - np.arange(n)[None, :]) % 2 == 0
    if np.any(r_plus[even_lag] != 0) or np.any(r_minus[even_lag] != 0):
        return None
    a = np.vstack([r_plus[1::2, 0::2], r_minus[1::2, 0::2]])
    b = np.vstack([r_plus[0::2, 1::2], r_minus[0::2, 1::2]])
    return a, b


def karatsuba_blocks(m: np.ndarray, dtype) -> tuple | None:
    """The three half-size blocks of a Karatsuba split of two stacked Toeplitz blocks.

    ``m = [M_+; M_-]`` (``2 h2 x h2``, ``h2 = 2 h``), each ``M`` Toeplitz, hence
    ``M = [[M00, M01], [M10, M00]]`` with ``h x h`` blocks (the two diagonal blocks
    are equal).  Then ``M Y = [P + (M01 - M00) Y1; P + (M10 - M00) Y0]`` with
    ``P = M00 (Y0 + Y1)``: three block products instead of four, 3/4 of the multiply-adds
    (Karatsuba & Ofman 1962, Dokl. Akad. Nauk SSSR 145, 293, applied to the 2 x 2 blocks
    of a Toeplitz matrix).  The sums are grouped otherwise than in ``M Y``:
    float32 rounding differs (measured and tested in ``tests/test_pyramid.py``).

    Returns
    -------
    ``(K00, K01, K10)`` in ``dtype``, contiguous:
    ``K00 = [M_+00; M_-00]``, ``K01 = [M_+01 - M_+00; M_-01 - M_-00]``,
    ``K10 = [M_+10 - M_+00; M_-10 - M_-00]`` (each ``2 h x h``; differences formed in
    float64); None unless ``m`` is two square Toeplitz blocks of even size.
    """
    h2 = m.shape[1]
    if m.shape[0] != 2 * h2 or h2 % 2 or h2 < 2:
        return None
    h = h2 // 2
    blocks = []
    for mm in (m[:h2], m[h2:]):
        if not (np.array_equal(mm[1:, 1:], mm[:-1, :-1])):      # Toeplitz
            return None
        blocks.append((mm[:h, :h], mm[:h, h:] - mm[:h, :h], mm[h:, :h] - mm[:h, :h]))
    out = []
    for k in range(3):
        km = np.ascontiguousarray(np.vstack([blocks[0][k], blocks[1][k]]), dtype=dtype)
        out.append(km)
    return tuple(out)


@njit(cache=True)
def _kara_sum_halves(y, out):
    """``out = Y0 + Y1``, the sum of the two row halves of ``y`` (the input of the
    Karatsuba split's product with ``M00``)."""
    h = y.shape[0] // 2
    for i in range(h):
        for j in range(y.shape[1]):
            out[i, j] = y[i, j] + y[h + i, j]


@njit(cache=True)
def _kara_combine(p, q0, q1, out):
    """The outputs of the Karatsuba split: for each operator ``s`` (``M_+``, ``M_-``: the
    row halves of ``p, q0, q1``) the first half of its rows is ``P_s + Q1_s``, the
    second ``P_s + Q0_s``."""
    h = p.shape[0] // 2
    for s in range(2):
        for i in range(h):
            for j in range(p.shape[1]):
                out[2 * s * h + i, j] = p[s * h + i, j] + q1[s * h + i, j]
                out[(2 * s + 1) * h + i, j] = p[s * h + i, j] + q0[s * h + i, j]


def _karatsuba_left(kb, y, out, buf_sum, buf_p, buf_q0, buf_q1):
    """``out = [M_+; M_-] @ y`` by the Karatsuba split :func:`karatsuba_blocks` ``kb``
    (``y`` ``2h x m``, ``out`` ``4h x m``; scratch ``buf_sum`` ``h x m``, the others
    ``2h x m``)."""
    k00, k01, k10 = kb
    h = k00.shape[1]
    _kara_sum_halves(y, buf_sum)
    np.matmul(k00, buf_sum, out=buf_p)
    np.matmul(k01, y[h:], out=buf_q1)
    np.matmul(k10, y[:h], out=buf_q0)
    _kara_combine(buf_p, buf_q0, buf_q1, out)


def slopes_numpy(frame: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, float]:
    """Globally normalised slopes maps of valid subapertures (numpy reference of
    :func:`slopes_numba`).

    ``Sx = (I1 + I2 - I3 - I4) / <I>``, ``Sy = (I1 - I2 + I3 - I4) / <I>`` with
    ``<I> = mean over valid subapertures of (I1 + I2 + I3 + I4)`` (open choice, see
    ``docs/physics/pyramid.md``); zeros when ``<I> <= 0``.

    Parameters
    ----------
    frame : (4, ns, ns) images (any units), order ``(+x,+y), (+x,-y), (-x,+y), (-x,-y)``.
    valid : (ns, ns) bool.

    Returns
    -------
    ((2 nv,) float64 ``[Sx_valid, Sy_valid]`` row-major over ``valid``, ``<I>``).
    """
    f = np.asarray(frame, dtype=np.float64)
    i1, i2, i3, i4 = f[0][valid], f[1][valid], f[2][valid], f[3][valid]
    mean = float((i1 + i2 + i3 + i4).mean()) if i1.size else 0.0
    if not mean > 0:
        return np.zeros(2 * i1.size), mean
    return np.concatenate([(i1 + i2 - i3 - i4) / mean, (i1 - i2 + i3 - i4) / mean]), mean


@njit(cache=True)
def slopes_numba(frame, iy, ix):
    """numba version of :func:`slopes_numpy` (same formula and output) with ``valid``
    given as index arrays ``iy, ix`` (``np.nonzero(valid)``)."""
    nv = iy.shape[0]
    out = np.zeros(2 * nv)
    tot = 0.0
    for v in range(nv):
        a, b = iy[v], ix[v]
        i1 = frame[0, a, b]
        i2 = frame[1, a, b]
        i3 = frame[2, a, b]
        i4 = frame[3, a, b]
        tot += i1 + i2 + i3 + i4
        out[v] = i1 + i2 - i3 - i4
        out[nv + v] = i1 - i2 + i3 - i4
    if nv == 0:
        return out, 0.0
    mean = tot / nv
    if not mean > 0.0:
        return np.zeros(2 * nv), mean
    for k in range(2 * nv):
        out[k] /= mean
    return out, mean


# ---- sensor -------------------------------------------------------------------------


@dataclass(frozen=True)
class Pyramid:
    """An unmodulated pyramid WFS with everything precomputed; build with
    :func:`make_pyramid`.

    Signals are ``[Sx_1..Sx_nv, Sy_1..Sy_nv]`` over the valid subapertures in row-major
    order (``np.nonzero(valid)``), dimensionless (module docstring).  Calls reuse
    preallocated scratch buffers: one instance must not be used by two threads at once
    (separate processes, as joblib uses, are fine).

    Attributes
    ----------
    n_subap : subapertures (detector pixels per pupil image) across.
    valid : (n_subap, n_subap) bool, subapertures used.
    illumination : (n_subap, n_subap) geometric illuminated fraction of each subaperture.
    wavelength_m : WFS wavelength [m].
    px_per_subap : pupil pixels p per subaperture side.
    gap_px : separation between adjacent pupil images [pupil px] (2 c - n).
    shift_px : c, offset of each pupil image centre from the axis [pupil px].
    fft_px : M, focal-plane samples across, or None for the continuous focal plane
        (M -> infinity, the default).
    reference_signal : (n_meas,) noise-free signal of a flat wavefront (subtracted).
    flat_images : (4, n_subap, n_subap) noise-free images of a flat wavefront.
    precision : "float32" (default) or "float64", the arithmetic of :meth:`images`
        (float32: images within 2e-6 of the peak, signals within 1e-5 of the largest
        signal of the float64 result; tested).
    checkerboard : True if :meth:`images` runs the checkerboard path (half the
        multiply-adds; :func:`checkerboard_blocks`): always when the operators are
        checkerboards (the default ``fft_px=None``).  It sums the same nonzero terms in
        the same order as the dense products; a BLAS that accumulates each product in
        order over the inner index gives the dense products' bits (OpenBLAS on the
        AVX-512 machine of the first pass, pupils of 96 px and more); otherwise (the same
        OpenBLAS on the AVX2 machine of the second pass; 60-72 px on either) they differ
        at float32 rounding: measured <= 2e-7 of the peak image (each path within
        1.7e-7 of the float64 images), tested within 1e-6.  Before
        issue 21's second pyramid pass the path was taken only where it reproduced the
        dense products to the bit.
    """

    n_subap: int
    valid: np.ndarray
    illumination: np.ndarray
    wavelength_m: float
    px_per_subap: int
    gap_px: int
    shift_px: int
    fft_px: int | None
    reference_signal: np.ndarray
    flat_images: np.ndarray
    precision: str
    checkerboard: bool
    _amplitude: np.ndarray     # (n, n) float64 pupil amplitude
    _amplitude32: np.ndarray   # (n, n) pupil amplitude in the working precision
    _r_plus: np.ndarray        # (n, n) float64 R_+
    _r_minus: np.ndarray       # (n, n) float64 R_-
    _r_stack: np.ndarray       # (2n, n) [R_+; R_-], working precision (dense path)
    _r_stack_t: np.ndarray     # (n, 2n) its transpose (contiguous)
    _iy: np.ndarray            # valid subaperture rows
    _ix: np.ndarray            # valid subaperture columns
    _buf_s: np.ndarray         # (2n, n) scratch [Er; Ei]
    _buf_g: np.ndarray         # (2n, 2n) scratch S R^T (dense path)
    _buf_t: np.ndarray         # (n, 4n) scratch row-transformed field (dense path)
    _buf_q: np.ndarray         # (2n, 4n) scratch R T (dense path)
    _buf_ph: np.ndarray        # (n, n) scratch phase [rad]
    # checkerboard path (checkerboard_blocks): (A, A^T, B, B^T) in the working precision,
    # the scratch (S_even, S_odd, G_even, G_odd, T_even, T_odd, Q_even, Q_odd) and
    # (phase_even, phase_odd, amplitude_even, amplitude_odd) of the even / odd columns;
    # None for the dense (finite-M) operators
    _split: tuple | None
    _split_buf: tuple | None
    _split_field: tuple | None
    # Karatsuba split of the checkerboard blocks (karatsuba_blocks of A and B) and the
    # scratch of the second products (sum, P, Q0, Q1); None when not used
    _kara: tuple | None = None
    _kara_buf: tuple | None = None
    #: (n, n) bool pupil pixels of the OPD vectors :meth:`measure` takes
    #: (:class:`caosweep.optics.wfs.WavefrontSensor`), and the float64 scratch grid they
    #: are placed on (zeros outside the pupil)
    pupil_mask: np.ndarray | None = None
    _grid: np.ndarray | None = None

    @property
    def karatsuba(self) -> bool:
        """True if the checkerboard path multiplies by the Karatsuba split of its Toeplitz
        blocks (:func:`karatsuba_blocks`; even numbers of even and odd pixels, half of
        them >= ``KARATSUBA_MIN_HALF``)."""
        return self._kara is not None

    @property
    def n_valid(self) -> int:
        return int(self._iy.size)

    @property
    def n_meas(self) -> int:
        return 2 * self.n_valid

    @property
    def n_pupil(self) -> int:
        return self._amplitude.shape[0]

    @property
    def focal_samples_per_lambda_d(self) -> float:
        """Focal-plane sampling: ``M / n`` samples per lambda/D (pitch ``(n/M) lambda/D``);
        infinite for the continuous focal plane."""
        return math.inf if self.fft_px is None else self.fft_px / self.n_pupil

    @property
    def field_of_view_lambda_d(self) -> float:
        """Focal-plane field of view across [lambda/D]: ``n`` (``n`` pupil pixels)."""
        return float(self.n_pupil)

    def _check_opd(self, opd_m: np.ndarray) -> np.ndarray:
        opd = np.ascontiguousarray(opd_m, dtype=np.float64)
        if opd.shape != self._amplitude.shape:
            raise ValueError(f"opd_m must have shape {self._amplitude.shape}, got {opd.shape}")
        return opd

    def images(self, opd_m: np.ndarray) -> np.ndarray:
        """Noise-free binned pupil images ``(4, n_subap, n_subap)`` for the OPD map.

        ``I_(sy,sx) = |(I + i R_sy) E (I + i R_sx)^T|^2 / 16`` binned over ``p x p`` pupil
        pixels and divided by ``p^2``: light per detector pixel in units of one full
        ``d x d`` subaperture (module docstring; Verinaud 2004; Fauvarque et al. 2017).
        Order ``(+x,+y), (+x,-y), (-x,+y), (-x,-y)``.
        """
        opd = self._check_opd(opd_m)
        if self.checkerboard:
            return self._images_split(opd)
        return self._images_dense(opd)

    def _images_split(self, opd: np.ndarray, karatsuba: bool = True) -> np.ndarray:
        """:meth:`images` by the checkerboard path (:func:`checkerboard_blocks`): every
        product on the even / odd columns separately, half the multiply-adds; with
        ``karatsuba`` (and :attr:`karatsuba`) the two second products (``R T``, 2/3 of
        the multiply-adds) by their Karatsuba split (:func:`karatsuba_blocks`), 3/4 of
        theirs.  (The same split of the first products, ``S R^T`` on column halves,
        gained nothing measurable with its extra passes and is not used.)"""
        k = 2.0 * np.pi / self.wavelength_m
        a, a_t, b, b_t = self._split
        se, so, ge, go, te, to, qe, qo = self._split_buf
        ph_e, ph_o, amp_e, amp_o = self._split_field
        _pupil_field(opd[:, 0::2], k, amp_e, ph_e, se)
        _pupil_field(opd[:, 1::2], k, amp_o, ph_o, so)
        np.matmul(se, a_t, out=go)
        np.matmul(so, b_t, out=ge)
        _row_transform_split_numba(se, so, ge, go, te, to)
        if karatsuba and self._kara is not None:
            ka, kb = self._kara
            _karatsuba_left(ka, te, qo, *self._kara_buf)
            _karatsuba_left(kb, to, qe, *self._kara_buf)
        else:
            np.matmul(a, te, out=qo)
            np.matmul(b, to, out=qe)
        return bin_images_split_numba(te, to, qe, qo, self.px_per_subap)

    def _images_dense(self, opd_m: np.ndarray | None = None) -> np.ndarray:
        """The dense products of :meth:`images` on the field of ``opd_m`` (by default the
        one already in ``_buf_s``; any operators: the finite-M path, and the
        checkerboard path's test reference)."""
        s, g, t, q = self._buf_s, self._buf_g, self._buf_t, self._buf_q
        if opd_m is not None:
            _pupil_field(self._check_opd(opd_m), 2.0 * np.pi / self.wavelength_m,
                         self._amplitude32, self._buf_ph, s)
        np.matmul(s, self._r_stack_t, out=g)
        _row_transform_numba(s, g, t)
        np.matmul(self._r_stack, t, out=q)
        return bin_images_numba(t, q, self.px_per_subap)

    def images_reference(self, opd_m: np.ndarray) -> np.ndarray:
        """Plain-numpy complex128 implementation of :meth:`images`; tests compare the two.

        Finite ``fft_px``: the literal 2-D FFT of the Fourier-filtering model (pad to
        ``M x M``, half-pixel tilt, FFT, pyramid mask, inverse FFT, four windows,
        ``|.|^2``, binning).  ``fft_px = None``: the complex matrix products
        ``|B_sy E B_sx^T|^2`` with ``B_s = (I + i R_s) / 2`` from
        :func:`pyramid_operators`.
        """
        opd = self._check_opd(opd_m)
        if self.fft_px is not None:
            return _images_fft(opd, self._amplitude, self.wavelength_m, self.fft_px,
                               self.shift_px, self.px_per_subap)[0]
        n, p = self.n_pupil, self.px_per_subap
        ns = n // p
        e = self._amplitude * np.exp(2j * np.pi * opd / self.wavelength_m)
        b = {s: (np.eye(n) + 1j * r) / 2 for s, r in ((1, self._r_plus),
                                                      (-1, self._r_minus))}
        ims = np.empty((4, ns, ns))
        for k, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            inten = np.abs(b[sy] @ e @ b[sx].T) ** 2
            ims[k] = inten.reshape(ns, p, ns, p).sum(axis=(1, 3)) / p ** 2
        return ims

    def frame(self, opd_m: np.ndarray, photons_per_subap: float,
              rng: np.random.Generator | None = None, ron_e: float = 0.0,
              gaussian_above_e: float = 0.0) -> np.ndarray:
        """Detector frame ``(4, n_subap, n_subap)`` [e-]: ``photons_per_subap * images``
        with Poisson and read-out noise on every pixel of the four images
        (:func:`caosweep.optics.detector.add_detector_noise`; noiseless when ``rng`` is
        None).  ``photons_per_subap`` are detected photo-electrons through one full
        ``d x d`` subaperture per frame; ``gaussian_above_e``: the fast path's Gaussian
        photon noise on bright pixels (0: none)."""
        if not photons_per_subap >= 0:
            raise ValueError(f"photons_per_subap must be >= 0, got {photons_per_subap}")
        return add_detector_noise(photons_per_subap * self.images(opd_m), ron_e, rng,
                                  gaussian_above_e)

    def _slopes(self, frame: np.ndarray) -> tuple[np.ndarray, float]:
        f = np.ascontiguousarray(frame, dtype=np.float64)
        if f.shape != (4, self.n_subap, self.n_subap):
            raise ValueError(f"frame must have shape {(4, self.n_subap, self.n_subap)}, "
                             f"got {f.shape}")
        return slopes_numba(f, self._iy, self._ix)

    def raw_signal(self, frame: np.ndarray) -> np.ndarray:
        """Normalised slopes maps ``(n_meas,)`` of a frame, reference not subtracted;
        zeros if the mean valid-subaperture flux is <= 0."""
        return self._slopes(frame)[0]

    def signal(self, frame: np.ndarray) -> np.ndarray:
        """Signal ``(n_meas,)``: globally normalised slopes maps ``[Sx, Sy]`` of the valid
        subapertures minus the flat-wavefront reference.  A frame without positive mean
        flux carries no information and gives zeros."""
        raw, mean = self._slopes(frame)
        if not mean > 0:
            return raw
        return raw - self.reference_signal

    def measure(self, opd_m: np.ndarray, photons_per_subap: float,
                rng: np.random.Generator | None = None, ron_e: float = 0.0,
                gaussian_above_e: float = 0.0) -> np.ndarray:
        """``signal(frame(opd, photons_per_subap, rng, ron_e))`` of the OPD ``opd_m``
        over the pupil pixels (``pupil_mask`` order; the
        :class:`caosweep.optics.wfs.WavefrontSensor` interface), placed on the pupil grid
        with zeros outside the pupil."""
        opd = place_on_grid(opd_m, self.pupil_mask, self._grid)
        return self.signal(self.frame(opd, photons_per_subap, rng, ron_e,
                                      gaussian_above_e))


def _pupil_field(opd_m, k_rad_per_m, amplitude, ph, out):
    """``out = [Er; Ei] = [A cos(k opd); A sin(k opd)]`` in the precision of ``out``
    (numpy's SIMD cos / sin; ``ph`` is the phase scratch of ``opd_m``'s shape)."""
    m = ph.shape[0]
    np.multiply(opd_m, k_rad_per_m, out=ph, casting="same_kind")
    np.cos(ph, out=out[:m])
    np.sin(ph, out=out[m:])
    out[:m] *= amplitude
    out[m:] *= amplitude


def _images_fft(opd_m, amplitude, wavelength_m, fft_px, shift_px, px_per_subap):
    """Literal 2-D FFT Fourier-filtering model in complex128 (Verinaud 2004; Fauvarque
    et al. 2017).  Returns (binned images (4, ns, ns), full intensity (M, M) in units of
    pupil-pixel intensity)."""
    n = amplitude.shape[0]
    m, c, p = fft_px, shift_px, px_per_subap
    o = (m - n) // 2
    field = np.zeros((m, m), dtype=np.complex128)
    field[o:o + n, o:o + n] = amplitude * np.exp(2j * np.pi * opd_m / wavelength_m)
    tilt = np.exp(-1j * np.pi * np.arange(m) / m)          # half-pixel focal offset
    field *= tilt[:, None] * tilt[None, :]
    m1 = pyramid_mask_1d(m, c)
    out = np.fft.ifft2(np.fft.fft2(field) * (m1[:, None] * m1[None, :]))
    inten = out.real ** 2 + out.imag ** 2
    win = {+1: slice(o + c, o + c + n), -1: slice(o - c, o - c + n)}
    ns = n // p
    ims = np.empty((4, ns, ns))
    for k, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        ims[k] = inten[win[sy], win[sx]].reshape(ns, p, ns, p).sum(axis=(1, 3)) / p ** 2
    return ims, inten


def make_pyramid(pupil: Pupil, n_subap: int, wavelength_m: float, gap_px: int = 24,
                 min_illumination: float = 0.5, fft_px: int | None = None,
                 precision: str = "float32", karatsuba: bool = True) -> Pyramid:
    """Build an unmodulated pyramid WFS on ``pupil``.

    Parameters
    ----------
    pupil : the telescope pupil; ``pupil.n`` must be a multiple of ``n_subap``.
    n_subap : detector pixels (subapertures) across each pupil image (paper: 18).
    wavelength_m : WFS wavelength [m] (paper: I band, 790e-9).
    gap_px : separation between adjacent pupil images [pupil px]; rounded up by one if
        ``n + gap_px`` is odd (the image shift ``c = (n + gap) / 2`` must be an integer).
    min_illumination : a subaperture is valid if the geometric pupil fills at least this
        fraction of it (see ``docs/physics/pyramid.md`` for why not the flat images).
    fft_px : focal-plane samples M of the FFT model (even, >= 4 c = 2 n + 2 gap, the
        smallest grid holding the four images), or None (default) for the limit
        M -> infinity: a continuous focal plane and no periodic copies of the pupil
        images.  The run time does not depend on M (precomputed operators); with
        ``4 c`` the signals differ from the limit by 10-20 %, with ``16 c`` by < 0.5 %
        (``docs/physics/pyramid.md``).
    precision : "float32" (default) or "float64": the arithmetic of the image products
        (float64 costs ~4x: half-rate GEMMs and scalar-speed cos / sin; see
        :class:`Pyramid`).
    karatsuba : the second products by the Karatsuba split of the checkerboard's
        Toeplitz blocks where it applies (:func:`karatsuba_blocks`, ``Pyramid.karatsuba``):
        3/4 of their multiply-adds (5/6 of the total), the images at float32 rounding
        from the plain products (stated in ``docs/PERFORMANCE.md``, tested); False: the
        plain checkerboard products.

    Returns
    -------
    Pyramid with its flat-wavefront images and reference signal.
    """
    n = pupil.n
    if n_subap < 1 or n % n_subap:
        raise ValueError(f"pupil.n = {n} must be a multiple of n_subap = {n_subap}")
    if not wavelength_m > 0:
        raise ValueError(f"wavelength_m must be > 0, got {wavelength_m}")
    if gap_px < 0:
        raise ValueError(f"gap_px must be >= 0, got {gap_px}")
    if not 0 < min_illumination <= 1:
        raise ValueError(f"min_illumination must be in (0, 1], got {min_illumination}")
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision must be 'float32' or 'float64', got {precision!r}")
    dt = np.dtype(precision)
    shift = (n + gap_px + 1) // 2
    if fft_px is not None and (fft_px < 4 * shift or fft_px % 2):
        raise ValueError(f"fft_px must be even and >= 4 c = {4 * shift}, got {fft_px}")
    p = n // n_subap
    r_plus, r_minus = pyramid_operators(n, shift, fft_px)
    r_stack = np.ascontiguousarray(np.vstack([r_plus, r_minus]), dtype=dt)
    r_stack_t = np.ascontiguousarray(r_stack.T)
    blocks = checkerboard_blocks(r_plus, r_minus)
    split = split_buf = split_field = kara = kara_buf = None
    if blocks is not None:
        ne, no = (n + 1) // 2, n // 2
        split = tuple(np.ascontiguousarray(m, dtype=dt)
                      for m in (blocks[0], blocks[0].T, blocks[1], blocks[1].T))
        split_buf = tuple(np.empty(shape, dt) for shape in (
            (2 * n, ne), (2 * n, no), (2 * n, 2 * ne), (2 * n, 2 * no),
            (ne, 4 * n), (no, 4 * n), (2 * ne, 4 * n), (2 * no, 4 * n)))
        amp_dt = np.asarray(pupil.amplitude, dtype=dt)
        split_field = (np.empty((n, ne), dt), np.empty((n, no), dt),
                       np.ascontiguousarray(amp_dt[:, 0::2]),
                       np.ascontiguousarray(amp_dt[:, 1::2]))
        kara = (karatsuba_blocks(blocks[0], dt), karatsuba_blocks(blocks[1], dt))
        if (ne == no and ne // 2 >= KARATSUBA_MIN_HALF and karatsuba
                and None not in kara):
            h = ne // 2
            kara_buf = tuple(np.empty(shape, dt) for shape in (
                (h, 4 * n), (2 * h, 4 * n), (2 * h, 4 * n), (2 * h, 4 * n)))
        else:
            kara = None
    amp = np.ascontiguousarray(pupil.amplitude, dtype=np.float64)
    illumination = amp.reshape(n_subap, p, n_subap, p).mean(axis=(1, 3))
    valid = illumination >= min_illumination - 1e-12
    iy, ix = (np.ascontiguousarray(a, dtype=np.int64) for a in np.nonzero(valid))
    pyr = Pyramid(n_subap=int(n_subap), valid=valid, illumination=illumination,
                  wavelength_m=float(wavelength_m), px_per_subap=int(p),
                  gap_px=int(2 * shift - n), shift_px=int(shift),
                  fft_px=None if fft_px is None else int(fft_px),
                  reference_signal=np.zeros(2 * iy.size), flat_images=np.zeros(0),
                  precision=precision, checkerboard=split is not None,
                  _amplitude=amp, _amplitude32=amp.astype(dt), _r_plus=r_plus,
                  _r_minus=r_minus, _r_stack=r_stack, _r_stack_t=r_stack_t, _iy=iy, _ix=ix,
                  _buf_s=np.empty((2 * n, n), dt),
                  _buf_g=np.empty((2 * n, 2 * n), dt),
                  _buf_t=np.empty((n, 4 * n), dt),
                  _buf_q=np.empty((2 * n, 4 * n), dt),
                  _buf_ph=np.empty((n, n), dt),
                  _split=split, _split_buf=split_buf, _split_field=split_field,
                  _kara=kara, _kara_buf=kara_buf,
                  pupil_mask=pupil.mask, _grid=np.zeros((n, n)))
    flat = pyr.images(np.zeros((n, n)))
    ref = pyr.raw_signal(flat)
    for a in (valid, illumination, iy, ix, amp, pyr._amplitude32, r_plus, r_minus, r_stack,
              r_stack_t, flat, ref, *(split or ()), *(split_field or ())[2:],
              *(m for kb in (kara or ()) for m in kb)):
        a.setflags(write=False)
    object.__setattr__(pyr, "flat_images", flat)
    object.__setattr__(pyr, "reference_signal", ref)
    return pyr
