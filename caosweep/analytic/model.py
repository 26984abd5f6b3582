"""The analytic tier's job: a configuration to a :class:`caosweep.engine.result.JobResult`
(docs/ANALYTIC.md).

Per spatial frequency f of the science image's grid (cell averages over 4 x 4 sub-points
inside the corrected field, cell centres elsewhere) the residual OPD PSD is

* outside the stage-1 control region: the turbulence (fitting);
* inside: ``sum_l w_l W(f) H(f . v_l)`` with H the cascade's line power
  (:mod:`.temporal`: ``H_cao`` inside the stage-2 region, stage 1 alone between the two
  radii), plus the SH aliasing ``sum_mn a_mn(f) sum_l w_l W(g_mn) |D|^2 Q1(g_mn . v_l)``,
  plus the SH noise ``W_n1(f)`` times stage 1's noise gain (through stage 2 inside its
  region);
* inside the stage-2 region also the pyramid aliasing of the stage-1 residual (or of the
  turbulence beyond stage 1's region) through ``|N2(g . v_l)|^2``, the pyramid noise
  ``W_n2(f) / OG^2`` times stage 2's noise gain, and the pyramid's non-linear (even)
  measurement error of the residual stage 2 does not correct, ``E(f) / OG^2`` through
  ``|N2(f . v_l)|^2`` (:func:`_pyramid_nonlinear`, measured on the physical stage 2:
  :func:`setup.pyramid_nonlinear_table`); with a pyramid, OG and the stage-2 loop per
  equal-area band of stage 2's region (:func:`_cao_banded`, the OG table per probe
  frequency).

The SH centroid gain falls when the residual broadens the spots: its ratio to the flat
spot's, ``og1`` (measured once per geometry on the physical SH, :func:`setup.sh_gain_table`,
against the residual's within-lenslet variance), multiplies the stage-1 loop gain and
divides the SH noise (the reconstructor is calibrated on the flat spot); the broadened and
displaced spots also raise the centroid noise variance (photons farther from the window
centre: :func:`sh_noise_factor`, measured with the same screens); fixed point on the
stage-1 residual.  The pyramid's optical gain OG multiplies the stage-2 loop gain (unless
``stage2.optical_gain_compensation``) and divides the pyramid noise: measured once per
geometry on the physical pyramid against the residual phase variances at its wavelength
inside and outside stage 1's band (:func:`setup.pyramid_gain_table`; ``exp(-sigma^2)`` for
small residuals, falling only as about ``sigma^-1.2`` for large low-order ones, where the
residual PSF modulates the pyramid), at the damped fixed point of the final residual.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from caosweep.analytic import atmosphere as atm
from caosweep.analytic import noise as nz
from caosweep.analytic import psf as psfm
from caosweep.analytic.aliasing import alias_weights, alias_weights_measured
from caosweep.analytic.kernels import (
    alias_sum,
    interp_lines,
    mean_last,
    pyramid_layers,
    scatter_lines,
)
from caosweep.analytic.setup import Geometry, geometry, lenslet_variance_m2, stage1_band
from caosweep.analytic.temporal import Loops, Tables, make_tables, noise_gains
from caosweep.config import BANDS_M, SystemConfig
from caosweep.engine.result import JobResult
from caosweep.optics.photometry import photons_per_subap_frame
from caosweep.optics.science import contrast_curve

#: Sub-points per cell side inside the corrected field (cell averages of the PSD).
SUBSAMPLE = 4
#: Alias orders |m|, |n| <= this: the SH (its measured response vanishes beyond the
#: pupil's Nyquist frequency, 3 / d at 6 px per lenslet) and the pyramid.
SH_ALIAS_ORDER = 2
ALIAS_ORDER = 3
#: Fixed-point iterations of the SH centroid gain around the stage-1 residual.
SH_OG_ITERATIONS = 4
#: Fixed-point iterations of the pyramid optical gain (damped: geometric mean of the old
#: and the new value).
OG_ITERATIONS = 12
#: Convergence of the optical gain's fixed point.
OG_TOL = 2e-3
#: The pyramid's non-linear measurement error of the residual stage 2 does not correct
#: (:func:`_pyramid_nonlinear`); False: left out (the model before it, for comparisons).
PYRAMID_NONLINEAR = True
#: The stage-2 loop per band of spatial frequency with the pyramid's optical gain per band
#: (:func:`_cao_banded`); False: one OG for all (the model before it, for comparisons).
PER_FREQUENCY_OG = True


@dataclass
class _Grid:
    """The crop of the frequency grid where the loops act (cells k = -h..h)."""

    df: float
    k: np.ndarray          # (m,) cell indices
    fx: np.ndarray         # (m, m) cell centres [cycles/m]
    fy: np.ndarray
    sx: np.ndarray         # (m, m, s^2) sub-points
    sy: np.ndarray


#: Arrays that depend only on the geometry and the control regions (or also on r0, L0),
#: kept between the configurations of a sweep (:func:`_memo`); cleared beyond this size.
MEMO_SIZE = 128
_MEMO: dict = {}
#: Lines of a table kept with the table values they interpolate (:func:`_kept_lines`:
#: ``m1``, which does not change with the gains, at the SH aliases; about 7 MB each).
LINES_SIZE = 8
_LINES: dict = {}
#: Stage-1 parts kept (:func:`_stage1_key`; the most recently used, about 13 MB each at
#: full size: a gain search runs the jobs of one flux point one after the other).
STAGE1_MEMO_SIZE = 4
_STAGE1_MEMO: OrderedDict = OrderedDict()


def _memo(key: tuple, build):
    """``build()`` once per ``key`` (a pure function of what the key names)."""
    if key not in _MEMO:
        if len(_MEMO) >= MEMO_SIZE:
            _MEMO.clear()
        _MEMO[key] = build()
    return _MEMO[key]


def _memo_stage1(key: tuple, build):
    """:func:`_memo` for the stage-1 parts: least recently used out first."""
    if key in _STAGE1_MEMO:
        _STAGE1_MEMO.move_to_end(key)
        return _STAGE1_MEMO[key]
    val = build()
    _STAGE1_MEMO[key] = val
    while len(_STAGE1_MEMO) > STAGE1_MEMO_SIZE:
        _STAGE1_MEMO.popitem(last=False)
    return val


def _spatial_key(cfg: SystemConfig, geo: Geometry) -> tuple:
    """What the control regions and alias geometry depend on beyond the geometry."""
    def st(i):
        x = cfg.stage(i)
        return (x.wfs, x.n_act, x.n_modes, x.n_subap,
                x.sh.spatial_filter_lambda_d if x.sh is not None else 0.0)
    return (geo.key, cfg.run.stages, cfg.run.anti_aliasing, st(1), st(2))


def _grid(geo: Geometry) -> _Grid:
    return _memo((geo.key, "grid"), lambda: _build_grid(geo))


def _build_grid(geo: Geometry) -> _Grid:
    df = float(geo.freq_cpm[1])
    h = geo.half_width_px
    k = np.arange(-h, h + 1)
    fy, fx = np.meshgrid(k * df, k * df, indexing="ij")
    o = ((np.arange(SUBSAMPLE) + 0.5) / SUBSAMPLE - 0.5) * df
    oy, ox = np.meshgrid(o, o, indexing="ij")
    return _Grid(df=df, k=k, fx=fx, fy=fy, sx=fx[..., None] + ox.ravel(),
                 sy=fy[..., None] + oy.ravel())


def _loops(cfg: SystemConfig, og: float, og1: float = 1.0) -> Loops:
    """The loops with the effective gains: stage 1 times the SH centroid gain ``og1``,
    stage 2 times the pyramid optical gain ``og`` (unless compensated)."""
    s1, s2 = cfg.stage1, cfg.stage2
    g2 = s2.gain if s2.optical_gain_compensation else s2.gain * og
    return Loops(f1_hz=s1.rate_hz, f2_hz=s2.rate_hz, gain1=s1.gain * og1, gain2=g2,
                 delay1=s1.delay_frames, delay2=s2.delay_frames, stages=cfg.run.stages)


def _kept_lines(key: tuple, tab: Tables, name: str, fx, fy, vel, weights) -> np.ndarray:
    """:func:`kernels.interp_lines` of the table ``name`` at ``fx, fy`` (named by ``key``,
    a :func:`_memo` key), kept with the table values it interpolated: the same numbers
    while the table does not change (``m1`` between gains and passes)."""
    y = getattr(tab, name)
    grid = (float(tab.f_hz[0]), float(tab.f_hz[-1]), tab.f_hz.size)
    rkey = key + ("lines", grid, np.asarray(vel, float).tobytes(), name,
                  np.asarray(weights, float).tobytes())
    hit = _LINES.get(rkey)
    if hit is not None and (hit[0] is y or np.array_equal(hit[0], y)):
        return hit[1]
    out = interp_lines(tab.f_hz, y, fx, fy, vel, weights)
    if len(_LINES) >= LINES_SIZE:
        _LINES.clear()
    _LINES[rkey] = (y, out)
    return out


@dataclass
class _Stage1:
    """Stage-1 quantities on the crop (cell averages), independent of stage 2."""

    c1: np.ndarray           # (m, m) bool, cell centre in stage 1's region
    c2: np.ndarray           # (m, m) bool, in stage 2's region (and stage 1's)
    w_turb: np.ndarray       # (m, m) turbulence PSD cell averages
    res1_layers: np.ndarray  # (L, m, m) stage-1 residual per layer (turbulence)
    alias1: np.ndarray       # (m, m) SH aliasing in the stage-1 residual
    noise1: np.ndarray       # (m, m) SH noise PSD per frame (before the loop)
    sub_c2: np.ndarray       # (m, m, s^2) bool, sub-point in stage 2's region
    res1_sub: np.ndarray     # (L, m, m, s^2) stage-1 residual per layer at the sub-points
    sh_alias: tuple | None   # (cells, gx, gy, weight x W(g)) of the SH aliases
    fitting: np.ndarray      # (m, m) turbulence PSD outside stage 1's region


def _regions(cfg, geo, g: _Grid) -> tuple[np.ndarray, ...]:
    """(c1s, c2s, c1, c2): the control regions at the sub-points and the cell centres."""
    def build():
        c1s = atm.control_region(g.sx, g.sy, cfg, 1)
        c2s = atm.control_region(g.sx, g.sy, cfg, 2) & c1s if cfg.run.stages == 2 \
            else np.zeros_like(c1s)
        c1 = atm.control_region(g.fx, g.fy, cfg, 1)
        c2 = atm.control_region(g.fx, g.fy, cfg, 2) & c1 if cfg.run.stages == 2 \
            else np.zeros_like(c1)
        return c1s, c2s, c1, c2
    return _memo(_spatial_key(cfg, geo) + ("regions",), build)


def _sh_alias_geometry(cfg, geo, g: _Grid, c1) -> tuple[np.ndarray, ...]:
    """(idx, gx, gy, weight) of the SH aliases of the cells ``idx`` of stage 1's region."""
    def build():
        d1 = cfg.telescope.diameter_m / cfg.stage1.n_subap
        idx = np.flatnonzero(c1)
        return (idx, *alias_weights_measured(geo.sh_response, g.fx.ravel()[idx],
                                             g.fy.ravel()[idx], d1, SH_ALIAS_ORDER))
    return _memo(_spatial_key(cfg, geo) + ("sh_alias",), build)


