"""Deformable mirrors: a square grid of actuators with Gaussian influence functions.

Geometry (open choice, documented in docs/physics/dm_and_modes.md): ``n_act x n_act``
actuators in Fried geometry with the SH, spanning the pupil diameter exactly, pitch
``D / (n_act - 1)`` (37 actuators for 36 subapertures: actuators on subaperture corners).
Influence function (open choice): a Gaussian whose value at the neighbouring actuator is the
mechanical coupling ``c``,

    IF(r) = c ** ((r / pitch) ** 2)        (e.g. Tyson, "Principles of Adaptive Optics", 4th ed.,
                                           Sec. 6; OOMAO/OOPAO use the same family)

truncated at ``truncate_pitch`` pitches to keep the matrix sparse.  An actuator is valid when its
centre lies within ``pitch * margin`` of an illuminated pupil pixel (default margin 0.75 keeps the
edge actuators of the Fried geometry and drops the corners, which see almost no light).

The mirror surface is linear: ``opd_m = influence @ commands_m`` over the pupil pixels, with
commands in metres of OPD at the actuator peak (computed from one shared influence stencil
when the pitch is a whole number of pixels: :func:`surface_stencils`; as a polyphase
convolution of the actuator lattice, :func:`lattice_surface`, :func:`dm_lattice_numba`, or
by scattering the stencils, :func:`dm_surface_numba`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numba import njit, uint64

from caosweep.optics.pupil import Pupil, pixel_coordinates

#: The stencil form of the surface (:class:`SurfaceStencils`) is used when the actuators
#: fall on at most this many distinct sub-pixel positions (1 for the default geometries,
#: whose pitch is a whole number of pixels); beyond it the stencils would outweigh the
#: sparse matrix and the CSR mat-vec is used.
MAX_STENCILS = 128


@dataclass(frozen=True)
class SurfaceStencils:
    """The influence matrix as shared dense stencils (see :func:`surface_stencils`).

    Actuator ``j`` adds ``commands[j] * stencils[group[j]]`` to the ``h x h`` box of a
    padded map starting at ``(origin_y[j], origin_x[j])``; the surface over the pupil
    pixels is then ``map.flat[pupil_index]``.  ``col_lo, col_hi`` bound the non-zero
    columns of each stencil row (the truncation disc)."""

    stencils: np.ndarray       # (n_groups, h, h) float64
    col_lo: np.ndarray         # (n_groups, h) int64
    col_hi: np.ndarray         # (n_groups, h) int64
    group: np.ndarray          # (n_act_valid,) int64
    origin_y: np.ndarray       # (n_act_valid,) int64, padded-map rows
    origin_x: np.ndarray       # (n_act_valid,) int64, padded-map columns
    map_px: int                # side of the padded map
    pupil_index: np.ndarray    # (n_pupil_px,) int64 flat padded-map index of each pixel


@njit(cache=True, fastmath={"contract"})
def dm_surface_numba(commands, stencils, col_lo, col_hi, group, origin_y, origin_x,
                     pupil_index, map_px, work, out):
    """``out = influence @ commands`` from the stencil form (:class:`SurfaceStencils`):
    every actuator adds its scaled stencil into the ``(map_px, map_px)`` padded map
    ``work`` (a 1-D float64 scratch array of ``map_px**2`` elements, zeroed here), which
    is then read at the pupil pixels.  Equal to the CSR product up to rounding
    (the numpy reference is ``DeformableMirror.influence @ commands``).  Flat unsigned
    indices: numba's wrap-around of negative indices would keep LLVM from vectorising
    the row updates (measured 3x slower)."""
    h = stencils.shape[1]
    for i in range(map_px * map_px):
        work[i] = 0.0
    flat = stencils.ravel()
    for j in range(commands.size):
        c = commands[j]
        if c == 0.0:
            continue
        g = group[j]
        base = uint64(origin_y[j] * map_px + origin_x[j])
        for a in range(h):
            o = base + uint64(a * map_px)
            s0 = uint64((g * h + a) * h)
            for b in range(uint64(col_lo[g, a]), uint64(col_hi[g, a])):
                work[o + b] += c * flat[s0 + b]
    for i in range(out.size):
        out[i] = work[pupil_index[i]]


@dataclass(frozen=True)
class LatticeSurface:
    """The stencil form of a DM whose actuators sit on a lattice of a whole number ``pitch``
    of pixels (all default geometries), as a polyphase convolution (see
    :func:`lattice_surface`).

    The padded map pixel ``(Y, X)`` is written ``Y = base + pitch k + p``, ``X = base +
    pitch m + q`` (``0 <= p, q < pitch``); for each phase ``(p, q)`` the map at the
    lattice points ``(k, m)`` is a 2-D convolution of the command lattice with the
    stencil taps ``stencil[pitch di + p, pitch dj + q]`` (``di, dj < T``).  The
    commands are placed in the zero-padded lattice ``cpad`` (rows of ``nm``, plus
    ``T - 1`` zeros and one slot at the end for actuators that reach no pupil pixel) at
    ``cpad_index``; phase
    ``(p, q)`` uses the taps ``tap_start[p pitch + q] : tap_start[p pitch + q + 1]``
    (value ``tap_w``, flat offset ``tap_off`` into ``cpad``), in the order of the
    actuators they bring (ascending actuator index, as :func:`dm_surface_numba` adds
    them, so the surfaces are equal to the bit).  The result lattice ``acc`` is laid out
    ``[p][q][k][m]`` (``nk x nm`` points per phase, ``nm`` with ``T - 1`` columns beyond
    the pupil's); the pupil pixel ``i`` is ``acc[pupil_index[i]]``."""

    pitch: int
    nk: int
    nm: int
    cpad_size: int
    cpad_index: np.ndarray     # (n_act_valid,) int64
    tap_start: np.ndarray      # (pitch**2 + 1,) int64
    tap_off: np.ndarray        # (n_taps_total,) int64
    tap_w: np.ndarray          # (n_taps_total,) float64
    span_lo: np.ndarray        # (pitch**2,) int64
    span_hi: np.ndarray        # (pitch**2,) int64
    pupil_index: np.ndarray    # (n_pupil_px,) int64


@njit(cache=True, fastmath={"contract"})
def dm_lattice_numba(commands, cpad_index, tap_start, tap_off, tap_w, span_lo, span_hi,
                     pitch, nk, nm, pupil_index, cpad, acc, out):
    """``out = influence @ commands`` from the polyphase form (:class:`LatticeSurface`).
    ``cpad`` (``cpad_size``, zero except at ``cpad_index``: zeroed by the caller once)
    and ``acc`` (``pitch**2 nk nm``) are float64 scratch.  For each phase, the lattice
    points from the first to the last some pupil pixel reads (``span_lo:span_hi``, flat
    over its rows of ``nm``: a row's last ``T - 1`` points read the next row, points no
    pupil pixel reads) get its taps four or eight at a time, ``a += w * cpad[offset +
    point]`` in tap order (the first pass starting from 0.0), one contiguous loop over
    the points that vectorises; the pupil pixels are then read.  The products and sums
    per pixel are those of :func:`dm_surface_numba` (which starts from a zeroed
    map), in the same order and with the same fused multiply-adds, so the two give the
    same bits (tested; the zero taps that fill a phase up to a multiple of four read
    zeros and add +0.0); the numpy reference is the CSR product.  Flat unsigned
    indices, as there."""
    for j in range(commands.size):
        cpad[cpad_index[j]] = commands[j]
    for ph in range(pitch * pitch):
        b = uint64(ph * nk * nm)
        lo, hi = uint64(span_lo[ph]), uint64(span_hi[ph])
        t = tap_start[ph]
        end = tap_start[ph + 1]
        if t == end:                          # no taps: zeros
            for i in range(lo, hi):
                acc[b + i] = 0.0
            continue
        w0, w1, w2, w3 = tap_w[t], tap_w[t + 1], tap_w[t + 2], tap_w[t + 3]
        s0, s1 = uint64(tap_off[t]), uint64(tap_off[t + 1])
        s2, s3 = uint64(tap_off[t + 2]), uint64(tap_off[t + 3])
        for i in range(lo, hi):               # the first four taps, from 0.0
            a = 0.0
            a += w0 * cpad[s0 + i]
            a += w1 * cpad[s1 + i]
            a += w2 * cpad[s2 + i]
            a += w3 * cpad[s3 + i]
            acc[b + i] = a
        t += 4
        while t + 8 <= end:                   # eight taps per pass
            w0, w1, w2, w3 = tap_w[t], tap_w[t + 1], tap_w[t + 2], tap_w[t + 3]
            w4, w5, w6, w7 = tap_w[t + 4], tap_w[t + 5], tap_w[t + 6], tap_w[t + 7]
            s0, s1 = uint64(tap_off[t]), uint64(tap_off[t + 1])
            s2, s3 = uint64(tap_off[t + 2]), uint64(tap_off[t + 3])
            s4, s5 = uint64(tap_off[t + 4]), uint64(tap_off[t + 5])
            s6, s7 = uint64(tap_off[t + 6]), uint64(tap_off[t + 7])
            for i in range(lo, hi):
                a = acc[b + i]
                a += w0 * cpad[s0 + i]
                a += w1 * cpad[s1 + i]
                a += w2 * cpad[s2 + i]
                a += w3 * cpad[s3 + i]
                a += w4 * cpad[s4 + i]
                a += w5 * cpad[s5 + i]
                a += w6 * cpad[s6 + i]
                a += w7 * cpad[s7 + i]
                acc[b + i] = a
            t += 8
        if t < end:                           # four taps left
            w0, w1, w2, w3 = tap_w[t], tap_w[t + 1], tap_w[t + 2], tap_w[t + 3]
            s0, s1 = uint64(tap_off[t]), uint64(tap_off[t + 1])
            s2, s3 = uint64(tap_off[t + 2]), uint64(tap_off[t + 3])
            for i in range(lo, hi):
                a = acc[b + i]
                a += w0 * cpad[s0 + i]
                a += w1 * cpad[s1 + i]
                a += w2 * cpad[s2 + i]
                a += w3 * cpad[s3 + i]
                acc[b + i] = a
    for i in range(out.size):
        out[i] = acc[pupil_index[i]]


@dataclass(frozen=True)
class DeformableMirror:
    """A DM sampled on the pupil.

    Attributes
    ----------
    influence : scipy.sparse.csr_matrix, shape (n_pupil_px, n_valid_act)
        Influence functions on the pupil pixels (``pupil.mask`` order, row-major).
    actuator_xy_m : (n_valid_act, 2) positions [m].
    pitch_m : actuator pitch [m].
    n_act : actuators across the grid.
    coupling : influence-function value at the neighbouring actuator.
    pupil_mask : (n, n) bool pupil of the influence rows.
    pixel_m : pupil pixel size [m].
    truncate_pitch : influence radius [pitches] (zero beyond).
    """

    influence: sp.csr_matrix
    actuator_xy_m: np.ndarray
    pitch_m: float
    n_act: int
    coupling: float
    pupil_mask: np.ndarray
    pixel_m: float = float("nan")
    truncate_pitch: float = 2.5

    @property
    def n_valid(self) -> int:
        return self.influence.shape[1]

    @cached_property
    def _stencils(self) -> SurfaceStencils | None:
        """The stencil form of the influence matrix, or None (built on first use)."""
        return surface_stencils(self)

    @cached_property
    def _lattice(self) -> LatticeSurface | None:
        """The polyphase form of the stencil (whole-pixel lattice pitch), or None."""
        st = self._stencils
        return lattice_surface(st) if st is not None else None

    @cached_property
    def _lattice_work(self) -> tuple[np.ndarray, np.ndarray]:
        """Scratch (``cpad``, zero but at the actuators; ``acc``) of
        :func:`dm_lattice_numba`, kept between calls (same threading rule as
        :attr:`_work`)."""
        la = self._lattice
        return (np.zeros(la.cpad_size), np.empty(la.pitch ** 2 * la.nk * la.nm))

    @cached_property
    def _work(self) -> np.ndarray:
        """Scratch padded map of :func:`dm_surface_numba`, kept between calls (a fresh
        0.5 MB map per call cost ~10 % of the surface in the loop).  One per mirror, so two
        threads must not call :meth:`surface_m` on one mirror at once; the package never
        does (a calibration and its mirrors are loaded per batch, whose jobs run one after
        the other)."""
        st = self._stencils
        return np.empty(st.map_px * st.map_px if st is not None else 0)

    def surface_m(self, commands_m: np.ndarray, out: np.ndarray | None = None
                  ) -> np.ndarray:
        """OPD [m] over the pupil pixels (1-D, ``pupil.mask`` order) for ``commands_m``:
        ``influence @ commands_m`` (by :func:`dm_surface_numba` for a 1-D float64 command
        vector when the geometry allows: ~2x faster than the CSR product).  ``out``
        (optional, that path only): a C-contiguous float64 vector of the pupil pixels,
        filled and returned."""
        c = np.asarray(commands_m)
        st = self._stencils if (c.ndim == 1 and c.dtype == np.float64) else None
        if st is None:
            return self.influence @ commands_m
        if c.shape != (self.n_valid,):
            raise ValueError(f"commands_m must have shape ({self.n_valid},), got {c.shape}")
        n_px = self.influence.shape[0]
        if out is None:
            out = np.empty(n_px)
        elif out.shape != (n_px,) or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise ValueError(f"out: must be a C-contiguous ({n_px},) float64 array")
        la = self._lattice
        if la is not None:
            cpad, acc = self._lattice_work
            dm_lattice_numba(np.ascontiguousarray(c), la.cpad_index, la.tap_start,
                             la.tap_off, la.tap_w, la.span_lo, la.span_hi, la.pitch, la.nk,
                             la.nm, la.pupil_index, cpad, acc, out)
            return out
        dm_surface_numba(np.ascontiguousarray(c), st.stencils, st.col_lo, st.col_hi,
                         st.group, st.origin_y, st.origin_x, st.pupil_index, st.map_px,
                         self._work, out)
        return out


def gaussian_influence(r_m: np.ndarray, pitch_m: float, coupling: float) -> np.ndarray:
    """Gaussian influence function ``coupling ** ((r / pitch)**2)`` (1 at the actuator)."""
    return np.exp(np.log(coupling) * (np.asarray(r_m) / pitch_m) ** 2)


def make_dm(pupil: Pupil, n_act: int, coupling: float = 0.2, margin: float = 0.75,
            truncate_pitch: float = 2.5) -> DeformableMirror:
    """Build a ``n_act x n_act`` Fried-geometry DM on ``pupil``.

    Parameters
    ----------
    pupil : the telescope pupil.
    n_act : actuators across the pupil diameter (37 for stage 1, 19 for stage 2).
    coupling : influence at the neighbouring actuator (0 < coupling < 1).
    margin : an actuator is valid if its centre is within ``margin * pitch`` of a pupil pixel.
    truncate_pitch : influence set to 0 beyond this radius [pitches].
    """
    pitch = pupil.diameter_m / (n_act - 1)
    c = (np.arange(n_act) - (n_act - 1) / 2) * pitch
    ax, ay = np.meshgrid(c, c)
    ax, ay = ax.ravel(), ay.ravel()
    x, y = pixel_coordinates(pupil.n, pupil.pixel_m)
    # distance from each actuator to the nearest illuminated pixel, via the annulus geometry
    r_act = np.hypot(ax, ay)
    r_out, r_in = pupil.diameter_m / 2, pupil.obstruction_m / 2
    dist = np.where(r_act > r_out, r_act - r_out, np.where(r_act < r_in, r_in - r_act, 0.0))
    valid = dist <= margin * pitch
    ax, ay = ax[valid], ay[valid]

    rows, cols, vals = [], [], []
    # pixel index on the pupil-pixel list, via a lookup map
    index_map = -np.ones(pupil.mask.shape, dtype=np.int64)
    index_map[pupil.mask] = np.arange(pupil.n_valid)
    half = int(np.ceil(truncate_pitch * pitch / pupil.pixel_m)) + 1
    c0 = (pupil.n - 1) / 2
    for j, (xa, ya) in enumerate(zip(ax, ay)):
        ic = int(round(xa / pupil.pixel_m + c0))
        jc = int(round(ya / pupil.pixel_m + c0))
        i0, i1 = max(ic - half, 0), min(ic + half + 1, pupil.n)
        j0, j1 = max(jc - half, 0), min(jc + half + 1, pupil.n)
        sub = index_map[j0:j1, i0:i1]
        r = np.hypot(x[j0:j1, i0:i1] - xa, y[j0:j1, i0:i1] - ya)
        keep = (sub >= 0) & (r <= truncate_pitch * pitch)
        rows.append(sub[keep])
        cols.append(np.full(int(keep.sum()), j))
        vals.append(gaussian_influence(r[keep], pitch, coupling))
    influence = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                      np.concatenate(cols))),
                              shape=(pupil.n_valid, len(ax)))
    return DeformableMirror(influence=influence, actuator_xy_m=np.column_stack([ax, ay]),
                            pitch_m=pitch, n_act=n_act, coupling=coupling,
                            pupil_mask=pupil.mask, pixel_m=pupil.pixel_m,
                            truncate_pitch=truncate_pitch)


