"""The per-geometry set-up of the analytic tier, computed once and cached.

Everything that does not depend on the turbulence, the flux or the gains: the spatial
frequency grid of the science image, the pupil autocorrelation, the flat SH spot and the
SH centroid gain, the pyramid's transmitted light and its sensitivity per spatial
frequency.  The sensor constants are measured on the physical sensor models
(:func:`caosweep.engine.calibration` builds them the same way), so that the analytic noise
uses the same counts and the same estimators as the physical path.  Cached as
``analytic-<key>.npz`` in the calibration cache folder (:mod:`caosweep.keys`).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import asdict, dataclass

import numpy as np

from caosweep.atomic import atomic_write
from caosweep.config import BANDS_M, SystemConfig
from caosweep.keys import cache_root, content_key
from caosweep.optics.pupil import make_pupil
from caosweep.optics.science import make_science_camera

#: Bump when the set-up changes, to invalidate old caches.
SETUP_VERSION = 9
#: Step of the grid of spatial frequencies on which the SH lenslet response is measured
#: [cycles per lenslet].
SH_PROBE_STEP = 0.125
#: Amplitude of the SH probe sinusoids [rad at the WFS wavelength].
SH_PROBE_RAD = 0.02
#: Scales of the reference residual for the SH centroid gain table (variance factors).
SH_GAIN_SCALES = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)
#: Screens per scale of that table.
SH_GAIN_SCREENS = 4
#: Spatial frequencies [cycles per pupil] at which the pyramid sensitivity is measured.
PYRAMID_PROBE_CPP = (1.0, 2.0, 3.0, 4.5, 6.0, 7.5, 8.5)
#: Amplitude of the probe sinusoids [rad at the WFS wavelength] (small-phase regime).
PYRAMID_PROBE_RAD = 0.02
#: Residual phase variances [rad^2 at the pyramid wavelength] inside stage 1's band of
#: the pyramid optical-gain table (:func:`pyramid_gain_table`) ...
PYRAMID_GAIN_VARIANCES_RAD2 = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
#: ... and outside it.
PYRAMID_GAIN_HIGH_RAD2 = (0.0, 0.25, 0.5, 1.0, 2.0)
#: Screens per variance of that table.
PYRAMID_GAIN_SCREENS = 3
#: Probes of that table per direction (x and the diagonal), at the frequencies that
#: split stage 2's control disk into equal areas (the mean over the KL modes).
PYRAMID_GAIN_PROBES = 4
#: Variances [rad^2 at the pyramid wavelength] of the residual beyond stage 2's control
#: region, inside stage 1's band (between the two control regions) and outside it, of the
#: pyramid's non-linear (even) measurement-error table (:func:`pyramid_nonlinear_table`).
PYRAMID_NL_BETWEEN_RAD2 = (0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2)
PYRAMID_NL_OUT_RAD2 = (0.05, 0.1, 0.2, 0.4, 0.8)
#: Screens per cell of that table.
PYRAMID_NL_SCREENS = 3


@dataclass(frozen=True, eq=False)
class Geometry:
    """Arrays of one geometry (module docstring).

    n_fft : science FFT size; pixel_m : pupil pixel [m]; freq_cpm : (n_fft,) FFT-order
    spatial frequencies [cycles/m]; acorr : (n_fft, n_fft) pupil autocorrelation in pixel
    counts, FFT order; n_valid : pupil pixels; half_width_px, radius_lambda_d,
    lambda_over_d_mas : the science camera's crop; sh_spot : (p, p) flat spot per photon
    of a full lenslet; sh_energy : its energy in the window per photon; sh_gain : centroid
    gain (slope / geometric tilt); sh_pixel_rad : SH pixel scale [rad]; pyr_transmitted :
    mean light of a valid pyramid subaperture in its 4 pixels per photon;
    pyr_probe_cpm : probe frequencies [cycles/m]; pyr_s2_axis, pyr_s2_diag : |S|^2
    (signal^2 / rad^2, Sx and Sy summed) for probes along x and along the diagonal;
    sh_k_cpm : (k,) probe axis [cycles/m]; sh_kx, sh_ky : (k, k) complex lenslet
    response [px / m] on (fy, fx) (:meth:`sh_response`); sh_og_var_m2, sh_og : the SH
    centroid gain around a residual, relative to the flat spot's, against the residual's
    within-lenslet variance (:meth:`sh_optical_gain`); pyr_og_var_rad2, pyr_og : the
    pyramid's optical gain (pyr_og[i, j]) against the residual phase variances at its
    wavelength inside (pyr_og_var_rad2[i]) and outside (pyr_og_high_rad2[j]) stage 1's
    band (:meth:`pyramid_optical_gain`); sh_nv_photon, sh_nv_ron : the photon and
    read-out parts of the SH centroid noise variance around a residual, relative to the
    flat spot's, on the same abscissa (:meth:`sh_noise_ratio`); amplitude : (n_fft,
    n_fft) the pupil amplitude at [:n, :n] of the science FFT grid (the perfect
    coronagraph's projection, :func:`caosweep.analytic.psf.images`).
    """

    n_fft: int
    pixel_m: float
    freq_cpm: np.ndarray
    acorr: np.ndarray
    n_valid: int
    half_width_px: int
    radius_lambda_d: np.ndarray
    lambda_over_d_mas: float
    sh_spot: np.ndarray
    sh_energy: float
    sh_gain: float
    sh_pixel_rad: float
    pyr_transmitted: float
    pyr_probe_cpm: np.ndarray
    pyr_s2_axis: np.ndarray
    pyr_s2_diag: np.ndarray
    sh_k_cpm: np.ndarray
    sh_kx: np.ndarray
    sh_ky: np.ndarray
    sh_og_var_m2: np.ndarray
    sh_og: np.ndarray
    pyr_og_var_rad2: np.ndarray
    pyr_og_high_rad2: np.ndarray
    pyr_og: np.ndarray
    sh_nv_photon: np.ndarray
    sh_nv_ron: np.ndarray
    amplitude: np.ndarray
    pyr_og_f: np.ndarray = None
    pyr_og_f_cpm: np.ndarray = None
    pyr_nl_between_rad2: np.ndarray = None
    pyr_nl_out_rad2: np.ndarray = None
    pyr_nl_cpm: np.ndarray = None
    pyr_nl: np.ndarray = None
    key: str = ""

    def pyramid_nonlinear_psd(self, var_between_rad2: float, var_out_rad2: float,
                              f_cpm) -> np.ndarray:
        """The pyramid's even (non-linear) measurement error [OPD PSD, m^2 m^2] at the
        spatial frequencies ``|f_cpm|`` inside stage 2's control region, for a residual
        of phase variances ``var_between_rad2`` (stage 1's band outside stage 2's region)
        and ``var_out_rad2`` (beyond stage 1's band) [rad^2 at the pyramid wavelength]:
        the table of :func:`pyramid_nonlinear_table` (normalised by the squared total
        variance, the quadratic term's scaling) interpolated bilinearly in the two
        variances (clamped to the table) and linearly in ``|f|`` (clamped), times the
        squared total variance."""
        if self.pyr_nl is None or self.pyr_nl.size == 0:
            return np.zeros(np.shape(f_cpm))
        vb, vo = self.pyr_nl_between_rad2, self.pyr_nl_out_rad2
        xb = min(max(var_between_rad2, vb[0]), vb[-1])
        xo = min(max(var_out_rad2, vo[0]), vo[-1])
        per_o = np.array([[np.interp(xo, vo, self.pyr_nl[i, :, k]) for k in
                           range(self.pyr_nl.shape[2])] for i in range(vb.size)])
        prof = np.array([np.interp(xb, vb, per_o[:, k]) for k in range(per_o.shape[1])])
        tot = max(var_between_rad2, 0.0) + max(var_out_rad2, 0.0)
        return np.interp(np.abs(np.asarray(f_cpm, float)), self.pyr_nl_cpm, prof) * tot ** 2

    def pyramid_optical_gain(self, var_in_rad2: float, var_out_rad2: float = 0.0) -> float:
        """The pyramid's optical gain around a residual of piston-removed phase variance
        ``var_in_rad2`` inside stage 1's band and ``var_out_rad2`` outside it [rad^2 at the
        pyramid wavelength], piston removed; bilinear in the table measured by
        :func:`pyramid_gain_table`.  Beyond the largest in-band variance the power law of
        the last two points; beyond the largest out-of-band one the factor
        ``exp(-excess)`` (the Gaussian-phase law of uncorrelated scattering)."""
        return _og_lookup(self.pyr_og_var_rad2, self.pyr_og_high_rad2, self.pyr_og,
                          var_in_rad2, var_out_rad2)

    def pyramid_optical_gain_bands(self, var_in_rad2: float, var_out_rad2: float = 0.0
                                   ) -> np.ndarray:
        """The pyramid's optical gain per probe frequency (``pyr_og_f_cpm``: the centres
        of :data:`PYRAMID_GAIN_PROBES` equal-area annuli of stage 2's band), read as
        :meth:`pyramid_optical_gain` from the per-frequency table (their mean is that
        table's value)."""
        return np.array([_og_lookup(self.pyr_og_var_rad2, self.pyr_og_high_rad2,
                                    self.pyr_og_f[:, :, k], var_in_rad2, var_out_rad2)
                         for k in range(self.pyr_og_f.shape[2])])

    def sh_optical_gain(self, lenslet_var_m2: float) -> float:
        """SH centroid gain relative to the flat spot's for a residual of within-lenslet
        OPD variance ``lenslet_var_m2`` [m^2] (:func:`lenslet_variance_m2`), interpolated
        in the table measured by :func:`sh_gain_table`."""
        return float(np.interp(lenslet_var_m2, self.sh_og_var_m2, self.sh_og))

    def sh_noise_ratio(self, lenslet_var_m2: float) -> tuple[float, float]:
        """(photon, read-out) parts of the SH centroid noise variance around a residual
        of within-lenslet OPD variance ``lenslet_var_m2`` [m^2], each relative to the flat
        spot's (interpolated in the table of :func:`sh_gain_table`)."""
        return (float(np.interp(lenslet_var_m2, self.sh_og_var_m2, self.sh_nv_photon)),
                float(np.interp(lenslet_var_m2, self.sh_og_var_m2, self.sh_nv_ron)))

    def sh_response(self, fx, fy) -> tuple[np.ndarray, np.ndarray]:
        """The measured lenslet response ``(Kx, Ky)`` [px per m of OPD amplitude] at
        (fx, fy) [cycles/m]: a full lenslet centred at x_j under the OPD
        ``a exp(2 pi i f.(x - x_j))`` gives the centroids ``Re(K a)`` (bilinear
        interpolation on the probe grid; 0 beyond it, i.e. beyond the pupil's Nyquist
        frequency, where the physical path's screens hold no power)."""
        from scipy.ndimage import map_coordinates

        k = self.sh_k_cpm
        step = k[1] - k[0]
        fx, fy = np.asarray(fx, float), np.asarray(fy, float)
        coords = np.stack([(fy.ravel() - k[0]) / step, (fx.ravel() - k[0]) / step])
        out = []
        for arr in (self.sh_kx, self.sh_ky):
            re = map_coordinates(arr.real, coords, order=1, mode="constant", cval=0.0)
            im = map_coordinates(arr.imag, coords, order=1, mode="constant", cval=0.0)
            out.append((re + 1j * im).reshape(fx.shape))
        return out[0], out[1]

    def pyramid_sensitivity2(self, fx, fy) -> np.ndarray:
        """``|S(f)|^2`` interpolated in |f| from the probes and in angle between the axis
        (theta = 0) and the diagonal (theta = 45 deg) as ``cos^2(2 theta)``."""
        fx, fy = np.abs(np.asarray(fx, float)), np.abs(np.asarray(fy, float))
        r = np.hypot(fx, fy)
        ax = np.interp(r, self.pyr_probe_cpm, self.pyr_s2_axis)
        dg = np.interp(r, self.pyr_probe_cpm, self.pyr_s2_diag)
        with np.errstate(invalid="ignore"):
            c2 = np.where(r > 0, np.cos(2 * np.arctan2(np.minimum(fx, fy),
                                                        np.maximum(fx, fy))) ** 2, 1.0)
        return ax * c2 + dg * (1 - c2)


def _og_lookup(v, w, g, var_in_rad2: float, var_out_rad2: float) -> float:
    """:meth:`Geometry.pyramid_optical_gain` on the table ``g`` (in-band variances ``v``,
    out-of-band ``w``)."""
    wo = min(max(var_out_rad2, 0.0), w[-1])
    col = np.array([np.interp(wo, w, row) for row in g])        # over v
    vi = max(var_in_rad2, 0.0)
    if vi <= v[-1] or not (col[-1] > 0 and col[-2] > 0 and v[-2] > 0):
        out = float(np.interp(vi, v, col))
    else:
        slope = math.log(col[-1] / col[-2]) / math.log(v[-1] / v[-2])
        out = float(col[-1] * (vi / v[-1]) ** slope)
    return out * math.exp(-max(var_out_rad2 - w[-1], 0.0))


def setup_inputs(cfg: SystemConfig) -> dict:
    """What the geometry depends on (its cache key is the hash of this)."""
    def wfs(i):
        st = cfg.stage(i)
        return {k: getattr(st, k) for k in ("wfs", "n_subap", "detector_px",
                                            "min_illumination")} | {
            "sensor": asdict(st.sensor), "wavelength_m": BANDS_M[cfg.beam.band(i)][0]}
    sci = cfg.science
    # stage 2's control region: the non-linear table's split and Fourier modes
    control2 = [cfg.stage2.n_act, cfg.stage2.n_modes, cfg.stage2.dm_coupling,
                cfg.stage1.n_act, cfg.stage1.n_modes]
    return {"version": SETUP_VERSION, "telescope": asdict(cfg.telescope),
            "stage1": wfs(1), "stage2": wfs(2), "control": control2,
            "science": [sci.wavelength_m, sci.sampling_px_per_lambda_d, sci.field_lambda_d]}


def setup_key(cfg: SystemConfig) -> str:
    return content_key(setup_inputs(cfg), 16)


def _sh_constants(sh, pupil) -> tuple[np.ndarray, float, float]:
    """Flat spot per photon of the brightest (full) lenslet, its window energy, and the
    centroid gain (slope [px] per geometric tilt [px], small tilt along x)."""
    n = pupil.n
    spots = sh.frame(np.zeros((n, n)), 1.0)
    k = int(np.argmax(spots.sum(axis=(1, 2))))
    spot = spots[k]
    energy = float(sh.expected_flux[k]) if sh.expected_flux is not None else float(spot.sum())
    x = (np.arange(n) - (n - 1) / 2.0) * pupil.pixel_m
    tilt = 0.05 * sh.pixel_scale_rad
    opd = np.broadcast_to(x[None, :] * tilt, (n, n)).copy()
    s = sh.slopes(sh.frame(opd, 1.0), 1.0)
    gain = float(s[k] / sh.tilt_to_pixels(tilt))
    return spot, energy, gain


def sh_lenslet_response(cfg: SystemConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measure the response of one full lenslet of the physical SH (same sampling,
    detector, centroid and field stop as stage 1) to sinusoids of every spatial
    frequency on a grid of step :data:`SH_PROBE_STEP` / d up to the pupil's Nyquist
    frequency: a 4 x 4 lenslet SH on an unobstructed pupil, the lenslet at (1, 1), OPD
    ``a cos`` and ``a sin`` of ``2 pi g.(x - x_j)``, ``K = (s_cos + i s_sin) / a``.

    Returns (axis [cycles/m], Kx, Ky) with K of shape (k, k) indexed (gy, gx).
    """
    from caosweep.optics.shack_hartmann import make_shack_hartmann

    st, tel = cfg.stage1, cfg.telescope
    n_ph = tel.pupil_px // st.n_subap
    d = tel.diameter_m / st.n_subap
    lam = BANDS_M[cfg.beam.band(1)][0]
    pupil = make_pupil(4 * d, 0.0, 4 * n_ph)
    sh = make_shack_hartmann(pupil, 4, lam, px_per_subap=st.detector_px // st.n_subap,
                             nyquist=st.sh.nyquist, min_illumination=st.min_illumination,
                             threshold_e=st.sh.threshold_e if st.sh.threshold_e >= 0
                             else None, spatial_filter_lambda_d=st.sh.spatial_filter_lambda_d,
                             expected_flux=st.sh.centroid == "expected-flux")
    iy, ix = np.nonzero(sh.valid)
    j = int(np.flatnonzero((iy == 1) & (ix == 1))[0])
    nv = sh.n_valid
    x = (np.arange(pupil.n) - (pupil.n - 1) / 2.0) * pupil.pixel_m
    xx, yy = np.meshgrid(x - (-0.5 * d), x - (-0.5 * d))
    kmax = 0.5 * n_ph
    axis = np.arange(-kmax, kmax + 1e-9, SH_PROBE_STEP) / d
    a = SH_PROBE_RAD * lam / (2 * np.pi)
    kx = np.zeros((axis.size, axis.size), complex)
    ky = np.zeros_like(kx)
    zero = np.zeros((pupil.n, pupil.n))
    ref = sh.slopes(sh.frame(zero, 1.0), 1.0)
    for iy_, gy in enumerate(axis):
        for ix_, gx in enumerate(axis):
            arg = 2 * np.pi * (gx * xx + gy * yy)
            sc = sh.slopes(sh.frame(a * np.cos(arg), 1.0), 1.0) - ref
            ss = sh.slopes(sh.frame(a * np.sin(arg), 1.0), 1.0) - ref
            kx[iy_, ix_] = (sc[j] + 1j * ss[j]) / a
            ky[iy_, ix_] = (sc[nv + j] + 1j * ss[nv + j]) / a
    return axis, kx, ky


def lenslet_variance_m2(w_full: np.ndarray, freq_cpm: np.ndarray, d_m: float,
                        df_cpm: float) -> float:
    """Within-lenslet OPD variance of a residual PSD on the FFT grid [m^2]: ``sum W (1 -
    sinc^2(d fx) sinc^2(d fy)) df^2`` (what does not average out over a lenslet: it
    broadens the spots)."""
    box = np.sinc(d_m * freq_cpm) ** 2
    return float(np.sum(w_full * (1.0 - box[:, None] * box[None, :])) * df_cpm ** 2)


def sh_gain_table(cfg: SystemConfig, sh, pupil, freq_cpm, df_cpm, gain_flat: float,
                  rng_seed: int = 11) -> tuple[np.ndarray, np.ndarray]:
    """The SH centroid gain around a residual (a small tilt's differential slope over the
    full lenslets, divided by the flat spot's gain) for residual screens of the reference
    shape ``W_ref`` (von Karman, r0 = 0.157 m, L0 = 25 m, outside the SH band; 0.1 of it
    inside) scaled by :data:`SH_GAIN_SCALES`; :data:`SH_GAIN_SCREENS` random screens per
    scale.  Returns (within-lenslet variance [m^2], relative gain), increasing variance.

    Also the centroid *noise* around the residual, from the same noise-free frames: the
    photon and read-out parts of the first-order variance of the configured estimator
    (:func:`centroid_noise_moments`) averaged over the full lenslets and both axes,
    relative to the flat spot's.  A broadened or displaced spot puts its photons on pixels
    farther from the window centre, so the photon part grows (the variance of
    ``sum v_i x_i`` is ``sum N s_i x_i^2`` for Poisson pixels); returned as two more
    arrays, (var, gain, photon ratio, read-out ratio)."""
    from caosweep.analytic.atmosphere import von_karman_psd

    d = cfg.telescope.diameter_m / cfg.stage1.n_subap
    fy, fx = np.meshgrid(freq_cpm, freq_cpm, indexing="ij")
    w_ref = von_karman_psd(np.hypot(fx, fy), 0.157, 25.0)
    inband = (np.abs(fx) < 0.5 / d) & (np.abs(fy) < 0.5 / d)
    w_ref = np.where(inband, 0.1 * w_ref, w_ref)
    w_ref[0, 0] = 0.0
    nf, n = freq_cpm.size, pupil.n
    x = (np.arange(n) - (n - 1) / 2) * pupil.pixel_m
    tilt = 0.1 * sh.pixel_scale_rad
    ramp = np.broadcast_to(x[None, :] * tilt, (n, n))
    full = np.isclose(sh.illumination[np.nonzero(sh.valid)], 1.0)
    rng = np.random.default_rng(rng_seed)
    expected = None
    if cfg.stage1.sh.centroid == "expected-flux" and sh.expected_flux is not None:
        expected = np.asarray(sh.expected_flux)[full]
    var, gain, nv = [], [], []
    for alpha in SH_GAIN_SCALES:
        amp = np.sqrt(alpha * w_ref) * df_cpm
        vals, moms = [], []
        for _ in range(SH_GAIN_SCREENS if alpha > 0 else 1):
            c = (rng.standard_normal((nf, nf)) + 1j * rng.standard_normal((nf, nf))) * amp
            opd = np.real(np.fft.ifft2(c))[:n, :n] * nf * nf
            sp = sh.slopes(sh.frame(opd + ramp, 1.0), 1.0)
            sm = sh.slopes(sh.frame(opd - ramp, 1.0), 1.0)
            vals.append(np.mean(((sp - sm)[:sh.n_valid] / 2)[full]) / sh.tilt_to_pixels(tilt))
            moms.append(centroid_noise_moments(sh.frame(opd, 1.0)[full], expected))
        var.append(lenslet_variance_m2(alpha * w_ref, freq_cpm, d, df_cpm))
        gain.append(float(np.mean(vals)) / gain_flat)
        nv.append(np.mean(moms, axis=0))
    nv = np.array(nv)
    return np.array(var), np.array(gain), nv[:, 0] / nv[0, 0], nv[:, 1] / nv[0, 1]


def centroid_noise_moments(spots: np.ndarray, expected_flux: np.ndarray | None = None
                           ) -> tuple[float, float]:
    """The photon and read-out coefficients ``(a, b)`` of the first-order centroid noise
    variance ``Var c = a / N + b ron^2 / N^2`` [px^2] (N photons per lenslet), averaged
    over the lenslets ``spots`` (k, p, p) (per photon) and both axes: for the
    expected-flux centroid ``c = sum v_i x_i / (N E)`` (``E`` = ``expected_flux``, the
    flat spot's window energy per photon), ``a = sum s_i x_i^2 / E^2``, ``b = sum x_i^2 /
    E^2`` with ``x_i`` from the window centre (:func:`noise.sh_centroid_variance_px2`);
    for the centre of gravity (``expected_flux`` None) the same with ``x_i - xbar`` and
    ``sum s_i`` (first order; Rousset 1999)."""
    k, p, _ = spots.shape
    x = np.arange(p) - (p - 1) / 2.0
    a = b = 0.0
    for s, w in ((spots, x[None, None, :]), (spots, x[None, :, None])):   # x then y
        xx = np.broadcast_to(w, s.shape)
        if expected_flux is not None:
            e2 = np.asarray(expected_flux, float) ** 2
            a += float(np.mean(np.sum(s * xx ** 2, axis=(1, 2)) / e2))
            b += float(np.mean(np.sum(xx ** 2, axis=(1, 2)) / e2))
        else:
            tot = s.sum(axis=(1, 2))
            xbar = np.sum(s * xx, axis=(1, 2)) / tot
            dx = xx - xbar[:, None, None]
            a += float(np.mean(np.sum(s * dx ** 2, axis=(1, 2)) / tot ** 2))
            b += float(np.mean(np.sum(dx ** 2, axis=(1, 2)) / tot ** 2))
    return a / 2.0, b / 2.0


def stage1_band(cfg: SystemConfig, freq_cpm) -> np.ndarray:
    """Boolean mask of stage 1's SH band ``|fx|, |fy| < 1 / (2 d1)`` on the FFT grid."""
    fb = 0.5 * cfg.stage1.n_subap / cfg.telescope.diameter_m
    fy, fx = np.meshgrid(freq_cpm, freq_cpm, indexing="ij")
    return (np.abs(fx) < fb) & (np.abs(fy) < fb)


def residual_reference_psds(cfg: SystemConfig, freq_cpm) -> tuple[np.ndarray, np.ndarray]:
    """The two shapes of the closed-loop residual of the pyramid optical-gain table
    [m^2 m^2, any scale] on the FFT grid: inside stage 1's band ``f^-2`` (a servo-lag and
    noise dominated residual), outside it von Karman (L0 = 25 m: the fitting error); each
    0 in the other's region and at f = 0."""
    from caosweep.analytic.atmosphere import von_karman_psd

    fy, fx = np.meshgrid(freq_cpm, freq_cpm, indexing="ij")
    r = np.hypot(fx, fy)
    band = stage1_band(cfg, freq_cpm)
    with np.errstate(divide="ignore"):
        w_in = np.where(band & (r > 0), 1.0 / np.where(r > 0, r, 1.0) ** 2, 0.0)
    w_out = np.where(band, 0.0, von_karman_psd(r, 0.157, 25.0))
    return w_in, w_out


def pyramid_gain_table(cfg: SystemConfig, pyr, pupil, freq_cpm, df_cpm,
                       rng_seed: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """The optical gain of the physical pyramid around a residual, measured as the
    optical gains of the physical path (:mod:`caosweep.engine.optical_gains`, Deo et al.
    2018): push-pull responses ``d(phi)`` to small sinusoids (cosine, along x and the
    diagonal, :data:`PYRAMID_GAIN_PROBES` frequencies splitting stage 2's control disk
    into equal areas), projected on the flat-wavefront response,
    ``g = d(0) . d(phi) / |d(0)|^2``, averaged over the probes and
    :data:`PYRAMID_GAIN_SCREENS` random screens of the two reference shapes
    (:func:`residual_reference_psds`) scaled to each pair of phase variances inside
    (:data:`PYRAMID_GAIN_VARIANCES_RAD2`) and outside (:data:`PYRAMID_GAIN_HIGH_RAD2`)
    stage 1's band.  Returns (in-band variances, out-of-band variances [rad^2,
    piston-removed, at the pyramid wavelength], optical gain (n_in, n_out), the same per
    probe frequency (n_in, n_out, probes; mean over the two directions), the probe
    frequencies [cycles/m])."""
    from caosweep.analytic.atmosphere import piston_filter

    tel = cfg.telescope
    lam = pyr.wavelength_m
    fy, fx = np.meshgrid(freq_cpm, freq_cpm, indexing="ij")
    pw = 1.0 - piston_filter(np.hypot(fx, fy), tel.diameter_m, tel.obstruction_m)
    shapes = [w / (float(np.sum(w * pw)) * df_cpm ** 2 * (2 * np.pi / lam) ** 2)
              for w in residual_reference_psds(cfg, freq_cpm)]      # unit variance each
    nf, n = freq_cpm.size, pupil.n
    x = (np.arange(n) - (n - 1) / 2.0) * pupil.pixel_m
    xx, yy = np.meshgrid(x, x)
    fc = (cfg.stage2.n_act - 1) / (2 * tel.diameter_m)
    amp = PYRAMID_PROBE_RAD * lam / (2 * np.pi)
    freqs = [fc * math.sqrt((k + 0.5) / PYRAMID_GAIN_PROBES) for k in range(PYRAMID_GAIN_PROBES)]
    probes = []
    for ux, uy in ((1.0, 0.0), (math.sqrt(0.5), math.sqrt(0.5))):
        for f in freqs:
            probes.append(amp * np.cos(2 * np.pi * f * (ux * xx + uy * yy)))

    def responses(opd):
        return [(pyr.signal(pyr.images(opd + p)) - pyr.signal(pyr.images(opd - p)))
                / (2 * amp) for p in probes]
    flat = responses(np.zeros((n, n)))
    rng = np.random.default_rng(rng_seed)
    gains = np.zeros((len(PYRAMID_GAIN_VARIANCES_RAD2), len(PYRAMID_GAIN_HIGH_RAD2)))
    gains_f = np.zeros(gains.shape + (PYRAMID_GAIN_PROBES,))
    for i, v in enumerate(PYRAMID_GAIN_VARIANCES_RAD2):
        for j, u in enumerate(PYRAMID_GAIN_HIGH_RAD2):
            a = np.sqrt(v * shapes[0] + u * shapes[1]) * df_cpm
            vals = []
            for _ in range(PYRAMID_GAIN_SCREENS if v + u > 0 else 1):
                c = (rng.standard_normal((nf, nf)) + 1j * rng.standard_normal((nf, nf))) * a
                opd = np.real(np.fft.ifft2(c))[:n, :n] * nf * nf
                vals.append([np.dot(d0, d) / np.dot(d0, d0)
                             for d0, d in zip(flat, responses(opd))])
            per = np.mean(vals, axis=0)                       # (2 directions x probes)
            gains[i, j] = float(np.mean(per))
            gains_f[i, j] = per.reshape(2, PYRAMID_GAIN_PROBES).mean(axis=0)
    return (np.array(PYRAMID_GAIN_VARIANCES_RAD2, float),
            np.array(PYRAMID_GAIN_HIGH_RAD2, float), gains, gains_f, np.array(freqs))


def pyramid_even_error_m(stage, opd_m: np.ndarray) -> np.ndarray:
    """The DM surface [m, pupil pixels] that a stage's WFS, reconstructor and DM (a
    :class:`caosweep.engine.calibration.StageCalibration`) make of the even part
    ``(s(phi) + s(-phi)) / 2`` of the noiseless signal of the OPD ``opd_m`` [m, pupil
    pixels]: what is measured beyond the linear (odd) response, to second order the
    products of pairs of the OPD's Fourier components (at their difference and sum
    frequencies)."""
    even = 0.5 * (stage.wfs.measure(opd_m, 1.0) + stage.wfs.measure(-opd_m, 1.0))
    return stage.dm.surface_m(stage.commands(stage.reconstruct(even)))


def pyramid_nonlinear_table(cfg: SystemConfig, freq_cpm, df_cpm, cache_dir=None,
                            rng_seed: int = 13) -> tuple[np.ndarray, ...]:
    """The pyramid's non-linear measurement error at low orders, from the residual that
    stage 2 does not correct (issue 18; docs/ANALYTIC.md).  An unmodulated pyramid's
    signal holds, beyond the linear (odd) response, even terms: products of pairs of
    residual components ``k_a``, ``k_b`` appear at ``k_a - k_b``, so the uncorrected
    residual beyond stage 2's region (stage 1's residual between the two control regions
    and the fitting error) is measured as a low-order wavefront that is not there.

    Measured on the physical stage 2 (:func:`caosweep.engine.calibration.calibrate`: the
    pyramid, its modal reconstructor and DM, loaded from the calibration cache or built)
    as the DM surface reconstructed from the even part ``(s(phi) + s(-phi)) / 2`` of the
    signal of random screens ``phi`` of that residual; its OPD PSD from the pupil field's
    FFT (``|FFT|^2 dx^4 / A``, A the pupil area), averaged over
    :data:`PYRAMID_NL_SCREENS` screens and over rings of one cycle per pupil.  Screens:
    ``f^-2`` between the two control regions (inside stage 1's band) and von Karman beyond
    (:func:`residual_reference_psds` with stage 2's region removed), scaled to the
    variances :data:`PYRAMID_NL_BETWEEN_RAD2` x :data:`PYRAMID_NL_OUT_RAD2`.

    Returns (between variances, outside variances [rad^2, at the pyramid wavelength],
    ring centres [cycles/m], table (n_b, n_o, n_rings) [m^2 m^2 per rad^4]: the error PSD
    divided by the squared total variance)."""
    from caosweep.analytic.atmosphere import control_region
    from caosweep.engine.calibration import calibrate

    cal = calibrate(cfg, cache_dir)
    st, pupil = cal.stage2, cal.pupil
    tel = cfg.telescope
    lam = st.wavelength_m
    fy, fx = np.meshgrid(freq_cpm, freq_cpm, indexing="ij")
    c2 = control_region(fx, fy, cfg, 2) & control_region(fx, fy, cfg, 1)
    w_in, w_out = residual_reference_psds(cfg, freq_cpm)
    shapes = []
    for w in (np.where(c2, 0.0, w_in), w_out):
        shapes.append(w / (float(np.sum(w)) * df_cpm ** 2 * (2 * np.pi / lam) ** 2))
    r_cpp = np.hypot(fx, fy) * tel.diameter_m
    rc = math.sqrt(4 * cfg.stage2.n_modes / math.pi ** 2) + 1.0
    rings = np.arange(1, int(rc) + 1).astype(float)
    which = [np.abs(r_cpp - r) < 0.5 for r in rings]
    nf, n = freq_cpm.size, pupil.n
    mask = pupil.mask
    norm = pupil.pixel_m ** 4 / (float(pupil.n_valid) * pupil.pixel_m ** 2)

    def error_psd(opd):
        e = pyramid_even_error_m(st, opd[mask])
        field = np.zeros((nf, nf))
        sub = np.zeros((n, n))
        sub[mask] = e - e.mean()
        field[:n, :n] = sub
        p = np.abs(np.fft.fft2(field)) ** 2 * norm
        return np.array([p[w].mean() for w in which])

    rng = np.random.default_rng(rng_seed)
    table = np.zeros((len(PYRAMID_NL_BETWEEN_RAD2), len(PYRAMID_NL_OUT_RAD2), rings.size))
    for i, vb in enumerate(PYRAMID_NL_BETWEEN_RAD2):
        for j, vo in enumerate(PYRAMID_NL_OUT_RAD2):
            a = np.sqrt(vb * shapes[0] + vo * shapes[1]) * df_cpm
            acc = np.zeros(rings.size)
            for _ in range(PYRAMID_NL_SCREENS):
                c = (rng.standard_normal((nf, nf)) + 1j * rng.standard_normal((nf, nf))) * a
                acc += error_psd(np.real(np.fft.ifft2(c))[:n, :n] * nf * nf)
            table[i, j] = acc / PYRAMID_NL_SCREENS / (vb + vo) ** 2
    return (np.array(PYRAMID_NL_BETWEEN_RAD2, float), np.array(PYRAMID_NL_OUT_RAD2, float),
            rings / tel.diameter_m, table)

def _pyramid_constants(pyr, pupil) -> tuple[float, np.ndarray, np.ndarray]:
    ims = pyr.images(np.zeros((pupil.n, pupil.n)))
    t = float(ims.sum(axis=0)[pyr.valid].mean())
    n = pupil.n
    x = (np.arange(n) - (n - 1) / 2.0) * pupil.pixel_m
    xx, yy = np.meshgrid(x, x)
    # subaperture centres of the valid subapertures, the basis sampled there
    p = n // pyr.n_subap
    xc = x.reshape(pyr.n_subap, p).mean(axis=1)
    xcx, ycy = np.meshgrid(xc, xc)
    iy, ix = np.nonzero(pyr.valid)
    amp_m = PYRAMID_PROBE_RAD * pyr.wavelength_m / (2 * np.pi)
    s2 = {}
    for name, (ux, uy) in (("axis", (1.0, 0.0)), ("diag", (math.sqrt(0.5), math.sqrt(0.5)))):
        vals = []
        for k in PYRAMID_PROBE_CPP:
            f = k / pupil.diameter_m
            tot = 0.0
            arg_c = 2 * np.pi * f * (ux * xcx + uy * ycy)[iy, ix]
            for ph in (0.0, 0.5 * np.pi):
                opd = amp_m * np.cos(2 * np.pi * f * (ux * xx + uy * yy) + ph)
                sig = pyr.signal(pyr.images(opd))
                for comp in np.split(sig, 2):
                    c = 2 * np.mean(comp * np.cos(arg_c + ph))
                    s = 2 * np.mean(comp * np.sin(arg_c + ph))
                    tot += (c ** 2 + s ** 2) / PYRAMID_PROBE_RAD ** 2
            vals.append(tot / 2.0)              # mean of the two probe phases
        s2[name] = np.array(vals)
    probes = np.array(PYRAMID_PROBE_CPP) / pupil.diameter_m
    return t, probes, s2["axis"], s2["diag"]


def build_geometry(cfg: SystemConfig, cache_dir=None) -> Geometry:
    """Compute the :class:`Geometry` of ``cfg`` (seconds: builds both physical WFS)."""
    from caosweep.engine.calibration import _build_wfs

    tel, sci = cfg.telescope, cfg.science
    pupil = make_pupil(tel.diameter_m, tel.obstruction_m, tel.pupil_px)
    cam = make_science_camera(pupil, sci.wavelength_m, sci.sampling_px_per_lambda_d,
                              sci.field_lambda_d)
    nf = cam.n_fft
    a = np.zeros((nf, nf))
    a[:pupil.n, :pupil.n] = pupil.amplitude
    fa = np.fft.fft2(a)
    acorr = np.fft.ifft2(np.abs(fa) ** 2).real
    arrays = {}
    if cfg.stage1.wfs == "shack-hartmann":
        sh, _ = _build_wfs(cfg, pupil, 1)
        spot, energy, gain = _sh_constants(sh, pupil)
        axis, kx, ky = sh_lenslet_response(cfg)
        og_var, og, nv_ph, nv_ron = sh_gain_table(cfg, sh, pupil,
                                                  np.fft.fftfreq(nf, pupil.pixel_m),
                                                  1.0 / (nf * pupil.pixel_m), gain)
        arrays.update(sh_spot=spot, sh_energy=energy, sh_gain=gain,
                      sh_pixel_rad=sh.pixel_scale_rad, sh_k_cpm=axis, sh_kx=kx, sh_ky=ky,
                      sh_og_var_m2=og_var, sh_og=og, sh_nv_photon=nv_ph, sh_nv_ron=nv_ron)
    else:
        arrays.update(sh_spot=np.zeros((1, 1)), sh_energy=np.nan, sh_gain=np.nan,
                      sh_pixel_rad=np.nan, sh_k_cpm=np.array([-1.0, 1.0]),
                      sh_kx=np.zeros((2, 2), complex), sh_ky=np.zeros((2, 2), complex),
                      sh_og_var_m2=np.array([0.0, 1.0]), sh_og=np.ones(2),
                      sh_nv_photon=np.ones(2), sh_nv_ron=np.ones(2))
    if cfg.stage2.wfs == "pyramid":
        pyr, _ = _build_wfs(cfg, pupil, 2)
        t, probes, s2a, s2d = _pyramid_constants(pyr, pupil)
        og_var, og_high, og, og_f, og_f_cpm = pyramid_gain_table(cfg, pyr, pupil,
                                                 np.fft.fftfreq(nf, pupil.pixel_m),
                                                 1.0 / (nf * pupil.pixel_m))
        nl = pyramid_nonlinear_table(cfg, np.fft.fftfreq(nf, pupil.pixel_m),
                                     1.0 / (nf * pupil.pixel_m), cache_dir)
    else:
        nl = (np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([0.0, 1.0]),
              np.zeros((2, 2, 2)))
        t, probes, s2a, s2d = np.nan, np.array([0.0, 1.0]), np.zeros(2), np.zeros(2)
        og_var, og_high, og = np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.ones((2, 2))
        og_f, og_f_cpm = np.ones((2, 2, 1)), np.array([0.0])
    return Geometry(n_fft=nf, pixel_m=pupil.pixel_m,
                    freq_cpm=np.fft.fftfreq(nf, pupil.pixel_m), acorr=acorr,
                    n_valid=pupil.n_valid, half_width_px=cam.half_width_px,
                    radius_lambda_d=cam.radius_lambda_d,
                    lambda_over_d_mas=cam.lambda_over_d_mas, pyr_transmitted=t,
                    pyr_probe_cpm=probes, pyr_s2_axis=s2a, pyr_s2_diag=s2d,
                    pyr_og_var_rad2=og_var, pyr_og_high_rad2=og_high, pyr_og=og,
                    pyr_og_f=og_f, pyr_og_f_cpm=og_f_cpm,
                    pyr_nl_between_rad2=nl[0], pyr_nl_out_rad2=nl[1], pyr_nl_cpm=nl[2],
                    pyr_nl=nl[3], amplitude=a, key=setup_key(cfg), **arrays)


_MEMO: dict[str, Geometry] = {}


def geometry(cfg: SystemConfig, cache_dir=None, use_cache: bool = True) -> Geometry:
    """The cached :class:`Geometry` of ``cfg`` (memory, then ``analytic-<key>.npz`` in
    the cache folder, else built and saved)."""
    key = setup_key(cfg)
    if use_cache and key in _MEMO:
        return _MEMO[key]
    path = cache_root(cache_dir) / f"analytic-{key}.npz"
    names = [f for f in Geometry.__dataclass_fields__ if f != "key"]
    if use_cache and path.exists():
        with np.load(path, allow_pickle=False) as z:
            vals = {n: z[n] for n in names}
        scal = {n: (int(vals[n]) if n in ("n_fft", "n_valid", "half_width_px")
                    else float(vals[n])) for n in names if vals[n].ndim == 0}
        geo = Geometry(**{**vals, **scal}, key=key)
    else:
        geo = build_geometry(cfg, cache_dir)
        if use_cache:
            arrays = {n: np.asarray(getattr(geo, n)) for n in names}
            with contextlib.suppress(OSError):     # a cache that cannot be written: rebuild
                path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write(path, lambda fh: np.savez(fh, **arrays))
    if use_cache:
        _MEMO[key] = geo
    return geo
