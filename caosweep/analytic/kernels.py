"""Numba kernels of the analytic tier's evaluation (issue 18: speed only, no physics).

:func:`interp_lines` is :meth:`caosweep.analytic.temporal.Tables.index` followed by
:meth:`~caosweep.analytic.temporal.Tables.at` and the layer weight, for every layer's line
frequency ``f . v_l``, fused in one pass: the same float64 operations in the same order
(no fast-math, so no fused multiply-add), hence the same numbers bit for bit (tested
against :func:`interp_lines_reference`, the numpy form the model used before).  Fusing
removes the kept interpolation points (about 32 bytes per point and layer: 100-250 MB per
worker for a sweep) and the temporaries of ``np.take``.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(inline="always")
def _cell(fx, fy, ux, uy, f0, step, x_max):   # pragma: no cover
    """:meth:`Tables.index` at the line ``f . v``: the table position clipped to
    ``[0, x_max]`` as (cell ``i``, weight ``t`` of cell ``i + 1``)."""
    x = (fx * ux + fy * uy - f0) / step
    if x < 0.0:
        x = 0.0
    if x > x_max:
        x = x_max
    i = int(x)
    return i, x - i


@numba.njit(cache=True, nogil=True)
def _interp_lines(fx, fy, vx, vy, weights, y, f0, step, x_max, out):   # pragma: no cover
    n = fx.size
    for lay in range(vx.size):
        w, ux, uy = weights[lay], vx[lay], vy[lay]
        for p in range(n):
            i, t = _cell(fx[p], fy[p], ux, uy, f0, step, x_max)
            v = y[i] * (1.0 - t) + y[i + 1] * t
            out[lay, p] = v if w == 1.0 else w * v


def interp_lines(f_hz: np.ndarray, y: np.ndarray, fx, fy, vel, weights) -> np.ndarray:
    """``w_l y(fx v_lx + fy v_ly)`` per layer l, shape ``(L,) + fx.shape``: the table
    ``y`` on the uniform grid ``f_hz`` [Hz] linearly interpolated (clipped to its ends) at
    the temporal frequency of each layer's line; ``fx, fy`` [cycles/m], ``vel`` (L, 2)
    [m/s], ``weights`` (L,).  Bit for bit :func:`interp_lines_reference`."""
    fx = np.asarray(fx, dtype=float)
    fy = np.asarray(fy, dtype=float)
    vel = np.asarray(vel, dtype=float).reshape(-1, 2)
    out = np.empty((vel.shape[0],) + fx.shape)
    f0, step = f_hz[0], f_hz[1] - f_hz[0]
    _interp_lines(np.ascontiguousarray(fx).ravel(), np.ascontiguousarray(fy).ravel(),
                  np.ascontiguousarray(vel[:, 0]), np.ascontiguousarray(vel[:, 1]),
                  np.asarray(weights, dtype=float), np.ascontiguousarray(y, dtype=float),
                  float(f0), float(step), float(f_hz.size - 1.000001),
                  out.reshape(vel.shape[0], -1))
    return out


def interp_lines_reference(f_hz: np.ndarray, y: np.ndarray, fx, fy, vel, weights
                           ) -> np.ndarray:
    """The numpy form (``Tables.index``, ``Tables.at``, ``w * x`` unless ``w == 1``)."""
    f0, step = f_hz[0], f_hz[1] - f_hz[0]
    out = []
    for v, w in zip(np.asarray(vel, float).reshape(-1, 2), weights):
        x = np.clip((np.asarray(fx * v[0] + fy * v[1], dtype=float) - f0) / step, 0.0,
                    f_hz.size - 1.000001)
        i = x.astype(np.intp)
        t = x - i
        r = np.take(y, i)
        r *= 1.0 - t
        r += np.take(y, i + 1) * t
        out.append(r if w == 1.0 else np.multiply(w, r))
    return np.stack(out)


@numba.njit(cache=True, nogil=True)
def _scatter_lines(fx, fy, vx, vy, weights, y, f0, step, x_max, scale, pos, out
                   ):   # pragma: no cover
    for lay in range(vx.size):
        w, ux, uy = weights[lay], vx[lay], vy[lay]
        for p in range(fx.size):
            i, t = _cell(fx[p], fy[p], ux, uy, f0, step, x_max)
            v = y[i] * (1.0 - t) + y[i + 1] * t              # Tables.at
            if w != 1.0:
                v = w * v
            out[lay, pos[p]] = v * scale[p]


def _grid_args(f_hz):
    return float(f_hz[0]), float(f_hz[1] - f_hz[0]), float(f_hz.size - 1.000001)


def _v(vel):
    vel = np.asarray(vel, dtype=float).reshape(-1, 2)
    return np.ascontiguousarray(vel[:, 0]), np.ascontiguousarray(vel[:, 1])


def scatter_lines(f_hz, y, fx, fy, vel, weights, scale, pos, out) -> None:
    """``out.reshape(L, -1)[:, pos] = interp_lines(...) * scale`` in place, without the
    temporaries, bit for bit: ``out[l, pos[p]] = (w_l y(f_p . v_l)) * scale[p]``; ``out``
    (L, ...) C-contiguous float64 (else ValueError: a reshape would write into a copy)."""
    if not (out.flags.c_contiguous and out.dtype == np.float64):
        raise ValueError("scatter_lines: out must be a C-contiguous float64 array")
    _scatter_lines(fx, fy, *_v(vel), np.asarray(weights, dtype=float), y,
                   *_grid_args(f_hz), scale, pos, out.reshape(out.shape[0], -1))


@numba.njit(cache=True, nogil=True)
def _alias_sum(gx, gy, vx, vy, lines_a, yb, wb, f0, step, x_max, src, out
               ):   # pragma: no cover
    n_a, n_c = gx.shape
    for c in range(n_c):
        out[c] = 0.0
    for lay in range(vx.size):
        ux, uy, w = vx[lay], vy[lay], wb[lay]
        for a in range(n_a):
            for c in range(n_c):
                i, t = _cell(gx[a, c], gy[a, c], ux, uy, f0, step, x_max)
                vb = yb[i] * (1.0 - t) + yb[i + 1] * t
                if w != 1.0:
                    vb = w * vb
                out[c] += src[a, c] * (lines_a[lay, a, c] * vb)


def alias_sum(f_hz, lines_a, yb, wb, gx, gy, vel, src) -> np.ndarray:
    """``np.sum(src[None] * (lines_a * interp_lines(f_hz, yb, gx, gy, vel, wb)), axis=(0,
    1))`` for ``gx, gy, src`` of shape (A, C) and ``lines_a`` (L, A, C) (the other table's
    lines, kept by the caller): the aliases' line powers summed over layers and aliases in
    numpy's order (layer, then alias), bit for bit, without the (L, A, C) temporaries."""
    gx = np.ascontiguousarray(gx, dtype=float)
    out = np.empty(gx.shape[1])
    _alias_sum(gx, np.ascontiguousarray(gy, dtype=float), *_v(vel),
               np.ascontiguousarray(lines_a, dtype=float), yb, np.asarray(wb, dtype=float),
               *_grid_args(f_hz), np.ascontiguousarray(src, dtype=float), out)
    return out


