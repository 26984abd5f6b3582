"""Science camera against diffraction theory: nulling of a flat wavefront by the perfect
coronagraph, the obstructed Airy pattern, sine-ripple speckles, Strehl ~ exp(-sigma^2),
Parseval, the contrast estimator and the fast path against its float64 reference."""

import numpy as np
import pytest
from scipy.special import j1

from caosweep.optics.pupil import make_pupil, pixel_coordinates
from caosweep.optics.science import (
    ANNULI_LAMBDA_D,
    annulus_mask,
    contrast_curve,
    make_science_camera,
    separation_lambda_d,
    separation_mas,
)

D_M, DOBS_M, N_PX, LAM_M = 8.0, 1.16, 216, 760e-9


@pytest.fixture(scope="module")
def pupil():
    return make_pupil(D_M, DOBS_M, N_PX)


@pytest.fixture(scope="module")
def cam(pupil):
    return make_science_camera(pupil, LAM_M, sampling_px_per_lambda_d=2.0, field_lambda_d=20.0)


def smooth_screen(rng, n, rms, mask):
    """Random phase with a -11/3 power spectrum (Kolmogorov-like), ``rms`` on the pupil."""
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n)))
    f[0, 0] = np.inf
    s = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * f ** (-11 / 6)))
    s -= s[mask].mean()
    return s / s[mask].std() * rms


def test_geometry(cam, pupil):
    assert cam.n_fft == 432 and cam.px_per_lambda_d == pytest.approx(2.0)
    assert cam.shape == (81, 81) and cam.center == (40, 40)
    r = cam.radius_lambda_d
    assert r[cam.center] == 0 and r[40, 42] == pytest.approx(1.0) and r[40, 0] == 20.0
    assert cam.lambda_over_d_mas == pytest.approx(LAM_M / D_M * 206264806.2, rel=1e-9)
    assert cam.peak == pytest.approx(pupil.n_valid ** 2, rel=1e-12)
    c = make_science_camera(pupil, LAM_M, sampling_px_per_lambda_d=2.5, field_lambda_d=10)
    assert c.n_fft == 540 and c.px_per_lambda_d == pytest.approx(2.5) and c.shape == (51, 51)


def test_flat_wavefront_is_nulled_and_psf_peak_is_one(cam, pupil):
    flat = np.zeros((N_PX, N_PX))
    psf, coro = cam.images(flat)
    assert psf.dtype == np.float64 and psf.shape == cam.shape
    assert psf.max() == pytest.approx(1.0, abs=1e-12)
    assert np.unravel_index(psf.argmax(), psf.shape) == cam.center
    assert coro.max() < 1e-20
    # A piston (and garbage outside the pupil) is also removed exactly.
    piston = np.full((N_PX, N_PX), 123e-9)
    piston[~pupil.mask] = 1.0
    psf2, coro2 = cam.images(piston)
    assert np.allclose(psf2, psf, atol=1e-12) and coro2.max() < 1e-20
    rpsf, rcoro = cam.reference_images(piston)
    assert rpsf.max() == pytest.approx(1.0, abs=1e-12) and rcoro.max() < 1e-20
    assert piston[0, 0] == 1.0 and piston[108, 60] == 123e-9      # input untouched


def obstructed_airy(r_lambda_d, eps):
    """Intensity of an annular aperture, normalised to 1 on axis (Born & Wolf 8.5.2;
    Mahajan 1986): [2J1(x)/x - eps^2 2J1(eps x)/(eps x)]^2 / (1 - eps^2)^2, x = pi r."""
    x = np.pi * np.asarray(r_lambda_d, dtype=float)
    # eps^2 2J1(eps x)/(eps x) written as 2 eps J1(eps x)/x (finite for eps = 0)
    return ((2 * j1(x) / x - 2 * eps * j1(eps * x) / x) / (1 - eps ** 2)) ** 2