def surface_stencils(dm: DeformableMirror,
                     max_groups: int = MAX_STENCILS) -> SurfaceStencils | None:
    """The stencil form of ``dm.influence`` (:class:`SurfaceStencils`), or None.

    All influence functions are the same Gaussian, truncated at the same radius; they
    differ only by where the actuator falls relative to the pixel grid and by the pupil
    mask (applied when reading the map).  Actuators with the same sub-pixel position
    (to 1e-9 px) share a stencil.  None if there are more than ``max_groups`` such
    positions, or if the stencils do not reproduce the CSR matrix (checked on random
    command vectors to 1e-12 of the surface; e.g. a pixel exactly on the truncation
    radius).
    """
    mask = dm.pupil_mask
    n = mask.shape[0]
    yy, xx = np.nonzero(mask)
    pixel = dm.pixel_m
    if not (pixel > 0 and np.isfinite(pixel) and np.all(np.isfinite(dm.actuator_xy_m))):
        return None
    c0 = (n - 1) / 2
    u = dm.actuator_xy_m[:, 0] / pixel + c0          # actuator column, pixel-index units
    v = dm.actuator_xy_m[:, 1] / pixel + c0          # actuator row
    iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - iu, v - iv
    key = np.round(fu * 1e9).astype(np.int64) * 2_000_000_000 + np.round(fv * 1e9).astype(
        np.int64)
    keys, group = np.unique(key, return_inverse=True)
    if len(keys) > max_groups:
        return None
    r_max = dm.truncate_pitch * dm.pitch_m
    half = int(np.ceil(r_max / pixel)) + 1
    h = 2 * half + 1
    off = np.arange(h) - half
    stencils = np.zeros((len(keys), h, h))
    for g in range(len(keys)):
        sel = group == g
        gx, gy = fu[sel].mean(), fv[sel].mean()
        r = np.hypot((off - gx)[None, :], (off - gy)[:, None]) * pixel
        stencils[g] = np.where(r <= r_max, gaussian_influence(r, dm.pitch_m, dm.coupling), 0.0)
    nz = stencils != 0
    col_lo = np.where(nz.any(axis=2), nz.argmax(axis=2), 0).astype(np.int64)
    col_hi = np.where(nz.any(axis=2), h - nz[:, :, ::-1].argmax(axis=2), 0).astype(np.int64)
    sy, sx = iv - half, iu - half                   # box start, pupil-grid coordinates
    pad = int(max(0, -sy.min(), -sx.min()))
    map_px = int(max(n + pad, sy.max() + pad + h, sx.max() + pad + h))
    arrays = [stencils, col_lo, col_hi, group.astype(np.int64), sy + pad, sx + pad,
              ((yy + pad) * map_px + xx + pad).astype(np.int64)]
    for a in arrays:
        a.setflags(write=False)
    st = SurfaceStencils(stencils=arrays[0], col_lo=arrays[1], col_hi=arrays[2],
                         group=arrays[3], origin_y=arrays[4], origin_x=arrays[5],
                         map_px=map_px, pupil_index=arrays[6])
    # the stencils must reproduce the CSR matrix: compared on random commands, a missing or
    # extra entry (at least the truncation-radius value, 4e-5 of the peak for c = 0.2)
    # or a wrong value shows far above the rounding level
    check = np.random.default_rng(0)
    for _ in range(2):
        c = check.standard_normal(len(u))
        ref = dm.influence @ c
        out = np.empty(len(yy))
        dm_surface_numba(c, st.stencils, st.col_lo, st.col_hi, st.group, st.origin_y,
                         st.origin_x, st.pupil_index, st.map_px, np.empty(map_px * map_px),
                         out)
        if not np.all(np.abs(out - ref) <= 1e-12 * np.abs(ref).max()):
            return None
    return st