@numba.njit(cache=True, nogil=True)
def _pyramid_layers(gx, gy, vx, vy, wl, h1, q2, f0, step, x_max, in1, out
                    ):   # pragma: no cover
    n_a, n_c = gx.shape
    for a in range(n_a):
        for c in range(n_c):
            out[a, c] = 0.0
    for lay in range(vx.size):
        ux, uy, w = vx[lay], vy[lay], wl[lay]
        for a in range(n_a):
            for c in range(n_c):
                i, t = _cell(gx[a, c], gy[a, c], ux, uy, f0, step, x_max)
                s = 1.0 - t
                h = h1[i] * s + h1[i + 1] * t
                if w != 1.0:
                    h = w * h
                h = h if in1[a, c] else w                   # branch-free select
                out[a, c] += h * (q2[i] * s + q2[i + 1] * t)


def pyramid_layers(f_hz, h1, q2, gx, gy, vel, wl, in1) -> np.ndarray:
    """``np.sum(np.where(in1[None], interp_lines(h1, wl), wl[:, None, None]) *
    interp_lines(q2, 1), axis=0)``: the pyramid aliases' turbulent line power summed over
    layers (stage-1 residual inside its region, the turbulence beyond), bit for bit."""
    gx = np.ascontiguousarray(gx, dtype=float)
    out = np.empty(gx.shape)
    _pyramid_layers(gx, np.ascontiguousarray(gy, dtype=float), *_v(vel),
                    np.asarray(wl, dtype=float), h1, q2, *_grid_args(f_hz),
                    np.ascontiguousarray(in1), out)
    return out


@numba.njit(cache=True, nogil=True)
def _mean16(x, out):   # pragma: no cover
    for p in range(out.size):
        r0 = x[p, 0] + x[p, 8]
        r1 = x[p, 1] + x[p, 9]
        r2 = x[p, 2] + x[p, 10]
        r3 = x[p, 3] + x[p, 11]
        r4 = x[p, 4] + x[p, 12]
        r5 = x[p, 5] + x[p, 13]
        r6 = x[p, 6] + x[p, 14]
        r7 = x[p, 7] + x[p, 15]
        out[p] = (((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))) / 16.0


def mean_last(x: np.ndarray) -> np.ndarray:
    """``x.mean(-1)``: for a C-ordered float64 ``x`` with 16 points on its last axis the
    sum in numpy's pairwise order (8 partial sums, then a tree; numpy's ``pairwise_sum``
    for 8 <= n <= 128) divided by 16, bit for bit; otherwise numpy itself."""
    if x.shape[-1] != 16 or x.dtype != np.float64 or not x.flags.c_contiguous:
        return x.mean(-1)
    out = np.empty(x.shape[:-1])
    _mean16(x.reshape(-1, 16), out.reshape(-1))
    return out