def test_psf_of_flat_wavefront_is_the_obstructed_airy_pattern(cam):
    psf, _ = cam.images(np.zeros((N_PX, N_PX)))
    h, s = cam.half_width_px, cam.px_per_lambda_d
    eps = DOBS_M / D_M
    for k in range(1, 9):                       # 0.5 .. 4 lambda/D along x, y and diagonal
        for (iy, ix), r in (((h, h + k), k / s), ((h + k, h), k / s),
                            ((h + k, h + k), np.hypot(k, k) / s)):
            theory = obstructed_airy(r, eps)
            assert psf[iy, ix] == pytest.approx(theory, rel=0.03, abs=2e-5), (r, iy, ix)
    # The central obstruction matters: the first ring of an unobstructed disc differs.
    assert abs(psf[h, h + 3] - obstructed_airy(1.5, 0.0)) > 0.1 * obstructed_airy(1.5, 0.0)


@pytest.mark.parametrize("cycles", [7.5, 10.0, 15.0])
@pytest.mark.parametrize("a_rad", [0.02, 0.05])
def test_sine_ripple_gives_two_speckles_of_intensity_a_over_2_squared(cam, cycles, a_rad):
    # phi = a sin(2 pi f x / D): exp(i phi) ~ 1 + (a/2) e^{i theta} - (a/2) e^{-i theta},
    # two speckles at +-f lambda/D of intensity (a/2)^2 of the peak; the coronagraph
    # removes the coherent Airy, so in the coronagraphic image they are the brightest
    # features.
    x, _ = pixel_coordinates(N_PX, D_M / N_PX)
    opd = a_rad * LAM_M / (2 * np.pi) * np.sin(2 * np.pi * cycles * x / D_M)
    psf, coro = cam.images(opd)
    h, k = cam.half_width_px, round(cycles * cam.px_per_lambda_d)
    for ix in (h + k, h - k):
        assert coro[h, ix] == pytest.approx((a_rad / 2) ** 2, rel=0.03)
    assert coro.max() == pytest.approx(max(coro[h, h + k], coro[h, h - k]))
    assert coro[h + k, h] < 1e-3 * (a_rad / 2) ** 2        # nothing along y
    # Strehl of a sinusoid: 1 - var(phi) = 1 - a^2 / 2.
    assert psf[h, h] == pytest.approx(1 - a_rad ** 2 / 2, abs=0.1 * a_rad ** 2)


@pytest.mark.parametrize("sigma_rad", [0.2, 0.5])
def test_strehl_of_white_gaussian_phase_is_exp_minus_sigma2(cam, pupil, rng, sigma_rad):
    # For a Gaussian phase, |<exp(i phi)>|^2 = exp(-sigma^2) (the characteristic function);
    # the finite number of pupil pixels (3.6e4) leaves a ~0.5 % fluctuation.
    phase = rng.standard_normal((N_PX, N_PX)) * sigma_rad
    psf, _ = cam.images(phase * LAM_M / (2 * np.pi))
    assert psf[cam.center] == pytest.approx(np.exp(-sigma_rad ** 2), rel=0.02)


def test_strehl_of_smooth_phase_follows_marechal(cam, pupil, rng):
    phase = smooth_screen(rng, N_PX, 0.3, pupil.mask)
    psf, _ = cam.images(phase * LAM_M / (2 * np.pi))
    sigma2 = phase[pupil.mask].var()
    assert psf[cam.center] == pytest.approx(np.exp(-sigma2), abs=0.5 * sigma2 ** 2)


def test_parseval_energy_conservation_before_cropping(cam, pupil, rng):
    opd = smooth_screen(rng, N_PX, 40e-9, pupil.mask)
    psf, coro = cam.reference_images(opd, crop=False)
    assert psf.shape == (cam.n_fft, cam.n_fft)
    # sum |DFT(E)|^2 = n_fft^2 sum |E|^2 = n_fft^2 N_valid; the peak is N_valid^2.
    assert psf.sum() == pytest.approx(cam.n_fft ** 2 / pupil.n_valid, rel=1e-10)
    # The coronagraph removes the fraction |c|^2 of the energy (its coherent part).
    e = np.exp(2j * np.pi * opd[pupil.mask] / LAM_M)
    c2 = abs(e.mean()) ** 2
    assert coro.sum() / psf.sum() == pytest.approx(1 - c2, rel=1e-9)
    # The cropped reference images are the centre of the full ones, and agree with images().
    fpsf, fcoro = cam.images(opd)
    c0, h = cam.n_fft // 2, cam.half_width_px
    crop = (slice(c0 - h, c0 + h + 1),) * 2
    assert np.allclose(fpsf, psf[crop], atol=1e-7)
    assert np.allclose(fcoro, coro[crop], rtol=1e-3, atol=1e-9 * coro.max())


