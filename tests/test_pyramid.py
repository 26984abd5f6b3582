"""Unmodulated pyramid WFS (caosweep/optics/pyramid.py) against Fourier-optics theory."""

import itertools

import numpy as np
import pytest

from caosweep.optics.detector import add_detector_noise
from caosweep.optics.pupil import Pupil, make_pupil, pixel_coordinates
from caosweep.optics.pyramid import (
    _images_fft,
    _karatsuba_left,
    bin_images_numba,
    bin_images_numpy,
    bin_images_split_numba,
    checkerboard_blocks,
    hilbert_kernel,
    karatsuba_blocks,
    make_pyramid,
    pyramid_operators,
    slopes_numba,
    slopes_numpy,
)

LAM = 790e-9
D = 8.0


@pytest.fixture(scope="module")
def pup():
    return make_pupil(D, 1.16, 216)


@pytest.fixture(scope="module")
def pyr(pup):
    return make_pyramid(pup, 18, LAM)


def _xy(n):
    """Pupil coordinates in units of D."""
    return pixel_coordinates(n, 1.0 / n)


def _modes(pupil):
    """Zero-mean, unit-RMS (over the pupil) test modes: tilts, Zernike-like low orders
    and Fourier modes."""
    x, y = _xy(pupil.n)
    r = np.hypot(x, y) / 0.5
    th = np.arctan2(y, x)
    raw = {
        "tilt_x": x, "tilt_y": y,
        "defocus": 2 * r ** 2 - 1,
        "astig": r ** 2 * np.cos(2 * th),
        "coma": (3 * r ** 3 - 2 * r) * np.cos(th),
        "fourier_3_2": np.cos(2 * np.pi * (3 * x + 2 * y) + 0.4),
        "fourier_8_0": np.sin(2 * np.pi * 8 * x),
    }
    out = {}
    for k, v in raw.items():
        v = v - v[pupil.mask].mean()
        out[k] = v / v[pupil.mask].std()
    return out


def _nm_for_rad(rad):
    return rad * LAM / (2 * np.pi)


# ---- the operators: FFT model, its continuous limit, knife-edge theory ---------------

def test_finite_fft_operators_converge_to_closed_form_limit():
    n, c = 48, 48
    exact = pyramid_operators(n, c, None)
    errs = []
    for m in (4 * c, 8 * c, 16 * c, 32 * c):
        rp, rm = pyramid_operators(n, c, m)          # raises if Re(2C) != I
        errs.append(max(np.abs(rp - exact[0]).max(), np.abs(rm - exact[1]).max()))
    assert errs[-1] < 1e-3 * np.abs(exact[0]).max()
    assert all(b < a for a, b in itertools.pairwise(errs))
    # mirror symmetry of the two facets: R_- = J R_+ J (J = exchange matrix)
    assert np.allclose(exact[1], exact[0][::-1, ::-1], rtol=0, atol=1e-15)


def test_hilbert_kernel_is_the_ideal_discrete_hilbert_transformer():
    # frequency response -i sign(w) (Oppenheim & Schafer 12.2): H[sin] = -cos and
    # H[cos] = sin for a sampled sinusoid, y(x) = sum_d h(d) f(x - d)
    d = np.arange(-20000, 20001)
    h = hilbert_kernel(d)
    assert h[20000] == 0 and np.allclose(h[20001:20006:2], 2 / (np.pi * np.array([1, 3, 5])))
    assert not h[20002::2].any()
    for w in (2 * np.pi * 0.05, 2 * np.pi * 0.3):
        for x0 in (0.0, 0.7):
            assert np.sum(h * np.sin(w * (x0 - d))) == pytest.approx(-np.cos(w * x0), abs=1e-3)
            assert np.sum(h * np.cos(w * (x0 - d))) == pytest.approx(np.sin(w * x0), abs=1e-3)