def _von_karman(cfg, geo, name: str, f_build) -> np.ndarray:
    """The von Karman PSD at the frequencies ``f_build()`` returns (|f| [cycles/m]),
    kept per (geometry, regions, r0, L0, ``name``)."""
    a = cfg.atmosphere
    return _memo(_spatial_key(cfg, geo) + ("vk", name, a.r0_m, a.L0_m),
                 lambda: atm.von_karman_psd(f_build(), a.r0_m, a.L0_m))


def _stage1(cfg, geo, g: _Grid, tab: Tables, vel, wl, noise_psd1) -> _Stage1:
    w_sub = _von_karman(cfg, geo, "sub", lambda: np.hypot(g.sx, g.sy))
    c1s, c2s, c1, c2 = _regions(cfg, geo, g)
    res1 = wl[:, None, None, None] * w_sub[None]
    pos, sx, sy, w_c1s = _points(_spatial_key(cfg, geo) + ("c1s",), c1s, g, w_sub,
                                 cfg.atmosphere.r0_m, cfg.atmosphere.L0_m)
    # res1[:, c1s] = _lines(h_stage1 at the sub-points of c1s) * w_sub[c1s], fused
    scatter_lines(tab.f_hz, tab.h_stage1, sx, sy, vel, wl, w_c1s, pos, res1)
    alias1 = np.zeros(g.fx.shape)
    sh_alias = None
    if not cfg.run.anti_aliasing and cfg.stage1.wfs == "shack-hartmann":
        idx, gx, gy, wgt = _sh_alias_geometry(cfg, geo, g, c1)
        src = wgt * _von_karman(cfg, geo, "sh_alias", lambda: np.hypot(gx, gy))
        # np.sum(src * _lines(m1) * _lines(q1_alone), axis=(0, 1)), fused
        m1 = _kept_lines(_spatial_key(cfg, geo) + ("sh_alias",), tab, "m1", gx, gy, vel, wl)
        alias1.ravel()[idx] = alias_sum(tab.f_hz, m1, tab.q1_alone, np.ones_like(wl), gx, gy,
                                        vel, src)
        sh_alias = (idx, gx, gy, src)
    w_turb, fitting = _memo(_spatial_key(cfg, geo) + ("vk_means", cfg.atmosphere.r0_m,
                                                     cfg.atmosphere.L0_m),
                            lambda: (w_sub.mean(-1), np.where(c1s, 0.0, w_sub).mean(-1)))
    return _Stage1(c1=c1, c2=c2, w_turb=w_turb, res1_layers=mean_last(res1),
                   alias1=alias1, noise1=np.where(c1s, noise_psd1, 0.0).mean(-1), sub_c2=c2s,
                   res1_sub=res1, sh_alias=sh_alias, fitting=fitting)