@pytest.mark.parametrize("rms_m", [20e-9, 80e-9])
def test_single_precision_fast_path_matches_float64_reference(cam, pupil, rng, rms_m):
    opd = smooth_screen(rng, N_PX, rms_m, pupil.mask)
    psf, coro = cam.images(opd)
    rpsf, rcoro = cam.reference_images(opd)
    assert np.abs(psf - rpsf).max() < 1e-7
    # coronagraphic error is relative to the coronagraphic field, not the PSF peak
    err = np.abs(coro - rcoro)
    assert np.all(err <= 1e-3 * rcoro + 1e-9 * rcoro.max())
    _, c_fast, _ = contrast_curve(coro, psf.max(), cam.radius_lambda_d)
    _, c_ref, _ = contrast_curve(rcoro, rpsf.max(), cam.radius_lambda_d)
    assert np.allclose(c_fast, c_ref, rtol=1e-4)


def test_images_rejects_wrong_shape(cam):
    with pytest.raises(ValueError):
        cam.images(np.zeros((N_PX, N_PX + 1)))


# ---- contrast analysis -------------------------------------------------------------------

def test_annulus_masks_cover_the_right_radii(cam):
    r = cam.radius_lambda_d
    masks = {}
    for name, (r_in, r_out) in ANNULI_LAMBDA_D.items():
        m = annulus_mask(r, r_in, r_out)
        assert r[m].min() >= r_in and r[m].max() < r_out
        outside = r[~m]
        assert not np.any((outside >= r_in) & (outside < r_out))
        area_px = np.pi * (r_out ** 2 - r_in ** 2) * cam.px_per_lambda_d ** 2
        assert m.sum() == pytest.approx(area_px, rel=0.05)
        masks[name] = m
    assert ANNULI_LAMBDA_D == {"A1": (2, 5), "A2": (5, 8), "A3": (12, 15)}
    assert not np.any(masks["A1"] & masks["A2"])
    with pytest.raises(ValueError):
        annulus_mask(r, 5, 2)


def test_contrast_curve_on_synthetic_image(cam, rng):
    r = cam.radius_lambda_d
    # Speckle-like image: mean 1e-4 (r/2)^-2 and std proportional to it.
    mean_map = 1e-4 * np.maximum(r, 0.5) ** -2
    img = mean_map * (1 + 0.3 * rng.standard_normal(r.shape))
    peak = 0.8
    sep, c_std, c_mean = contrast_curve(img, peak, r, width_lambda_d=0.5)
    assert sep[0] == 0.5 and np.allclose(np.diff(sep), 0.5) and sep[-1] <= 20.0
    for s, cs, cm in zip(sep, c_std, c_mean, strict=True):
        m = annulus_mask(r, s - 0.25, s + 0.25)
        assert cs == pytest.approx(img[m].std() / peak, rel=1e-10)
        assert cm == pytest.approx(img[m].mean() / peak, rel=1e-10)
    # Known annular std: a constant image has zero std and mean = value / peak.
    sep, c_std, c_mean = contrast_curve(np.full(r.shape, 3e-5), 1.0, r, 1.0, r_max_lambda_d=10)
    assert np.allclose(c_std, 0, atol=1e-12 * 3e-5) and np.allclose(c_mean, 3e-5)
    assert np.allclose(sep, np.arange(1, 10))      # outer edge of the last annulus <= 10
    # A +-s checkerboard of zero mean inside thin annuli: std -> s.
    checker = np.where((np.indices(r.shape).sum(axis=0) % 2) == 0, 1.0, -1.0) * 2e-6
    _, c_std, _ = contrast_curve(checker, 1.0, r, 1.0)
    assert np.allclose(c_std[2:], 2e-6, rtol=0.02)


def test_separation_helpers():
    assert separation_mas(1.0, 760e-9, 8.0) == pytest.approx(19.5951566, rel=1e-7)
    assert separation_lambda_d(40.0, 760e-9, 8.0) == pytest.approx(2.0413, rel=1e-4)
    arr = separation_mas(np.array([1.0, 2.0]), 760e-9, 8.0)
    assert arr.shape == (2,) and arr[1] == pytest.approx(2 * arr[0])