def lattice_surface(st: SurfaceStencils) -> LatticeSurface | None:
    """The polyphase form (:class:`LatticeSurface`) of a one-stencil DM whose actuator
    boxes start on a lattice of a whole number of pixels, or None (several stencils, or
    origins not on one lattice).

    Pixel ``(Y, X)`` of the padded map gets, from the actuator at lattice ``(i, j)``
    (box origin ``(base_y + P i, base_x + P j)``), the stencil entry ``(Y - base_y - P i,
    X - base_x - P j)``; with ``Y - base_y = P k + p`` that is row ``P (k - i) + p``, so
    the actuators of one pixel are ``i = k - di``, ``di < ceil(h / P)``, and likewise in
    ``X``.  The taps of a phase run over ``di`` and then ``dj`` downwards (the actuators
    in ascending index: rows of the lattice, then columns, as :func:`make_dm` lists
    them) and keep the non-zero stencil entries (those :func:`dm_surface_numba` adds)."""
    if st.stencils.shape[0] != 1 or st.pupil_index.size == 0:
        return None
    h = st.stencils.shape[1]
    oy, ox = st.origin_y, st.origin_x
    by, bx = int(oy.min()), int(ox.min())
    P = int(np.gcd.reduce(np.concatenate([oy - by, ox - bx])))
    if P < 1:
        return None
    li, lj = (oy - by) // P, (ox - bx) // P
    order = li * (int(lj.max()) + 1) + lj
    if np.any(np.diff(order) <= 0):          # the actuators must come in lattice order
        return None
    T = -(-h // P)                           # taps per axis
    Y, X = np.divmod(st.pupil_index, st.map_px)
    ky, py = np.divmod(Y - by, P)
    kx, px = np.divmod(X - bx, P)
    k_lo, m_lo = int(ky.min()), int(kx.min())
    nk = int(ky.max()) - k_lo + 1
    m_real = int(kx.max()) - m_lo + 1
    nm = m_real + T - 1
    rows = nk + T - 1
    r, c = li - k_lo + T - 1, lj - m_lo + T - 1
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < m_real + T - 1)
    dump = rows * nm + T - 1                  # slot of actuators reaching no pupil pixel
    zeros = dump + 1                          # start of the zeros the padding taps read
    cpad_index = np.where(inside, r * nm + c, dump).astype(np.int64)
    stencil = st.stencils[0]
    tap_start, tap_off, tap_w = [0], [], []
    for p in range(P):
        for q in range(P):
            for di in range(T - 1, -1, -1):
                a = P * di + p
                if a >= h:
                    continue
                for dj in range(T - 1, -1, -1):
                    b = P * dj + q
                    if b < h and st.col_lo[0, a] <= b < st.col_hi[0, a]:
                        tap_off.append((T - 1 - di) * nm + (T - 1 - dj))
                        tap_w.append(stencil[a, b])
            while (len(tap_w) - tap_start[-1]) % 4:      # zero taps up to a multiple of 4
                tap_off.append(zeros)
                tap_w.append(0.0)
            tap_start.append(len(tap_w))
    phase = py * P + px
    point = (ky - k_lo) * nm + kx - m_lo                # flat lattice point of each pixel
    span_lo = np.zeros(P * P, np.int64)
    span_hi = np.zeros(P * P, np.int64)
    np.maximum.at(span_hi, phase, point + 1)
    span_lo[:] = span_hi
    np.minimum.at(span_lo, phase, point)
    pupil_index = (phase * nk * nm + point).astype(np.int64)
    arrays = [cpad_index, np.asarray(tap_start, np.int64), np.asarray(tap_off, np.int64),
              np.asarray(tap_w, np.float64), span_lo, span_hi, pupil_index]
    for a in arrays:
        a.setflags(write=False)
    return LatticeSurface(pitch=P, nk=nk, nm=nm, cpad_size=zeros + nk * nm,
                          cpad_index=arrays[0], tap_start=arrays[1], tap_off=arrays[2],
                          tap_w=arrays[3], span_lo=arrays[4], span_hi=arrays[5],
                          pupil_index=arrays[6])


def fit_commands(dm: DeformableMirror, opd_m: np.ndarray, rcond: float = 1e-6) -> np.ndarray:
    """Least-squares DM commands best fitting ``opd_m`` (1-D over pupil pixels) in the
    pupil-RMS sense: ``argmin ||IF a - opd||^2`` (the DM fitting-error projector)."""
    G = (dm.influence.T @ dm.influence).toarray()
    rhs = dm.influence.T @ opd_m
    return np.linalg.lstsq(G, rhs, rcond=rcond)[0]