def _points(key: tuple, mask: np.ndarray, g: _Grid, w_sub: np.ndarray, r0_m: float,
            L0_m: float) -> tuple:
    """(flat positions, sx, sy, w_sub there) of the sub-points of ``mask`` in C order
    (those of ``arr[mask]``), kept under ``key`` (naming the mask; the PSD ``w_sub`` also
    by its ``r0_m``, ``L0_m``)."""
    pos, sx, sy = _memo(key + ("points",), lambda: (
        np.flatnonzero(mask), np.ascontiguousarray(g.sx[mask]),
        np.ascontiguousarray(g.sy[mask])))
    return pos, sx, sy, _memo(key + ("points_psd", r0_m, L0_m),
                              lambda: np.ascontiguousarray(w_sub[mask]))


def _sh_sigma_px(cfg, geo) -> float:
    """Centroid noise of one full lenslet [px RMS per frame and axis] (flat spot)."""
    st = cfg.stage1
    n1 = photons_per_subap_frame(cfg, 1)
    return math.sqrt(nz.sh_centroid_variance_px2(geo.sh_spot, n1, st.ron_e,
                                                 st.sh.centroid, geo.sh_energy))


def sh_noise_factor(cfg, geo, lenslet_var_m2: float) -> float:
    """The SH centroid noise variance around a residual of within-lenslet OPD variance
    ``lenslet_var_m2`` [m^2] relative to the flat spot's: ``(v_ph r_ph + v_ron r_ron) /
    (v_ph + v_ron)`` with ``v_ph``, ``v_ron`` the photon and read-out parts of the flat
    spot's variance (noise.sh_centroid_variance_px2 without and with the read-out noise)
    and ``r_ph``, ``r_ron`` their ratios measured on the physical SH
    (:meth:`setup.Geometry.sh_noise_ratio`)."""
    st = cfg.stage1
    n1 = photons_per_subap_frame(cfg, 1)
    v_ph = nz.sh_centroid_variance_px2(geo.sh_spot, n1, 0.0, st.sh.centroid, geo.sh_energy)
    v_all = nz.sh_centroid_variance_px2(geo.sh_spot, n1, st.ron_e, st.sh.centroid,
                                        geo.sh_energy)
    if not (math.isfinite(v_all) and v_all > 0):
        return 1.0
    r_ph, r_ron = geo.sh_noise_ratio(lenslet_var_m2)
    return (v_ph * r_ph + (v_all - v_ph) * r_ron) / v_all


def sh_noise_psd(cfg, geo, fx, fy, k2=None) -> np.ndarray:
    """The stage-1 reconstruction noise PSD per frame [m^2 m^2] at (fx, fy)
    (noise.sh_noise_psd_measured with the measured lenslet response; ``k2`` its
    ``|Kx|^2 + |Ky|^2`` there, if known)."""
    if k2 is None:
        kx, ky = geo.sh_response(fx, fy)
        k2 = np.abs(kx) ** 2 + np.abs(ky) ** 2
    d1 = cfg.telescope.diameter_m / cfg.stage1.n_subap
    return nz.sh_noise_psd_measured(d1, _sh_sigma_px(cfg, geo), k2)


def _sh_response2(geo, g: _Grid) -> np.ndarray:
    """``|Kx|^2 + |Ky|^2`` of the measured lenslet response at the sub-points."""
    def build():
        kx, ky = geo.sh_response(g.sx, g.sy)
        return np.abs(kx) ** 2 + np.abs(ky) ** 2
    return _memo((geo.key, "sh_response2"), build)


