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
when the pitch is a whole number of pixels: :func:`surface_stencils`, :func:`dm_surface_numba`).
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


def fit_commands(dm: DeformableMirror, opd_m: np.ndarray, rcond: float = 1e-6) -> np.ndarray:
    """Least-squares DM commands best fitting ``opd_m`` (1-D over pupil pixels) in the
    pupil-RMS sense: ``argmin ||IF a - opd||^2`` (the DM fitting-error projector)."""
    G = (dm.influence.T @ dm.influence).toarray()
    rhs = dm.influence.T @ opd_m
    return np.linalg.lstsq(G, rhs, rcond=rcond)[0]
