"""Diffractive Shack-Hartmann WFS and detector noise, checked against theory.

Independent references used here (none calls the sensor's MFT path):
- the analytic square-lenslet spot sinc^2(a d / lambda), integrated over each detector
  pixel with scipy.integrate.quad;
- a brute-force Fraunhofer integral of a partially illuminated subaperture, with the
  pupil pixels subdivided 8x8, a continuous tilt and 8x8 midpoint samples per detector
  pixel (direct sums, no sinc envelope, no quadrature nodes);
- the linearised CoG noise variances (Rousset 1999; Thomas et al. 2006), evaluated on
  the sensor's own noise-free spots, against Monte-Carlo frames.
"""

import itertools

import numpy as np
import pytest
from scipy import integrate

from caosweep.optics.detector import add_detector_noise
from caosweep.optics.pupil import make_pupil, pixel_coordinates
from caosweep.optics.shack_hartmann import (
    bin_intensity_numpy,
    expected_flux_cog,
    make_shack_hartmann,
    upsample_opd,
    window_sums_numba,
)

D_M, OBS_M, NPUP, NSUB, LAM_M = 8.0, 1.16, 216, 36, 790e-9


@pytest.fixture(scope="module")
def pupil():
    return make_pupil(D_M, OBS_M, NPUP)


@pytest.fixture(scope="module")
def sh(pupil):
    return make_shack_hartmann(pupil, NSUB, LAM_M)


@pytest.fixture(scope="module")
def xy(pupil):
    return pixel_coordinates(pupil.n, pupil.pixel_m)


def _full(sh):
    return sh.illumination[sh.valid] >= 1.0 - 1e-12


# ---- analytic references ------------------------------------------------------------

def _sinc2_pixel_energies(shift_px, p=6, nyquist=2.0):
    """1-D energies of sinc^2 (x in lambda/d, total energy 1) in p pixels of width
    1/nyquist centred on the axis, for a spot shifted by shift_px pixels."""
    w = 1.0 / nyquist
    edges = (np.arange(p + 1) - p / 2.0) * w
    s = shift_px * w
    return np.array([integrate.quad(lambda x: np.sinc(x - s) ** 2, a, b,
                                    epsabs=1e-14, epsrel=1e-12)[0]
                     for a, b in itertools.pairwise(edges)])


def _analytic_cog_px(shift_px, p=6, nyquist=2.0):
    """CoG [px] of the separable analytic spot in a p x p window (the y factor cancels)."""
    e = _sinc2_pixel_energies(shift_px, p, nyquist)
    x = np.arange(p) - (p - 1) / 2.0
    return float((e * x).sum() / e.sum())


def _brute_force_cog_px(mask_block, shift_px, p=6, nyquist=2.0, f=8, g=8):
    """x CoG [px] of a subaperture (mask_block: its (N, N) pupil pixels) for a tilt
    shifting the spot by shift_px pixels: direct Fraunhofer sum over f x f sub-samples of
    each pupil pixel, intensity at g x g midpoints of each detector pixel.  Lengths in
    units of the subaperture side d, angles in lambda/d."""
    n = mask_block.shape[0]
    amp = np.kron(mask_block.astype(float), np.ones((f, f)))
    xs = (np.arange(n * f) + 0.5) / (n * f) - 0.5
    w = 1.0 / nyquist
    a = ((np.arange(p * g) + 0.5) / g - p / 2.0) * w
    tilt = shift_px * w                       # spot shift in lambda/d = tilt / (lambda/d)
    field = amp * np.exp(2j * np.pi * tilt * xs)[None, :]
    k = np.exp(-2j * np.pi * np.outer(a, xs))
    u = k @ field @ k.T
    inten = (np.abs(u) ** 2).reshape(p, g, p, g).sum(axis=(1, 3))
    x = np.arange(p) - (p - 1) / 2.0
    return float((inten.sum(axis=0) * x).sum() / inten.sum())


# ---- geometry -----------------------------------------------------------------------