def _cao_terms(cfg, geo, g: _Grid, s1: _Stage1, loops: Loops, tab: Tables, vel, wl, og,
               noise_psd2_sub, nonlin_psd2_sub=None, band=None) -> dict:
    """The terms of the CAO residual PSD on the crop (turbulence per layer, SH aliasing
    and noise, pyramid aliasing, noise and non-linear measurement error); outside stage
    2's region the stage-1 residual.  ``nonlin_psd2_sub``: the pyramid's even measurement
    error [m^2 m^2] at the sub-points of stage 2's region (:func:`_pyramid_nonlinear`),
    or None.  ``band``: (index, (m, m) bool cells) to compute the stage-2 terms only on
    those cells of stage 2's region (the others keep the stage-1 values, or any: the
    caller, :func:`_cao_banded`, takes these cells only)."""
    ng1_alone, ng1_cao, ng2 = noise_gains(loops)
    tag = () if band is None else ("band", band[0])
    m = s1.sub_c2 if band is None else _memo(
        _spatial_key(cfg, geo) + ("c2s_sub",) + tag, lambda: s1.sub_c2 & band[1][..., None])
    key = _spatial_key(cfg, geo) + ("c2s",) + tag
    # only the cells with a sub-point in stage 2's region change (the same numbers as
    # the whole crop's sub-points copied, replaced there and averaged)
    cells = _memo(key + ("cells",), lambda: np.flatnonzero(m.any(-1)))
    n_s = m.shape[-1]
    sub = np.ascontiguousarray(s1.res1_sub.reshape(len(wl), -1, n_s)[:, cells])
    pos, sx, sy = _memo(key + ("sub_points",), lambda: (
        np.flatnonzero(m.reshape(-1, n_s)[cells]), np.ascontiguousarray(g.sx[m]),
        np.ascontiguousarray(g.sy[m])))
    # sub[:, mask] = _lines(h_cao at the sub-points of c2s) * W there, fused
    scatter_lines(tab.f_hz, tab.h_cao, sx, sy, vel, wl, _von_karman(
        cfg, geo, "c2s" + "".join(map(str, tag)), lambda: np.hypot(g.sx[m], g.sy[m])),
        pos, sub)
    res_layers = s1.res1_layers.copy()
    res_layers.reshape(len(wl), -1)[:, cells] = mean_last(sub)
    # stage-1 aliasing through the cascade inside stage 2's region
    alias1 = s1.alias1.copy()
    if s1.sh_alias is not None:
        idx, gx, gy, src = s1.sh_alias
        in2 = s1.c2.ravel()[idx]
        if band is not None:
            in2 = in2 & band[1].ravel()[idx]
        gx, gy, src = _memo(_spatial_key(cfg, geo) + ("sh_alias_c2", cfg.atmosphere.r0_m,
                                                      cfg.atmosphere.L0_m) + tag, lambda: (
            np.ascontiguousarray(gx[:, in2]), np.ascontiguousarray(gy[:, in2]),
            np.ascontiguousarray(src[:, in2])))
        # np.sum(src * _lines(m1) * _lines(q1_cao), axis=(0, 1)), fused
        m1 = _kept_lines(_spatial_key(cfg, geo) + ("sh_alias_c2",) + tag, tab, "m1", gx, gy,
                         vel, wl)
        alias1.ravel()[idx[in2]] = alias_sum(tab.f_hz, m1, tab.q1_cao, np.ones_like(wl), gx,
                                             gy, vel, src)
    noise1 = s1.noise1 * np.where(s1.c2, ng1_cao, ng1_alone)
    alias2 = _pyramid_aliasing(cfg, geo, g, s1, tab, vel, wl, ng1_alone, ng2, band)
    noise2 = np.where(s1.sub_c2, noise_psd2_sub / og ** 2, 0.0).mean(-1) * ng2
    out = {"turbulence": res_layers, "aliasing1": alias1, "noise1": noise1,
           "aliasing2": alias2, "noise2": noise2}
    if nonlin_psd2_sub is not None:
        # a measurement error e: the loop leaves -N2 e / OG; frozen with the layers (a pair
        # of components k_a, k_b of one layer beats at (k_a - k_b) . v)
        n2 = np.sum(_kept_lines(_spatial_key(cfg, geo) + ("c2s",) + tag, tab, "q2", sx, sy,
                                vel, wl), axis=0)
        sub = np.zeros(m.shape)
        sub[m] = nonlin_psd2_sub[m] * n2 / og ** 2
        out["nonlinear2"] = sub.mean(-1)
    return out


def _pyramid_nonlinear(cfg, geo, g: _Grid, w1_full, piston_w, lam2) -> np.ndarray | None:
    """The pyramid's even (non-linear) measurement error [OPD PSD, m^2 m^2] at the crop's
    sub-points inside stage 2's region, from the residual stage 2 does not correct (the
    stage-1 residual ``w1_full`` outside stage 2's region: its phase variances at the
    pyramid wavelength inside stage 1's band and beyond), read from the table measured
    on the physical stage 2 (:meth:`setup.Geometry.pyramid_nonlinear_psd`); None for a
    non-pyramid stage 2 or without the table."""
    if cfg.stage2.wfs != "pyramid" or geo.pyr_nl is None or not np.any(geo.pyr_nl):
        return None

    def masks():
        fy, fx = np.meshgrid(geo.freq_cpm, geo.freq_cpm, indexing="ij")
        c2 = atm.control_region(fx, fy, cfg, 2) & atm.control_region(fx, fy, cfg, 1)
        band = stage1_band(cfg, geo.freq_cpm)
        return band & ~c2, ~band
    between, out = _memo(_spatial_key(cfg, geo) + ("nl_masks",), masks)
    k = (2 * np.pi / lam2) ** 2 * g.df ** 2
    wp = w1_full * piston_w
    vb, vo = float(np.sum(wp[between])) * k, float(np.sum(wp[out])) * k
    _, c2s, _, _ = _regions(cfg, geo, g)
    r = _memo((geo.key, "sub_radius"), lambda: np.hypot(g.sx, g.sy))
    return np.where(c2s, geo.pyramid_nonlinear_psd(vb, vo, r), 0.0)