def test_square_pupil_images_match_continuous_knife_edge_theory():
    """Foucault knife-edge on a perfect wavefront (Hilbert transform of a top hat,
    Bracewell ch. 12): in 1-D each facet's field is (1 +- i h(x)) / 2 with
    h(x) = ln|(x + a) / (x - a)| / pi, minus the halo of the other image at 2c; the 2-D
    pyramid is separable, so each image of a square pupil is u_sy(y) u_sx(x)."""
    L, p = 96, 8
    sq = Pupil(mask=np.ones((L, L), bool), diameter_m=1.0, obstruction_m=0.0, pixel_m=1 / L)
    py = make_pyramid(sq, L // p, LAM, gap_px=L)
    c, a = py.shift_px, L / 2
    xf = (np.arange(L * 50) + 0.5) / 50 - a                    # fine sub-sampling

    def h(x):
        return np.log(np.abs((x + a) / (x - a))) / np.pi

    u = {+1: (1 + (h(xf) - h(xf + 2 * c)) ** 2) / 4,
         -1: (1 + (h(xf) - h(xf - 2 * c)) ** 2) / 4}
    ub = {s: v.reshape(L // p, -1).mean(axis=1) for s, v in u.items()}
    ims = py.images(np.zeros((L, L)))
    for k, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        theory = np.outer(ub[sy], ub[sx])
        assert np.allclose(ims[k], theory, rtol=1e-2), k
    # (1 + h^2) / 4 >= 1/4 per axis: every pixel keeps at least the Foucault 1/16 of the
    # pupil intensity, reached where h - h(x + 2c) = 0 (near the centre)
    assert ims.min() > 1 / 16 * (1 - 1e-3) and ims.min() < 1 / 16 * 1.05


# ---- fast path == references -----------------------------------------------------

def _aberrated(n, rng, rms_rad=1.0):
    x, y = _xy(n)
    opd = (np.cos(2 * np.pi * (3 * x + 1 * y)) + 0.7 * np.sin(2 * np.pi * 7 * y)
           + 0.5 * x * y * 10 + 0.3 * rng.standard_normal((n, n)))
    return _nm_for_rad(rms_rad) * opd / opd.std()


@pytest.mark.parametrize("fft_px", [None, 480, 1000])
def test_fast_images_equal_literal_fft_model(pup, rng, fft_px):
    py = make_pyramid(pup, 18, LAM, fft_px=fft_px)
    opd = _aberrated(pup.n, rng)
    fast, ref = py.images(opd), py.images_reference(opd)
    assert np.abs(fast - ref).max() < 2e-6 * ref.max()
    # float32 arithmetic: signal error negligible against the signal itself
    s_fast, s_ref = py.signal(fast), py.signal(ref)
    assert np.abs(s_fast - s_ref).max() < 1e-5 * np.abs(s_ref).max()


def test_checkerboard_path_equals_dense_products(pup, pyr, rng):
    # the closed-form operators vanish at even lags, so the products can run on the even /
    # odd pixels with half the inner length; images() always takes that path for them
    # (at 216 px with the Karatsuba split of its products, tested below).
    # It sums the dense products' nonzero terms in the same order: their bits where the
    # BLAS accumulates in order, float32 rounding (measured <= 2e-7 of the peak) where it
    # groups the sums otherwise; both within 2e-6 of the complex128 reference
    assert checkerboard_blocks(*pyramid_operators(216, 120, None)) is not None
    assert checkerboard_blocks(*pyramid_operators(216, 120, 480)) is None
    py480 = make_pyramid(pup, 18, LAM, fft_px=480)
    assert py480._split is None and not py480.checkerboard
    assert pyr.checkerboard
    for rms in (0.1, 1.0, 3.0):
        opd = _aberrated(pup.n, rng, rms)
        split, dense = pyr._images_split(opd, karatsuba=False), pyr._images_dense(opd)
        assert np.abs(split - dense).max() <= 1e-6 * dense.max()
        ref = pyr.images_reference(opd)
        assert np.abs(split - ref).max() < 2e-6 * ref.max()
        s_split, s_dense, s_ref = (pyr.signal(i) for i in (split, dense, ref))
        assert np.abs(s_split - s_dense).max() < 1e-5 * np.abs(s_ref).max()
    # odd pupil sizes: unequal numbers of even and odd pixels
    p15 = make_pupil(D, 1.16, 15)
    py15 = make_pyramid(p15, 5, LAM, gap_px=5)
    opd = _aberrated(15, rng)
    split = py15._images_split(opd)
    assert np.abs(split - py15._images_dense(opd)).max() <= 1e-6 * split.max()
    assert np.abs(split - py15.images_reference(opd)).max() < 2e-6 * split.max()


def _toeplitz(col, row):
    n = col.size
    d = np.arange(n)[:, None] - np.arange(n)[None, :]
    return np.where(d >= 0, col[np.abs(d)], row[np.abs(d)])


def test_karatsuba_split_equals_the_plain_products(rng):
    # [M+; M-] Y by three half-size products: in float64 the plain product to rounding,
    # and None for blocks that are not Toeplitz or of odd size
    h2, m = 20, 33
    mp = _toeplitz(rng.standard_normal(h2), np.r_[0.0, rng.standard_normal(h2 - 1)])
    mm = _toeplitz(rng.standard_normal(h2), np.r_[0.0, rng.standard_normal(h2 - 1)])
    stack = np.vstack([mp, mm])
    kb = karatsuba_blocks(stack, np.float64)
    y = rng.standard_normal((h2, m))
    h = h2 // 2
    left = np.empty((2 * h2, m))
    _karatsuba_left(kb, y, left, np.empty((h, m)), *(np.empty((h2, m)) for _ in range(3)))
    assert np.abs(left - stack @ y).max() < 1e-13 * np.abs(stack @ y).max()
    bad = stack.copy()
    bad[3, 5] += 1.0
    assert karatsuba_blocks(bad, np.float64) is None
    assert karatsuba_blocks(np.vstack([mp[:-1, :-1], mm[:-1, :-1]]), np.float64) is None


def test_karatsuba_path_float32_accuracy_is_stated(pup, pyr, rng):
    # the default 216 px pupil runs its second products by the Karatsuba split (3/4 of
    # their multiply-adds); its float32 images differ from the plain checkerboard
    # products' at rounding (measured <= 9.4e-8 of the peak, <= 1.3e-7 from float64 like
    # the plain ones; the signals <= 6.7e-6 of the largest float64 signal, plain 3.4e-6):
    # tested within 1e-6 and 1e-5.  Small pupils (the fast path's 108 px, 72 px) keep the
    # plain products (slower there)
    assert pyr.karatsuba
    assert not make_pyramid(pup, 18, LAM, karatsuba=False).karatsuba
    assert not make_pyramid(make_pupil(D, 1.16, 108), 18, LAM).karatsuba
    py64 = make_pyramid(pup, 18, LAM, precision="float64")
    for rms in (0.1, 1.0, 3.0):
        opd = _aberrated(pup.n, rng, rms)
        kara, plain, i64 = pyr._images_split(opd), pyr._images_split(opd, False), py64.images(opd)
        assert np.array_equal(pyr.images(opd), kara)
        assert np.abs(kara - plain).max() <= 1e-6 * i64.max()
        assert np.abs(kara - i64).max() <= 1e-6 * i64.max()
        s64 = py64.signal(i64)
        assert np.abs(pyr.signal(kara) - s64).max() < 1e-5 * np.abs(s64).max()


def test_float64_precision_equals_reference_and_float32_error_is_stated(pup, pyr, rng):
    # float64: the closed-form reference to rounding; float32 (default): the signals of a
    # typical residual within 1e-5 of the largest float64 signal (measured ~5e-7)
    py64 = make_pyramid(pup, 18, LAM, precision="float64")
    assert py64.precision == "float64" and pyr.precision == "float32"
    for rms in (0.3, 1.0):
        opd = _aberrated(pup.n, rng, rms)
        ref = py64.images_reference(opd)
        i64, i32 = py64.images(opd), pyr.images(opd)
        assert np.abs(i64 - ref).max() < 1e-12 * ref.max()
        s64, s32 = py64.signal(i64), pyr.signal(i32)
        assert np.abs(s32 - s64).max() < 1e-5 * np.abs(s64).max()
    with pytest.raises(ValueError, match="precision"):
        make_pyramid(pup, 18, LAM, precision="float16")


def test_bin_kernel_numba_equals_numpy(rng):
    n, p = 48, 4
    t = rng.standard_normal((n, 4 * n)).astype(np.float32)
    q = rng.standard_normal((2 * n, 4 * n)).astype(np.float32)
    assert np.allclose(bin_images_numba(t, q, p), bin_images_numpy(t, q, p), rtol=1e-5,
                       atol=1e-6)


def _split_layout(t, q):
    """``t`` (n, 4n) and ``q`` (2n, 4n) in the layout of the checkerboard path: even / odd
    rows apart, each column block even columns first (pyramid._row_transform_split_numba)."""
    n = t.shape[0]
    cols = np.concatenate([b * n + np.r_[0:n:2, 1:n:2] for b in range(4)])
    t_even, t_odd = t[0::2][:, cols], t[1::2][:, cols]
    q_even = np.vstack([q[:n][0::2], q[n:][0::2]])[:, cols]
    q_odd = np.vstack([q[:n][1::2], q[n:][1::2]])[:, cols]
    return [np.ascontiguousarray(a) for a in (t_even, t_odd, q_even, q_odd)]


@pytest.mark.parametrize("n, p", [(48, 4), (45, 5), (216, 12)])
def test_split_bin_kernel_equals_dense_bin_kernel_bit_for_bit(rng, n, p):
    # the two binning kernels share their row-segment sums and scaling
    # (_bin_row_segments, _scale_images): the same data in the checkerboard layout bins
    # to the same bits, in float32 and float64
    for dt in (np.float32, np.float64):
        t = rng.standard_normal((n, 4 * n)).astype(dt)
        q = rng.standard_normal((2 * n, 4 * n)).astype(dt)
        dense = bin_images_numba(t, q, p)
        assert np.array_equal(bin_images_split_numba(*_split_layout(t, q), p), dense)
        assert np.allclose(dense, bin_images_numpy(t, q, p), rtol=1e-5, atol=1e-6)


def test_slopes_numba_equals_numpy(rng):
    frame = rng.uniform(0, 50, (4, 18, 18))
    valid = rng.uniform(size=(18, 18)) > 0.3
    iy, ix = np.nonzero(valid)
    s_nb, mean_nb = slopes_numba(frame, iy.astype(np.int64), ix.astype(np.int64))
    s_np, mean_np = slopes_numpy(frame, valid)
    assert np.allclose(s_nb, s_np, rtol=1e-12) and mean_nb == pytest.approx(mean_np)
    zero = np.zeros_like(frame)
    assert not slopes_numba(zero, iy.astype(np.int64), ix.astype(np.int64))[0].any()
    assert not slopes_numpy(zero, valid)[0].any()


# ---- flux and symmetry -------------------------------------------------------------

def test_flat_images_are_mirror_copies_with_a_quarter_of_the_light_each(pyr):
    im = pyr.flat_images
    scale = im.max()
    assert np.abs(im[2] - im[0][:, ::-1]).max() < 1e-6 * scale       # (-x,+y) = x-mirror
    assert np.abs(im[1] - im[0][::-1, :]).max() < 1e-6 * scale       # (+x,-y) = y-mirror
    assert np.abs(im[3] - im[0][::-1, ::-1]).max() < 1e-6 * scale
    assert np.abs(im[0] - im[0].T).max() < 1e-6 * scale              # x <-> y symmetry
    tot = im.sum(axis=(1, 2))
    assert np.allclose(tot, tot.sum() / 4, rtol=1e-6)


def test_total_flux_is_conserved_and_the_loss_outside_windows_is_stated(pup, rng):
    # Parseval on the full FFT plane: all the light (pupil area / d^2 subapertures)
    p = 216 // 18
    py = make_pyramid(pup, 18, LAM, fft_px=480)
    _, inten = _images_fft(_aberrated(pup.n, rng), py._amplitude, LAM, 480,
                             py.shift_px, p)
    n_subaps_of_light = pup.area_m2 / (D / 18) ** 2
    assert inten.sum() / p ** 2 == pytest.approx(n_subaps_of_light, rel=1e-10)
    # photons_per_subap * images = expected electrons; the four 216 x 216 windows keep
    # 78.4 % of a flat wavefront's light (continuous focal plane, 24 px gaps): the rest
    # is the knife-edge halo diffracted into the gaps and beyond
    pyr = make_pyramid(pup, 18, LAM)
    frac = pyr.flat_images.sum() / n_subaps_of_light
    assert 0.77 < frac < 0.80
    e = pyr.frame(np.zeros((216, 216)), 250.0)
    assert e.sum() == pytest.approx(250.0 * frac * n_subaps_of_light, rel=1e-9)


def test_loss_outside_windows_decreases_with_gap(pup):
    # wider gap -> less of a neighbour's halo inside each window (and less light kept)
    fr = [make_pyramid(pup, 18, LAM, gap_px=g).flat_images.sum() for g in (24, 108, 432)]
    assert fr[0] > fr[1] > fr[2]


# ---- reference signal and piston ---------------------------------------------------

def test_flat_and_piston_give_zero_signal(pyr, pup):
    assert np.abs(pyr.measure(np.zeros(pup.n_valid), 100.0)).max() < 1e-12
    piston = np.full((216, 216), 0.37 * LAM)
    assert np.abs(pyr.measure(piston[pup.mask], 100.0)).max() < 1e-5


def test_reference_signal_symmetries_and_crosstalk_origin(pup, pyr):
    """For a real pupil field the two images of one axis are identical without the other
    image's halo (|E + i hE| = |E - i hE|), so the reference is the coherent cross-talk
    between images: odd in x for Sx (odd in y for Sy), zero mean, transposed between Sx
    and Sy, and shrinking as the images move apart."""
    nv = pyr.n_valid
    ref = pyr.reference_signal
    iy, ix = np.nonzero(pyr.valid)
    sx = np.zeros((18, 18))
    sy = np.zeros((18, 18))
    sx[iy, ix], sy[iy, ix] = ref[:nv], ref[nv:]
    assert np.abs(sx + sx[:, ::-1]).max() < 1e-6 and np.abs(sy + sy[::-1, :]).max() < 1e-6
    assert np.abs(sx - sy.T).max() < 1e-6
    assert abs(ref[:nv].mean()) < 1e-6 and abs(ref[nv:].mean()) < 1e-6
    rms = [make_pyramid(pup, 18, LAM, gap_px=g).reference_signal.std()
           for g in (24, 108, 432)]
    assert rms[0] > rms[1] > rms[2]


# ---- response --------------------------------------------------------------------

def test_linear_response_to_small_modes(pyr, pup):
    for name, mode in _modes(pup).items():
        a = _nm_for_rad(0.01) * mode
        a = a[pup.mask]
        s1, s2, sm = pyr.measure(a, 1.0), pyr.measure(2 * a, 1.0), pyr.measure(-a, 1.0)
        assert np.linalg.norm(s2 - 2 * s1) < 0.02 * np.linalg.norm(2 * s1), name
        assert np.linalg.norm(sm + s1) < 0.02 * np.linalg.norm(s1), name
        assert np.linalg.norm(s1) > 1e-3, name


def test_tilt_sign_axis_and_saturation(pyr, pup):
    """An OPD increasing along +x moves the PSF onto the +x facets: Sx > 0 everywhere.
    Sy is odd in y (the x tilt is even in y), so its mean is 0; being diffractive, the
    unmodulated pyramid still gives an Sy pattern (~26 % of Sx in norm, also without
    cross-talk or obstruction: the y knife edge acts on a field made complex by the
    tilt).  The sensor is linear only over a fraction of lambda/D; for a tilt of many
    lambda/D all the light is on the +x facets and the mean Sx tends to its bound 1."""
    nv = pyr.n_valid
    x, y = _xy(216)

    def mean_s(t_lambda_d, ramp):
        s = pyr.measure((t_lambda_d * LAM * ramp)[pup.mask], 1.0)
        return s[:nv].mean(), s[nv:].mean(), s

    sx, sy, s = mean_s(0.01, x)
    assert np.all(s[:nv] > 0) and abs(sy) < 1e-4 * sx
    assert np.linalg.norm(s[nv:]) < 0.35 * np.linalg.norm(s[:nv])
    iy, ix = np.nonzero(pyr.valid)
    sy_map = np.zeros((18, 18))
    sy_map[iy, ix] = s[nv:]
    assert np.abs(sy_map + sy_map[::-1, :]).max() < 1e-3 * np.abs(s[:nv]).max()
    # y tilt gives the transposed response (the pupil is symmetric under x <-> y)
    _, _, s_y = mean_s(0.01, y)
    sx_map = np.zeros((18, 18))
    sx_map[iy, ix] = s[:nv]
    sy_of_y = np.zeros((18, 18))
    sy_of_y[iy, ix] = s_y[nv:]
    assert np.abs(sy_of_y - sx_map.T).max() < 1e-4 * np.abs(sx_map).max()
    # the literal FFT model (independent derivation of which window gets f_u > 0)
    py_fft = make_pyramid(pup, 18, LAM, fft_px=480)
    s_fft = py_fft.signal(py_fft.images_reference(0.01 * LAM * x))
    assert s_fft[:nv].mean() > 0
    slope = sx / 0.01
    ratio = {t: mean_s(t, x)[0] / (slope * t) for t in (0.05, 0.3, 1.0)}
    assert ratio[0.05] > 0.98                      # still linear at 0.05 lambda/D
    assert ratio[0.3] < 0.9 and ratio[1.0] < 0.5   # saturating
    raw_mean = pyr.raw_signal(pyr.images(5.0 * LAM * x))[:nv].mean()
    assert 0.9 < raw_mean <= 1.0


def test_signal_is_independent_of_flux_and_measure_works_at_any_flux(pyr, pup, rng):
    opd = _nm_for_rad(0.05) * _modes(pup)["coma"]
    s = pyr.measure(opd[pup.mask], 1.0)
    assert np.allclose(pyr.measure(opd[pup.mask], 1e6), s, rtol=1e-12, atol=1e-14)
    for n_ph in (0.0, 0.3, 5.0, 1e7):
        out = pyr.measure(opd[pup.mask], n_ph, rng, ron_e=0.5)
        assert out.shape == (pyr.n_meas,) and np.all(np.isfinite(out))
    assert not pyr.measure(opd[pup.mask], 0.0, rng).any()    # no light: no information


# ---- noise -----------------------------------------------------------------------

def _linear_noise_variance(pyr, n_ph, ron_e):
    """First-order propagation of independent Poisson + read noise through
    S_i = N_i / T, N_i = (I1 + I2 - I3 - I4)_i (or the y combination), T = mean flux:
    Var S_i = [Var N_i - 2 s_i Cov(N_i, T) + s_i^2 Var T] / T^2."""
    lam = n_ph * pyr.flat_images[:, pyr.valid]            # (4, nv) expected electrons
    nv = lam.shape[1]
    flux = lam.sum(axis=0)
    t0 = flux.mean()
    var_t = (flux + 4 * ron_e ** 2).sum() / nv ** 2
    out = []
    for w in (np.array([1, 1, -1, -1]), np.array([1, -1, 1, -1])):
        num = w @ lam
        s = num / t0
        var_num = flux + 4 * ron_e ** 2
        cov = num / nv                                    # Poisson: var = mean; RON cancels
        out.append((var_num - 2 * s * cov + s ** 2 * var_t) / t0 ** 2)
    return np.concatenate(out)


@pytest.mark.parametrize("n_ph,ron_e", [(100.0, 0.0), (1000.0, 0.0), (100.0, 3.0)])
def test_noise_variance_matches_monte_carlo(pyr, rng, n_ph, ron_e):
    expected = n_ph * pyr.flat_images
    k = 3000
    sig = np.array([pyr.signal(add_detector_noise(expected, ron_e, rng)) for _ in range(k)])
    theory = _linear_noise_variance(pyr, n_ph, ron_e)
    ratio = sig.var(axis=0) / theory
    assert ratio.mean() == pytest.approx(1.0, abs=0.015)
    assert np.abs(ratio - 1).max() < 6 * np.sqrt(2.0 / k)
    assert np.abs(sig.mean(axis=0)).max() < 6 * np.sqrt(theory.max() / k) + 1e-3


def test_photon_noise_scales_as_one_over_n_and_read_noise_adds(pyr):
    v100 = _linear_noise_variance(pyr, 100.0, 0.0)
    v1000 = _linear_noise_variance(pyr, 1000.0, 0.0)
    assert np.allclose(v100 / v1000, 10.0, rtol=1e-9)
    # read noise adds 4 ron^2 / T^2 (4 pixels per subaperture), i.e. ~1/N^2
    t0 = 100.0 * pyr.flat_images.sum(axis=0)[pyr.valid].mean()
    extra = _linear_noise_variance(pyr, 100.0, 3.0) - v100
    assert np.allclose(extra, 4 * 9.0 / t0 ** 2, rtol=0.02)


def test_frame_noise_through_the_public_api(pyr, pup, rng):
    # the same statistics through frame()/measure() (a short run: 200 frames)
    k = 200
    sig = np.array([pyr.measure(np.zeros(pup.n_valid), 100.0, rng, 0.5)
                    for _ in range(k)])
    theory = _linear_noise_variance(pyr, 100.0, 0.5)
    assert (sig.var(axis=0) / theory).mean() == pytest.approx(1.0, abs=0.05)


# ---- construction ------------------------------------------------------------------

def test_geometry_and_validation(pup, pyr):
    assert pyr.n_subap == 18 and pyr.valid.shape == (18, 18)
    assert pyr.n_meas == 2 * pyr.n_valid == 2 * int(pyr.valid.sum())
    assert pyr.gap_px == 24 and pyr.shift_px == 120 and pyr.wavelength_m == LAM
    assert np.array_equal(pyr.valid, pyr.illumination >= 0.5)
    assert make_pyramid(pup, 18, LAM, gap_px=25).gap_px == 26
    py = make_pyramid(pup, 18, LAM, fft_px=480)
    assert py.focal_samples_per_lambda_d == pytest.approx(480 / 216)
    assert py.field_of_view_lambda_d == 216
    with pytest.raises(ValueError):
        make_pyramid(pup, 17, LAM)
    with pytest.raises(ValueError):
        make_pyramid(pup, 18, LAM, fft_px=400)
    with pytest.raises(ValueError):
        pyr.images(np.zeros((10, 10)))
    opd = np.ones(pup.n_valid) * 1e-8
    before = opd.copy()
    pyr.measure(opd, 10.0)
    assert np.array_equal(opd, before)