def test_valid_subapertures_count_and_symmetry(sh, pupil):
    # pi/4 * 36^2 * (1 - 0.145^2) = 996.4 subapertures' worth of area.
    expected = np.pi / 4 * NSUB ** 2 * (1 - (OBS_M / D_M) ** 2)
    assert abs(sh.n_valid - expected) < 0.03 * expected
    assert sh.n_meas == 2 * sh.n_valid
    v = sh.valid
    assert np.array_equal(v, v[::-1]) and np.array_equal(v, v[:, ::-1])
    assert np.array_equal(v, v.T)
    assert not v[NSUB // 2, NSUB // 2]           # the central obstruction
    # illumination fractions account for every illuminated pupil pixel
    assert sh.illumination.sum() * (NPUP // NSUB) ** 2 == pytest.approx(pupil.n_valid)
    assert np.all(sh.illumination[v] >= 0.5) and np.all(sh.illumination[~v] < 0.5)


def test_sampling_and_units(sh):
    assert sh.subap_m == pytest.approx(D_M / NSUB)
    assert sh.pixel_scale_rad == pytest.approx(LAM_M / (2.0 * D_M / NSUB))
    assert sh.wavelength_m == LAM_M
    assert sh.tilt_to_pixels(sh.pixel_scale_rad) == pytest.approx(1.0)


# ---- spots --------------------------------------------------------------------------

def test_flat_spot_is_the_pixel_integrated_sinc2(sh, pupil):
    """A flat, fully illuminated subaperture gives the analytic square-lenslet spot,
    integrated over the pixels, centred on the corner of the 4 central pixels."""
    spots = sh.spots(np.zeros((pupil.n, pupil.n)))
    e = _sinc2_pixel_energies(0.0)
    expected = np.broadcast_to(np.outer(e, e), (int(_full(sh).sum()), 6, 6))
    full = spots[_full(sh)]
    # 2-point Gauss-Legendre per pixel: 0.2 % on the 4 central pixels, 0.2 % of the
    # peak everywhere (up to 4 % relative in the faint corner pixels near sinc zeros).
    np.testing.assert_allclose(full[:, 2:4, 2:4], expected[:, 2:4, 2:4], rtol=2e-3)
    np.testing.assert_allclose(full, expected, rtol=0, atol=2e-3 * expected.max())
    assert full[0].sum() == pytest.approx(e.sum() ** 2, rel=1e-3)   # 0.867 in 3 lambda/d


def test_energy_of_each_subaperture_is_its_illumination():
    """With a wide field (40 lambda/d) nearly all the light of every valid subaperture is
    collected: sum(spot) = illumination x (1 - analytic sinc^2 leakage)."""
    pup = make_pupil(D_M, OBS_M, 24)
    s = make_shack_hartmann(pup, 4, LAM_M, px_per_subap=40, nyquist=1.0, subpixels=3)
    total = s.spots(np.zeros((24, 24))).sum(axis=(1, 2))
    inside_1d = integrate.quad(lambda x: np.sinc(x) ** 2, -20, 20, limit=400)[0]
    ratio = total / s.illumination[s.valid]
    assert np.all(ratio <= 1.0 + 1e-9)
    np.testing.assert_allclose(ratio, inside_1d ** 2, rtol=0.01)


@pytest.mark.parametrize("p", [2, 3, 6, 7, 8, 10])
def test_window_sums_equal_numpys_and_the_expected_flux_cog_its_formula(rng, p):
    frame = rng.poisson(7.0, size=(300, p, p)) + rng.normal(size=(300, p, p))
    coord = np.arange(p) - (p - 1) / 2
    if p < 8:                                        # numpy sums these in order
        cols, rows = window_sums_numba(frame)
        assert np.array_equal(cols, frame.sum(axis=1))
        assert np.array_equal(rows, frame.sum(axis=2))
    expected = rng.uniform(-1.0, 300.0, size=300)
    got = expected_flux_cog(frame, coord, expected)
    ok = expected > 0
    ref_x = np.where(ok, (frame.sum(axis=1) @ coord) / np.where(ok, expected, 1.0), 0.0)
    ref_y = np.where(ok, (frame.sum(axis=2) @ coord) / np.where(ok, expected, 1.0), 0.0)
    assert np.array_equal(got, np.stack([ref_x, ref_y, expected]))


def test_bin_intensity_reference_sums_blocks():
    z = np.arange(2 * 4 * 4, dtype=float).reshape(2, 4, 4) * (1 + 1j)
    out = bin_intensity_numpy(z, 2)
    assert out.shape == (2, 2, 2)
    assert out[1, 0, 1] == pytest.approx(2 * (18 ** 2 + 19 ** 2 + 22 ** 2 + 23 ** 2))


def test_upsample_opd_is_exact_for_a_tilt(xy, pupil):
    x, y = xy
    opd = 3e-7 * x - 2e-7 * y + 1e-8
    xf, yf = pixel_coordinates(2 * pupil.n, pupil.pixel_m / 2)
    np.testing.assert_allclose(upsample_opd(opd, 2), 3e-7 * xf - 2e-7 * yf + 1e-8,
                               rtol=0, atol=1e-20)
    np.testing.assert_array_equal(upsample_opd(opd, 1), opd)


# ---- slopes -------------------------------------------------------------------------

def test_flat_and_piston_give_zero_slopes(sh, pupil):
    flat = np.zeros((pupil.n, pupil.n))
    assert np.abs(sh.reference_slopes).max() < 1e-12     # symmetric spot, centred window
    assert np.abs(sh.measure(flat[sh.pupil_mask], 1000.0)).max() < 1e-12
    piston = flat + 0.37 * LAM_M
    assert np.abs(sh.measure(piston[sh.pupil_mask], 1000.0)).max() < 1e-12


@pytest.mark.parametrize("axis", ["x", "y"])
def test_tilt_gives_the_truncated_sinc2_cog_gain(sh, xy, axis):
    """Pure tilt theta: every fully illuminated subaperture measures
    theta / pixel_scale x (CoG gain of the truncated analytic spot).  With the pupil
    pixels as they are (6 per subaperture, staircase phase) the gain is ~3 % low; we
    allow 4.5 %.  Cross-slopes vanish there."""
    shift = 0.2
    theta = shift * sh.pixel_scale_rad
    x, y = xy
    s = sh.measure((theta * (x if axis == "x" else y))[sh.pupil_mask], 1000.0)
    nv = sh.n_valid
    along, across = (s[:nv], s[nv:]) if axis == "x" else (s[nv:], s[:nv])
    full = _full(sh)
    expected = _analytic_cog_px(shift)            # = shift x gain, gain ~0.856 here
    assert np.ptp(along[full]) < 1e-9 * expected  # identical in every full subaperture
    assert along[full][0] == pytest.approx(expected, rel=0.045)
    assert np.abs(across[full]).max() < 1e-12


def test_tilt_gain_converges_to_theory_with_pupil_upsampling(pupil, xy):
    """Interpolating the OPD inside the lenslets (u = 2, 3) removes the staircase error:
    the gain approaches the analytic one (within 1 % and 0.4 %), monotonically."""
    shift = 0.2
    expected = _analytic_cog_px(shift)
    errs = []
    for u in (1, 2, 3):
        s = make_shack_hartmann(pupil, NSUB, LAM_M, pupil_upsampling=u)
        # the grid map (frame, not measure): the upsampled lenslets interpolate the
        # continuous tilt beyond the pupil edge
        sl = s.slopes(s.frame(shift * s.pixel_scale_rad * xy[0], 1.0), 1.0)[: s.n_valid]
        errs.append(abs(sl[_full(s)][0] / expected - 1))
    assert errs[0] > errs[1] > errs[2]
    assert errs[1] < 0.01 and errs[2] < 0.004


@pytest.mark.parametrize("nyquist", [1.0, 3.0])
def test_tilt_gain_at_other_samplings(pupil, xy, nyquist):
    """Under-sampled (1 px per lambda/d, 6 lambda/d field, 4 nodes per pixel) and
    over-sampled (3 px per lambda/d) spots: CoG of a 0.2 px tilt vs the analytic
    truncated sinc^2, within 7 % (u = 1) and 2 % (u = 2)."""
    shift = 0.2
    expected = _analytic_cog_px(shift, 6, nyquist)
    for u, tol in ((1, 0.07), (2, 0.02)):
        s = make_shack_hartmann(pupil, NSUB, LAM_M, nyquist=nyquist, pupil_upsampling=u)
        assert s.pixel_scale_rad == pytest.approx(LAM_M / (nyquist * s.subap_m))
        # the grid map (frame, not measure): the upsampled lenslets interpolate the
        # continuous tilt beyond the pupil edge
        sl = s.slopes(s.frame(shift * s.pixel_scale_rad * xy[0], 1.0), 1.0)[: s.n_valid]
        assert sl[_full(s)][0] == pytest.approx(expected, rel=tol)


def test_partially_illuminated_subapertures_match_brute_force(pupil, xy):
    """Partially illuminated valid subapertures against a brute-force Fraunhofer
    integral of the same pixelated aperture with a continuous tilt: within 7 % with
    the default sensor (measured 3-6 %: the staircase error grows with the spot width),
    2 % with u = 2 (measured 0.6-1.4 %).  Their gains differ from the full ones by up to
    ~15 %, so this is not implied by the full-subaperture test."""
    shift = 0.2
    n_ph = NPUP // NSUB
    for u, tol in ((1, 0.07), (2, 0.02)):
        s = make_shack_hartmann(pupil, NSUB, LAM_M, pupil_upsampling=u)
        # the grid map (frame, not measure): the upsampled lenslets interpolate the
        # continuous tilt beyond the pupil edge
        sl = s.slopes(s.frame(shift * s.pixel_scale_rad * xy[0], 1.0), 1.0)[: s.n_valid]
        iy, ix = np.nonzero(s.valid)
        part = np.nonzero(~_full(s))[0]
        assert len(part) > 20
        for k in part:
            block = pupil.mask[iy[k] * n_ph:(iy[k] + 1) * n_ph, ix[k] * n_ph:(ix[k] + 1) * n_ph]
            ref = _brute_force_cog_px(block, shift)
            assert sl[k] == pytest.approx(ref, rel=tol), (u, k, s.illumination[iy[k], ix[k]])


def test_slopes_are_linear_for_small_aberrations(sh, xy, rng):
    """Noise-free slopes: s(2a) = 2 s(a) and s(a + b) = s(a) + s(b) within 2 % (the CoG
    is linear to first order in the phase for small aberrations)."""
    x, y = xy

    def smooth_opd(seed_rng, rms_m):
        opd = np.zeros_like(x)
        for _ in range(12):
            kx, ky = seed_rng.uniform(-1.5, 1.5, size=2) * 2 * np.pi / D_M
            opd += np.cos(kx * x + ky * y + seed_rng.uniform(0, 2 * np.pi))
        return opd * rms_m / opd.std()

    a = smooth_opd(rng, 20e-9)
    b = smooth_opd(rng, 20e-9)
    sa, sb = sh.measure(a[sh.pupil_mask], 1.0), sh.measure(b[sh.pupil_mask], 1.0)
    assert 0.01 < np.abs(sa).max() < 0.3                  # a small but real signal [px]
    s2a = sh.measure((2 * a)[sh.pupil_mask], 1.0)
    assert np.linalg.norm(s2a - 2 * sa) < 0.02 * np.linalg.norm(2 * sa)
    sab = sh.measure((a + b)[sh.pupil_mask], 1.0)
    assert np.linalg.norm(sab - sa - sb) < 0.02 * np.linalg.norm(sa + sb)


def test_slopes_do_not_depend_on_flux_and_zero_flux_gives_zero(sh, pupil, xy):
    opd = 0.1 * sh.pixel_scale_rad * xy[0]
    opd = opd[sh.pupil_mask]
    np.testing.assert_allclose(sh.measure(opd, 10.0), sh.measure(opd, 1e5), rtol=1e-12,
                               atol=1e-14)
    z = sh.measure(opd, 0.0)
    assert np.all(np.isfinite(z)) and np.all(z == 0.0)
    neg = -np.ones((sh.n_valid, sh.px_per_subap, sh.px_per_subap))
    assert np.all(sh.slopes(neg) == 0.0)


def test_threshold_removes_a_uniform_background(pupil, xy):
    s0 = make_shack_hartmann(pupil, NSUB, LAM_M)
    st = make_shack_hartmann(pupil, NSUB, LAM_M, threshold_e=5.0)
    opd = 0.15 * s0.pixel_scale_rad * xy[1]
    frame = s0.frame(opd, 1000.0)
    np.testing.assert_allclose(st.slopes(frame + 5.0), s0.slopes(frame), atol=1e-12)
    assert np.abs(s0.slopes(frame + 5.0)).max() < np.abs(s0.slopes(frame)).max()
    with pytest.raises(ValueError):
        make_shack_hartmann(pupil, NSUB, LAM_M, threshold_e=-1.0)


def test_measure_is_slopes_of_frame_and_inputs_untouched(sh, pupil, rng):
    opd = rng.normal(size=(pupil.n, pupil.n)) * 30e-9
    keep = opd.copy()
    m1 = sh.measure(opd[sh.pupil_mask], 800.0, np.random.default_rng(5), ron_e=0.5)
    m2 = sh.slopes(sh.frame(opd, 800.0, np.random.default_rng(5), ron_e=0.5))
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(opd, keep)
    np.testing.assert_array_equal(sh.frame(opd, 800.0), 800.0 * sh.spots(opd))
    with pytest.raises(ValueError):
        sh.spots(np.zeros((10, 10)))


# ---- noise --------------------------------------------------------------------------

def _expected_cog_variance(sh, photons, ron_e):
    """Linearised CoG variances [px^2] per measurement (Rousset 1999; Thomas et al. 2006):
    var_x = [sum_ij lam_ij (x_j - cx)^2 + ron^2 sum_ij (x_j - cx)^2] / N^2, N = sum lam,
    from the noise-free spots lam = photons x spots."""
    lam = photons * sh.spots(np.zeros((NPUP, NPUP)))
    n = lam.sum(axis=(1, 2))
    c = sh._coord_px
    cx = (lam.sum(axis=1) * c).sum(axis=1) / n
    cy = (lam.sum(axis=2) * c).sum(axis=1) / n
    dx2 = (c[None, :] - cx[:, None]) ** 2          # (nv, p)
    dy2 = (c[None, :] - cy[:, None]) ** 2
    p = sh.px_per_subap
    vx = ((lam.sum(axis=1) * dx2).sum(axis=1) + ron_e ** 2 * p * dx2.sum(axis=1)) / n ** 2
    vy = ((lam.sum(axis=2) * dy2).sum(axis=1) + ron_e ** 2 * p * dy2.sum(axis=1)) / n ** 2
    return np.concatenate([vx, vy])


@pytest.mark.parametrize("photons,ron_e", [(2000.0, 0.0), (2000.0, 5.0)])
def test_centroid_noise_variance_matches_theory(sh, photons, ron_e):
    """Monte-Carlo CoG variance of a flat wavefront vs the photon (+ read-out) noise
    formula, pooled over all valid subapertures: var(s / sigma_theory) = 1 within
    5 statistical standard deviations plus 1 % for the linearisation."""
    rng = np.random.default_rng(2024)
    n_frames = 150
    sig = np.sqrt(_expected_cog_variance(sh, photons, ron_e))
    flat = np.zeros(int(sh.pupil_mask.sum()))
    z = np.array([sh.measure(flat, photons, rng, ron_e) / sig
                  for _ in range(n_frames)])
    n_samples = z.size
    ratio = np.mean(z ** 2)
    tol = 5 * np.sqrt(2.0 / n_samples) + 0.01
    assert abs(ratio - 1.0) < tol, (ratio, tol)
    assert abs(z.mean()) < 5 / np.sqrt(n_samples)          # unbiased
    if ron_e > 0:                                          # read noise dominates here
        assert _expected_cog_variance(sh, photons, ron_e).mean() > \
            2 * _expected_cog_variance(sh, photons, 0.0).mean()


def test_detector_noise_statistics():
    rng = np.random.default_rng(7)
    lam = np.full((400, 500), 7.5)
    keep = lam.copy()
    out = add_detector_noise(lam, 2.0, rng)
    np.testing.assert_array_equal(lam, keep)
    assert out.dtype == np.float64 and out.shape == lam.shape
    n = lam.size
    assert abs(out.mean() - 7.5) < 5 * np.sqrt((7.5 + 4.0) / n)
    assert abs(out.var() / (7.5 + 4.0) - 1) < 5 * np.sqrt(2.0 / n)
    pois = add_detector_noise(lam, 0.0, rng)
    assert np.all(pois == np.round(pois)) and abs(pois.var() / 7.5 - 1) < 5 * np.sqrt(2.0 / n)
    same = add_detector_noise(lam, 2.0, None)
    assert same is not lam and np.array_equal(same, lam) and same.dtype == np.float64
    with pytest.raises(ValueError):
        add_detector_noise(lam, -1.0, rng)


# ---- the slope gain at low flux (issue 16) -------------------------------------------

def _gain_vs_flux(sh, photons, rng, n_frames, ron_e=0.5, shift_px=0.25):
    """Mean slope response to a +-shift_px tilt over noisy frames / the noise-free one,
    x slopes of the fully illuminated subapertures."""
    pupil_n = sh._n_pupil
    x = (np.arange(pupil_n) - (pupil_n - 1) / 2) * (sh.subap_m * sh.n_subap / pupil_n)
    spots = {s: sh.spots(np.broadcast_to(s * shift_px * sh.pixel_scale_rad * x[None, :],
                                         (pupil_n, pupil_n)).copy()) for s in (1, -1)}
    keep = np.flatnonzero(_full(sh))
    d0 = (sh.slopes(photons * spots[1], photons)
          - sh.slopes(photons * spots[-1], photons))[keep].mean()
    acc = 0.0
    for _ in range(n_frames):
        for s in (1, -1):
            acc += s * sh.slopes(add_detector_noise(photons * spots[s], ron_e, rng),
                                 photons)[keep].mean()
    return acc / n_frames / d0


def test_expected_flux_centroid_gain_holds_at_low_flux():
    # 12x12 SH on a 72 px pupil (same 6 px per subaperture as the default); fluxes of the
    # default grey 80/20 stage 1 at I = 3 (1674 e-/subaperture/frame) and I = 10 (2.65)
    pupil = make_pupil(D_M, OBS_M, 72)
    rng = np.random.default_rng(7)
    ef = make_shack_hartmann(pupil, 12, LAM_M, expected_flux=True)
    bright = _gain_vs_flux(ef, 1674.0, rng, 20)
    faint = _gain_vs_flux(ef, 2.65, rng, 1500)       # statistical error ~2 %
    assert bright == pytest.approx(1.0, abs=0.02)
    assert faint == pytest.approx(bright, rel=0.10)
    # the clipped CoG (threshold 0) loses most of its gain there: the positive pedestal
    # of clipped read noise (~0.2 e- per pixel, 7 e- per window) dominates 2.65 e-
    clip = make_shack_hartmann(pupil, 12, LAM_M, threshold_e=0.0)
    assert _gain_vs_flux(clip, 2.65, rng, 300) < 0.4


def test_expected_flux_centroid_is_the_linear_moment(pupil, rng):
    ef = make_shack_hartmann(pupil, NSUB, LAM_M, expected_flux=True)
    cog = make_shack_hartmann(pupil, NSUB, LAM_M)
    frame = ef.frame(np.zeros((pupil.n, pupil.n)), 50.0, rng, ron_e=0.5)
    coord = ef._coord_px
    exp_e = 50.0 * ef.expected_flux
    assert np.allclose(ef.expected_flux, cog.spots(np.zeros((pupil.n, pupil.n)))
                       .sum(axis=(1, 2)))
    want_x = (frame * coord[None, None, :]).sum(axis=(1, 2)) / exp_e
    want_y = (frame * coord[None, :, None]).sum(axis=(1, 2)) / exp_e
    np.testing.assert_allclose(ef.centroids(frame, 50.0), np.concatenate([want_x, want_y]),
                               rtol=1e-12, atol=1e-14)
    # noise-free, the two centroids agree for a flat wavefront and to first order in tilt
    flat = ef.spots(np.zeros((pupil.n, pupil.n)))
    np.testing.assert_allclose(ef.slopes(flat, 1.0), cog.slopes(flat), atol=1e-12)
    with pytest.raises(ValueError):
        ef.slopes(frame)                         # the flux is needed