def _banded_og(cfg, geo) -> bool:
    """The stage-2 loop per frequency band (:data:`PER_FREQUENCY_OG`, a pyramid stage 2
    of a CAO and a per-frequency OG table)."""
    return (cfg.run.stages == 2 and PER_FREQUENCY_OG and cfg.stage2.wfs == "pyramid"
            and geo.pyr_og_f is not None and geo.pyr_og_f.shape[2] > 1)


def _og_band_cells(cfg, geo, g: _Grid) -> list[np.ndarray]:
    """The crop cells of each band of the per-frequency OG: the equal-area annuli of
    stage 2's band ``|f| < (n_act - 1) / (2 D)`` whose centres are the OG table's probes
    (:func:`setup.pyramid_gain_table`), by the cell centre's ``|f|``."""
    def build():
        n = geo.pyr_og_f.shape[2]
        fc = (cfg.stage2.n_act - 1) / (2 * cfg.telescope.diameter_m)
        edges = fc * np.sqrt(np.arange(1, n) / n)
        b = np.searchsorted(edges, np.hypot(g.fx, g.fy), side="right")
        return [b == i for i in range(n)]
    return _memo(_spatial_key(cfg, geo) + ("og_bands",), build)


def _cao_banded(cfg, geo, g: _Grid, s1, ogv, og1, f_max, tab, vel, wl, n_psd2, nonlin):
    """The CAO terms with the stage-2 loop per band of spatial frequency: band b's cells
    (:func:`_og_band_cells`) take the terms of the loop at the effective gain
    ``g2 OG_b`` and their noise and non-linear error divided by ``OG_b^2``.  Returns
    (terms, the tables of the last band; their stage-1 part is shared) or None if a
    band's loop is unstable."""
    cells = _og_band_cells(cfg, geo, g)
    terms = None
    for b, (mask, og_b) in enumerate(zip(cells, ogv)):
        loops = _loops(cfg, float(og_b), og1)
        if not loops.stable():
            return None
        tab = make_tables(loops, f_max, stage1=tab)
        t_b = _cao_terms(cfg, geo, g, s1, loops, tab, vel, wl, float(og_b), n_psd2, nonlin,
                         band=(b, mask))
        if terms is None:
            terms = {k: v.copy() for k, v in t_b.items()}
        else:
            for k, v in t_b.items():
                terms[k][..., mask] = v[..., mask]
    return terms, tab


def _pyramid_alias_geometry(cfg, geo, g: _Grid, c2, tag: tuple = ()
                            ) -> tuple[np.ndarray, ...]:
    """(idx, gx, gy, weight, in stage 1's region, crop cell ix, iy, inside the crop) of
    the pyramid aliases of the cells ``idx`` of stage 2's region."""
    def build():
        d2 = cfg.telescope.diameter_m / cfg.stage2.n_subap
        idx = np.flatnonzero(c2)
        gx, gy, wgt = alias_weights("pyramid", g.fx.ravel()[idx], g.fy.ravel()[idx], d2,
                                    ALIAS_ORDER)
        in1 = atm.control_region(gx, gy, cfg, 1)
        h = g.k[-1]
        ix = np.rint(gx / g.df).astype(int) + h
        iy = np.rint(gy / g.df).astype(int) + h
        inside = in1 & (ix >= 0) & (ix <= 2 * h) & (iy >= 0) & (iy <= 2 * h)
        return idx, gx, gy, wgt, in1, ix, iy, inside
    return _memo(_spatial_key(cfg, geo) + ("pyr_alias",) + tag, build)


def _pyramid_aliasing(cfg, geo, g: _Grid, s1: _Stage1, tab, vel, wl, ng1_alone, ng2,
                      band=None):
    """Pyramid aliasing into stage 2's region: the stage-1 residual at g (turbulence per
    layer through |N2(g.v)|^2, its aliasing and noise through the white-noise gain) or the
    turbulence beyond stage 1's region.  ``band``: as :func:`_cao_terms` (those cells
    only)."""
    out = np.zeros(g.fx.shape)
    if cfg.run.anti_aliasing or cfg.stage2.wfs != "pyramid":
        return out
    tag = () if band is None else ("band", band[0])
    c2 = s1.c2 if band is None else s1.c2 & band[1]
    idx, gx, gy, wgt, in1, ix, iy, inside = _pyramid_alias_geometry(cfg, geo, g, c2, tag)
    w_g = _von_karman(cfg, geo, "pyr_alias" + "".join(map(str, tag)),
                      lambda: np.hypot(gx, gy))
    # w_g * np.sum(np.where(in1, _lines(h_stage1), w_l) * _lines(q2), axis=0), fused
    turb = w_g * pyramid_layers(tab.f_hz, tab.h_stage1, tab.q2, gx, gy, vel, wl, in1)
    # non-turbulent stage-1 residual at g: nearest crop cell (ix, iy)
    h = g.k[-1]
    fast1 = s1.alias1 + s1.noise1 * ng1_alone
    other = np.where(inside, fast1[np.clip(iy, 0, 2 * h), np.clip(ix, 0, 2 * h)], 0.0) * ng2
    out.ravel()[idx] = np.sum(wgt * (turb + other), axis=0)
    return out


def _failed_result(cfg, status: str, message: str, ph1, ph2, t0) -> JobResult:
    nan = float("nan")
    return JobResult(status=status, message=message, diverged_at_s=0.0 if status ==
                     "diverged" else None, stages=cfg.run.stages, seed=cfg.run.seed,
                     wfe_turbulence_nm=nan, wfe_stage1_nm=nan, wfe_stage2_nm=nan, wfe_nm=nan,
                     stage1_photons_per_subap_frame=ph1, stage2_photons_per_subap_frame=ph2,
                     gain1=cfg.stage1.gain, gain2=cfg.stage2.gain,
                     separation_lambda_d=np.zeros(0), contrast=None, contrast_mean=None,
                     contrast_40mas=nan, wall_s=time.perf_counter() - t0)


def _embed(full: np.ndarray, crop: np.ndarray, h: int) -> np.ndarray:
    out = full.copy()
    idx = np.arange(-h, h + 1) % full.shape[0]
    out[np.ix_(idx, idx)] = crop
    out[0, 0] = 0.0                              # piston: not seen
    return out


def _variance(w_full, piston_weight, df) -> float:
    return float(np.sum(w_full * piston_weight) * df * df)


@dataclass
class Residual:
    """The residual PSDs of one configuration.

    w_stage1, w_final : (n_fft, n_fft) OPD PSD [m^2 m^2] of the stage-1 and of the final
    residual on the science FFT grid (FFT order); terms1, terms : the crop arrays of each
    term (``turbulence`` per layer (L, m, m), ``fitting``, ``aliasing1``, ``noise1``,
    ``aliasing2``, ``noise2``), for stage 1 and the final residual; optical_gain : the
    pyramid OG used; sh_optical_gain : the SH centroid gain around the stage-1 residual
    relative to the flat spot's (multiplies the stage-1 loop gain; the noise divided by
    its square); sh_noise_factor : the SH centroid noise variance around the stage-1
    residual relative to the flat spot's (:func:`sh_noise_factor`); df_cpm : grid pitch;
    piston_weight : ``1 - piston_filter``;
    w_turbulence : the turbulence PSD on the full grid; optical_gain_bands : the OG per
    band of stage 2's region (:func:`_cao_banded`; ``optical_gain`` is their mean), or
    None.
    """

    w_stage1: np.ndarray
    w_final: np.ndarray
    terms1: dict
    terms: dict
    optical_gain: float
    sh_optical_gain: float
    df_cpm: float
    piston_weight: np.ndarray
    half_width_px: int
    w_turbulence: np.ndarray
    sh_noise_factor: float = 1.0
    optical_gain_bands: np.ndarray | None = None

    def variance_m2(self, w_full: np.ndarray) -> float:
        """Piston-removed variance of a full-grid PSD [m^2]."""
        return _variance(w_full, self.piston_weight, self.df_cpm)

    def term_wfe_nm(self, final: bool = True) -> dict:
        """WFE [nm] of each term: ``fitting`` (all the turbulence outside stage 1's
        region, on the grid), ``servo_lag`` (the turbulence left inside it), the aliasing
        and noise of each stage."""
        t = self.terms if final else self.terms1
        h = self.half_width_px
        zero = np.zeros_like(self.w_final)
        outside = _embed(self.w_turbulence, np.zeros(t["fitting"].shape), h)
        out = {"fitting": self.variance_m2(outside + _embed(zero, t["fitting"], h)),
               "servo_lag": self.variance_m2(_embed(zero, t["turbulence"].sum(0)
                                                    - t["fitting"], h))}
        for name in ("aliasing1", "noise1", "aliasing2", "noise2", "nonlinear2"):
            if name in t:
                out[name] = self.variance_m2(_embed(zero, t[name], h))
        return {k: math.sqrt(max(v, 0.0)) * 1e9 for k, v in out.items()}


def _fast(terms: dict) -> np.ndarray:
    return sum(v for k, v in terms.items() if k not in ("turbulence", "fitting"))


def _stage1_key(cfg: SystemConfig, geo: Geometry) -> tuple:
    """What the stage-1 part of :func:`residual` depends on: everything but the run's
    length and seed, the stage-2 gain and its compensation (the stage-1 loop does not see
    stage 2; the stage-2 gain's stability at OG = 1 is tested before); the same for a
    gain search's CAO jobs and the grid's stage-1-alone and CAO jobs of a flux point."""
    r = cfg.run
    return (geo.key, "stage1", cfg.atmosphere, cfg.telescope, cfg.star, cfg.beam, cfg.stage1,
            replace(cfg.stage2, gain=0.0, optical_gain_compensation=False), cfg.science,
            cfg.photometry, r.stages, r.noise, r.anti_aliasing)


def _stage1_part(cfg, geo, g: _Grid, vel, wl, f_max, n_psd1, full_turb, h):
    """The stage-1 residual at the fixed point of the SH centroid gain and noise around
    it: (og1, the _Stage1, its terms, its PSD on the full grid, the noise factor
    :func:`sh_noise_factor`), or None if the loop is unstable."""
    tel = cfg.telescope
    og1 = nf1 = 1.0
    sh = cfg.stage1.wfs == "shack-hartmann"
    for _ in range(SH_OG_ITERATIONS if sh else 1):   # fixed point of the SH centroid gain
        loops = _loops(cfg, 1.0, og1)
        if not loops.stable():
            return None
        tab = make_tables(loops, f_max)
        s1 = _stage1(cfg, geo, g, tab, vel, wl, n_psd1 * nf1 / og1 ** 2)
        terms1 = {"turbulence": s1.res1_layers, "fitting": s1.fitting,
                  "aliasing1": s1.alias1, "noise1": s1.noise1 * noise_gains(loops)[0]}
        w1_full = _embed(full_turb, terms1["turbulence"].sum(0) + _fast(terms1), h)
        if not sh:
            break
        lv = lenslet_variance_m2(w1_full, geo.freq_cpm, tel.diameter_m / cfg.stage1.n_subap,
                                 g.df)
        new, new_nf = geo.sh_optical_gain(lv), sh_noise_factor(cfg, geo, lv)
        done = abs(new - og1) < OG_TOL and abs(new_nf - nf1) < OG_TOL
        og1, nf1 = new, new_nf
        if done:
            break
    return og1, s1, terms1, w1_full, nf1


def residual(cfg: SystemConfig, geo: Geometry) -> Residual | None:
    """The residual PSDs of ``cfg`` (module docstring); None if a loop is unstable (with
    its effective gains)."""
    loops = _loops(cfg, 1.0)
    if not loops.stable():
        return None
    a, tel = cfg.atmosphere, cfg.telescope
    g = _grid(geo)
    vel = atm.layer_velocities(cfg)
    wl = atm.layer_weights(cfg)
    f_alias = (np.abs(g.sx).max() + (ALIAS_ORDER + 0.5) * cfg.stage1.n_subap / tel.diameter_m)
    f_max = math.sqrt(2) * f_alias * max(float(np.hypot(*vel.T).max()), 1e-3) + 10.0
    noise_on = cfg.run.noise
    d2 = tel.diameter_m / cfg.stage2.n_subap
    n_psd1 = sh_noise_psd(cfg, geo, g.sx, g.sy, _sh_response2(geo, g)) \
        if noise_on and cfg.stage1.wfs == "shack-hartmann" else np.zeros_like(g.sx)
    full_turb = _memo((geo.key, "vk_full", a.r0_m, a.L0_m), lambda: atm.von_karman_psd(
        np.hypot(*np.meshgrid(geo.freq_cpm, geo.freq_cpm)), a.r0_m, a.L0_m))

    def piston_weight():
        fy, fx = np.meshgrid(geo.freq_cpm, geo.freq_cpm, indexing="ij")
        return 1.0 - atm.piston_filter(np.hypot(fx, fy), tel.diameter_m, tel.obstruction_m)
    piston_w = _memo((geo.key, "piston_weight"), piston_weight)
    h = geo.half_width_px
    st1 = _memo_stage1(_stage1_key(cfg, geo), lambda: _stage1_part(
        cfg, geo, g, vel, wl, f_max, n_psd1, full_turb, h))
    if st1 is None:
        return None
    og1, s1, terms1, w1_full, nf1 = st1
    og, terms, w_full, ogv = 1.0, terms1, w1_full, None
    if cfg.run.stages == 2:
        lam2 = BANDS_M[cfg.beam.band(2)][0]
        def band_variances(w):
            """The residual's phase variances [rad^2 at the pyramid's wavelength]
            inside stage 1's band and beyond: the OG tables' arguments."""
            band = _memo((geo.key, "stage1_band"), lambda: stage1_band(cfg, geo.freq_cpm))
            k = (2 * np.pi / lam2) ** 2 * g.df ** 2
            wp = w * piston_w
            return float(np.sum(wp[band])) * k, float(np.sum(wp[~band])) * k

        def pyramid_og(w):
            return geo.pyramid_optical_gain(*band_variances(w))

        def pyramid_og_bands(w):
            return geo.pyramid_optical_gain_bands(*band_variances(w))
        if cfg.stage2.wfs == "pyramid":   # start from the OG around the stage-1 residual
            og = pyramid_og(w1_full)
        n_psd2 = np.zeros_like(g.sx)
        if noise_on and cfg.stage2.wfs == "pyramid":
            var_s = nz.pyramid_signal_variance(photons_per_subap_frame(cfg, 2),
                                               cfg.stage2.ron_e, geo.pyr_transmitted)
            s2 = _memo((geo.key, "pyr_s2"), lambda: geo.pyramid_sensitivity2(g.sx, g.sy))
            n_psd2 = nz.pyramid_noise_psd(g.sx, g.sy, d2, math.sqrt(var_s), s2, lam2)
        nonlin = None if not PYRAMID_NONLINEAR else _pyramid_nonlinear(
            cfg, geo, g, w1_full, piston_w, lam2)
        tab = None                  # the stage-1 tables do not change with OG: kept
        banded = _banded_og(cfg, geo)
        ogv = pyramid_og_bands(w1_full) if banded else None
        for _ in range(OG_ITERATIONS if cfg.stage2.wfs == "pyramid" else 1):
            if banded:
                out = _cao_banded(cfg, geo, g, s1, ogv, og1, f_max, tab, vel, wl, n_psd2,
                                  nonlin)
                if out is None:
                    return None
                terms, tab = out
            else:
                loops = _loops(cfg, og, og1)
                if not loops.stable():
                    return None
                tab = make_tables(loops, f_max, stage1=tab)
                terms = _cao_terms(cfg, geo, g, s1, loops, tab, vel, wl, og, n_psd2, nonlin)
            terms["fitting"] = s1.fitting
            w_full = _embed(full_turb, terms["turbulence"].sum(0) + _fast(terms), h)
            if banded:                              # the same, per band
                new_v = np.sqrt(ogv * pyramid_og_bands(w_full))
                done, ogv = float(np.max(np.abs(new_v - ogv))) < OG_TOL, new_v
                og = float(np.mean(ogv))
                if done:
                    break
            elif cfg.stage2.wfs == "pyramid":        # damped fixed point of OG = table(sig2)
                new = math.sqrt(og * pyramid_og(w_full))
                done, og = abs(new - og) < OG_TOL, new
                if done:
                    break
    return Residual(w_stage1=w1_full, w_final=w_full, terms1=terms1, terms=terms,
                    optical_gain=og, optical_gain_bands=ogv, sh_optical_gain=og1,
                    sh_noise_factor=nf1, df_cpm=g.df, piston_weight=piston_w,
                    half_width_px=h, w_turbulence=full_turb)


def simulate(cfg: SystemConfig, cache_dir=None, geo: Geometry | None = None) -> JobResult:
    """The analytic tier's result for ``cfg`` (module docstring; docs/ANALYTIC.md): the
    fields of the physical path's JobResult that a long-exposure model gives (WFE per
    stage, Strehl, contrast curves, A1-A3, images); no time series, ``n_psf`` = the
    number of science frames the physical run would take.  An unstable loop (at its
    effective gains), or a residual no better than ``run.divergence_factor`` x the
    turbulence (the physical path's "no correction" test, engine.divergence), gives status
    "diverged" (NaN metrics)."""
    t0 = time.perf_counter()
    geo = geo if geo is not None else geometry(cfg, cache_dir)
    ph1, ph2 = photons_per_subap_frame(cfg, 1), photons_per_subap_frame(cfg, 2)
    two = cfg.run.stages == 2
    res = residual(cfg, geo)
    if res is None:
        return _failed_result(cfg, "diverged", "integrator loop unstable at its effective "
                              "gains (analytic)", ph1, ph2, t0)
    a, tel, sci = cfg.atmosphere, cfg.telescope, cfg.science
    psf, coro, _ = psfm.images(res.w_final, res.df_cpm, sci.wavelength_m, geo)
    exposure = cfg.run.duration_s - cfg.run.burn_in_s
    n_frames = max(int(exposure * cfg.stage2.rate_hz / sci.psf_every_steps), 1)
    vel = atm.layer_velocities(cfg)
    slow, fast = res.terms["turbulence"], _fast(res.terms)
    if "nonlinear2" in res.terms:     # on the layers' lines (_cao_terms): slow speckles
        nl = res.terms["nonlinear2"]
        slow = slow + atm.layer_weights(cfg)[:, None, None] * nl[None]
        fast = fast - nl
    kappa = psfm.speckle_kappa(slow, fast, psfm.layer_kappa(np.hypot(*vel.T), exposure, geo),
                               n_frames)
    prod = psfm.contrast_products(coro, psf, kappa, sci, geo.radius_lambda_d,
                                  geo.lambda_over_d_mas)
    nyq = 0.5 / tel.pixel_m
    wfe_t = math.sqrt(_memo(("piston_removed", a.r0_m, a.L0_m, tel.diameter_m,
                             tel.obstruction_m, nyq), lambda: atm.piston_removed_variance(
        a.r0_m, a.L0_m, tel.diameter_m, tel.obstruction_m, nyq))) * 1e9
    wfe1 = math.sqrt(res.variance_m2(res.w_stage1)) * 1e9
    wfe2 = math.sqrt(res.variance_m2(res.w_final)) * 1e9 if two else float("nan")
    worst = max(wfe1, wfe2) if two else wfe1
    if not worst < cfg.run.divergence_factor * wfe_t:   # the physical "no correction" test
        return _failed_result(cfg, "diverged", f"no correction: residual {worst:.0f} nm RMS "
                              f">= {cfg.run.divergence_factor:g} x the turbulence "
                              f"({wfe_t:.0f} nm) (analytic)", ph1, ph2, t0)
    return JobResult(
        status="ok", message="", diverged_at_s=None, stages=cfg.run.stages,
        seed=cfg.run.seed, wfe_turbulence_nm=wfe_t, wfe_stage1_nm=wfe1, wfe_stage2_nm=wfe2,
        wfe_nm=wfe2 if two else wfe1, stage1_photons_per_subap_frame=ph1,
        stage2_photons_per_subap_frame=ph2, gain1=cfg.stage1.gain, gain2=cfg.stage2.gain,
        separation_lambda_d=prod["separation_lambda_d"], contrast=prod["contrast"],
        contrast_mean=prod["contrast_mean"], contrast_40mas=prod["contrast_40mas"],
        annulus_mean_contrast=prod["annulus_mean_contrast"], psf=psf,
        coronagraphic_psf=coro, strehl=prod["strehl"],
        lambda_over_d_mas=geo.lambda_over_d_mas, n_psf=n_frames,
        stage1_frames=int(round(cfg.run.duration_s * cfg.stage1.rate_hz)),
        stage2_optical_gains=np.array([res.optical_gain]) if two else None,
        calibration_key=geo.key, wall_s=time.perf_counter() - t0, loop_wall_s=0.0)


def error_budget(cfg: SystemConfig, cache_dir=None) -> dict:
    """Per term of stage 1 alone (``stage1``) and of the final residual (``final``): WFE
    [nm] (:meth:`Residual.term_wfe_nm`) and ``contrast_mean`` (first-order image of the
    term's PSD over the total's long-exposure peak, the budget command's normalisation);
    ``separation_lambda_d``; empty if a loop is unstable."""
    geo = geometry(cfg, cache_dir)
    res = residual(cfg, geo)
    if res is None:
        return {}
    sci = cfg.science
    out = {"optical_gain": res.optical_gain}
    h = res.half_width_px
    zero = np.zeros_like(res.w_final)
    for name, terms, total in (("stage1", res.terms1, res.w_stage1),
                               ("final", res.terms, res.w_final)):
        psf, _, _ = psfm.images(total, res.df_cpm, sci.wavelength_m, geo)
        peak = float(psf.max())
        wfe = res.term_wfe_nm(name == "final")
        parts = {"fitting": _embed(res.w_turbulence, terms["fitting"], h),
                 "servo_lag": _embed(zero, terms["turbulence"].sum(0) - terms["fitting"], h)}
        parts.update({k: _embed(zero, terms[k], h) for k in wfe if k in terms})
        sec = {}
        for k, w in parts.items():
            _, coro, _ = psfm.images(w, res.df_cpm, sci.wavelength_m, geo)
            sep, _, mean = contrast_curve(coro, peak, geo.radius_lambda_d,
                                          width_lambda_d=sci.annulus_width_lambda_d,
                                          r_max_lambda_d=sci.field_lambda_d)
            sec[k] = {"wfe_nm": wfe[k], "contrast_mean": mean}
        out[name] = sec
        out["separation_lambda_d"] = sep
    return out
