"""The fast kernels of the loop (docs/PERFORMANCE.md), each against its numpy reference:
sin/cos, the WFE statistics, the float32-matrix mat-vec, the folded Shack-Hartmann spot
kernel and its centre of gravity, the Poisson + read-noise kernel, the stencil DM surface,
the pupil-only atmosphere and the coronagraphic pupil field.  Equal up to rounding, or
(noise) in law and, where the algorithm is numpy's own, draw for draw.  These kernels are
tested here only (the component files test the physics; the pyramid's binning and slopes
kernels and the full-map atmosphere kernel are checked in test_pyramid.py and
test_atmosphere.py)."""

import numpy as np
import pytest
from numba import njit
from scipy import stats
from test_science import smooth_screen

from caosweep.config import AtmosphereConfig
from caosweep.optics.atmosphere import make_atmosphere, pupil_runs
from caosweep.optics.detector import (
    BULK_UNIFORMS_MIN,
    INVERSION_TERMS,
    POISSON_INVERSION_MAX,
    add_detector_noise,
    add_detector_noise_reference,
    poisson_buffer_numba,
    poisson_normal_numba,
)
from caosweep.optics.dm import dm_surface_numba, make_dm, surface_stencils
from caosweep.optics.kernels import (
    SINCOS_MAX_ARG,
    MatVec32,
    add_std,
    add_std_accumulate,
    prefetch,
    pupil_std,
    sincos_numba,
)
from caosweep.optics.lanes import (
    BM_BLOCK,
    N_LANES,
    add_box_muller,
    exp_neg_clipped,
    fill_unit_doubles,
    lane_state,
    log_fast,
    sincos_turn,
)
from caosweep.optics.pupil import make_pupil
from caosweep.optics.science import _coro_pupil_field_numba, _coro_pupil_field_numpy
from caosweep.optics.shack_hartmann import (
    cog_numba,
    cog_numpy,
    make_shack_hartmann,
    mft_quarter,
    spots_folded_numba,
)

LAM_M = 790e-9


# ---- prefetch -------------------------------------------------------------------------

def test_prefetch_compiles_and_changes_no_value(rng):
    """A numba loop that prefetches ahead (past the end too: a prefetch never faults)
    gives numpy's values."""
    from numba import njit

    @njit
    def copy_prefetching(x, out):
        for i in range(x.size):
            prefetch(x, i + 64)
            out[i] = x[i]

    for dtype in (np.float32, np.float64):
        x = rng.normal(size=1000).astype(dtype)
        out = np.empty_like(x)
        copy_prefetching(x, out)
        np.testing.assert_array_equal(out, x)


# ---- sin / cos ------------------------------------------------------------------------

def test_sincos_matches_libm_to_an_ulp(rng):
    x = np.concatenate([rng.normal(size=20000) * s for s in (1e-8, 1e-3, 1.0, 5.0, 1e2, 1e4)]
                       + [np.arange(-64, 65) * np.pi / 4, [0.0, -0.0, 1e-300, -5e-324,
                                                          SINCOS_MAX_ARG, -SINCOS_MAX_ARG]])
    s, c = np.empty_like(x), np.empty_like(x)
    sincos_numba(x, s, c)
    assert np.abs(s - np.sin(x)).max() <= 2.3e-16
    assert np.abs(c - np.cos(x)).max() <= 2.3e-16
    small = np.abs(x) < 1e-8                       # sin x = x to the last bit there
    np.testing.assert_array_equal(s[small], x[small])


def test_sincos_beyond_its_range_and_non_finite_fall_back_or_propagate():
    x = np.array([2e5, -3e7, 1e300, np.nan, np.inf, -np.inf])
    s, c = np.empty_like(x), np.empty_like(x)
    sincos_numba(x, s, c)
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(s, np.sin(x))
        np.testing.assert_array_equal(c, np.cos(x))


# ---- per-step statistics ---------------------------------------------------------------

def test_std_helpers_equal_numpy(rng):
    a = rng.normal(size=35852) * 1e-7 + 3e-7
    b = rng.normal(size=a.size) * 2e-8
    assert pupil_std(a) == pytest.approx(a.std(), rel=1e-13)
    out = np.empty_like(a)
    assert add_std(a, b, out) == pytest.approx((a + b).std(), rel=1e-13)
    np.testing.assert_array_equal(out, a + b)
    acc = rng.normal(size=a.size)
    acc0 = acc.copy()
    out2 = np.empty_like(a)
    assert add_std_accumulate(a, b, out2, acc) == pytest.approx((a + b).std(), rel=1e-13)
    np.testing.assert_array_equal(out2, a + b)
    np.testing.assert_array_equal(acc, acc0 + (a + b))
    a[17] = np.nan
    assert np.isnan(pupil_std(a)) and np.isnan(add_std(a, b, out))
    a[17] = np.inf
    assert not np.isfinite(pupil_std(a))


def test_matvec32_is_the_float32_rounded_matrix_in_float64(rng):
    a = rng.normal(size=(80, 201))
    x = rng.normal(size=201)
    mv = MatVec32(a)
    assert mv.matrix32.dtype == np.float32 and mv.shape == a.shape
    np.testing.assert_allclose(mv(x), mv.matrix32.astype(np.float64) @ x, rtol=0,
                               atol=1e-13 * np.abs(a).sum(axis=1).max())
    np.testing.assert_allclose(mv(x), a @ x, rtol=0, atol=1e-7 * np.abs(a @ x).max())
    out = np.empty(80)
    assert mv(x, out=out) is out
    with pytest.raises(ValueError):
        mv(np.zeros(200))


# ---- Shack-Hartmann spots ------------------------------------------------------------

@pytest.mark.parametrize("npx,nsub,kw", [
    (216, 36, {}),                                              # the default: m = 6, Q = 12
    (216, 36, {"pupil_upsampling": 2}),                         # bilinear path, m = 12
    (40, 8, {}),                                                # odd m = 5
    (40, 8, {"px_per_subap": 5, "subpixels": 3}),               # odd m and odd Q = 15
    (48, 8, {"px_per_subap": 5, "subpixels": 3, "pupil_upsampling": 3}),
    (72, 12, {"nyquist": 1.0, "px_per_subap": 4}),              # Q = 16
])
def test_folded_spot_kernel_equals_the_numpy_reference(npx, nsub, kw, rng):
    pup = make_pupil(8.0, 1.16, npx)
    sh = make_shack_hartmann(pup, nsub, LAM_M, **kw)
    assert sh._w_re is not None                  # the sample positions are symmetric
    for scale in (150e-9, 3e-6):                  # ~1 and ~24 rad of phase
        opd = rng.normal(size=(npx, npx)) * scale
        ref = sh.spots_reference(opd)
        np.testing.assert_allclose(sh.spots(opd), ref, rtol=0, atol=1e-14 * ref.max())
        np.testing.assert_allclose(sh.spots_direct(opd), ref, rtol=0, atol=1e-14 * ref.max())


@pytest.mark.parametrize("npx,nsub,kw", [
    (216, 36, {}), (40, 8, {}), (40, 8, {"px_per_subap": 5, "subpixels": 3})])
def test_folded_spot_kernel_register_form_is_the_general_loop_bit_for_bit(npx, nsub, kw,
                                                                         rng):
    """The register form of the folded sums (ceil(m/2) = 3: m = 6, 5; even and odd Q)
    adds the same products in the same order as the general loops: the same bits."""
    sh = make_shack_hartmann(make_pupil(8.0, 1.16, npx), nsub, LAM_M, **kw)
    opd = rng.normal(size=(npx, npx)) * 150e-9
    assert sh._w_re.shape[1] == 3
    args = (opd, True, sh._base, sh._row_i0, sh._row_t, sh._col_i0, sh._col_t,
            sh._amplitude_t, sh._w_re, sh._w_im, 2 * np.pi / LAM_M, sh._mft.shape[0],
            sh.subpixels)
    got = spots_folded_numba(*args)
    assert got.tobytes() == spots_folded_numba(*args, False).tobytes()
    assert got.tobytes() == sh.spots(opd).tobytes()


def test_cog_kernel_equals_the_numpy_reference(rng):
    """The centre-of-gravity kernel against its numpy reference, for negative, zero and
    positive thresholds on a noisy frame of the paper's SH (36 x 36, 216 px pupil)."""
    pup = make_pupil(8.0, 1.16, 216)
    opd = rng.normal(size=(216, 216)) * 100e-9
    s = make_shack_hartmann(pup, 36, LAM_M, pupil_upsampling=2)
    frame = s.frame(opd, 500.0, rng, ron_e=1.0)
    for thr in (-1.0, 0.0, 2.5):
        np.testing.assert_allclose(cog_numba(frame, s._coord_px, thr),
                                   cog_numpy(frame, s._coord_px, thr), rtol=0, atol=1e-12)


def test_folded_spot_kernel_beyond_the_fast_sincos_range(rng):
    pup = make_pupil(8.0, 1.16, 72)
    sh = make_shack_hartmann(pup, 12, LAM_M)
    opd = 0.05 + rng.normal(size=(72, 72)) * 1e-7     # 4e5 rad: the libm branch
    assert 2 * np.pi / LAM_M * 0.05 > SINCOS_MAX_ARG
    ref = sh.spots_reference(opd)
    np.testing.assert_allclose(sh.spots(opd), ref, rtol=0, atol=1e-10 * ref.max())


def test_mft_quarter_needs_the_mirror_symmetry(rng):
    w = rng.normal(size=(12, 6)) + 1j * rng.normal(size=(12, 6))
    assert mft_quarter(w) is None
    sym = w[:6, :3]
    full_c = np.concatenate([sym, sym[::-1].conj()], axis=0)
    full = np.concatenate([full_c, full_c[:, ::-1].conj()], axis=1)
    w_re, w_im = mft_quarter(full)
    np.testing.assert_array_equal(w_re, full.real[:6, :3])
    np.testing.assert_array_equal(w_im, full.imag[:6, :3])


# ---- detector noise -------------------------------------------------------------------

def test_bright_pixels_are_drawn_exactly_as_numpy_draws_them(rng):
    lam = rng.uniform(POISSON_INVERSION_MAX, 2000.0, size=(30, 6, 6))
    a = add_detector_noise(lam, 0.7, np.random.default_rng(3), numpy_stream=True)
    b = add_detector_noise_reference(lam, 0.7, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)


def test_faint_pixels_are_the_inverse_poisson_cdf_of_one_uniform_each(rng):
    lam = np.concatenate([[0.0, 1e-12], rng.uniform(0.0, POISSON_INVERSION_MAX, size=20000)])
    got = add_detector_noise(lam, 0.0, np.random.default_rng(11), numpy_stream=True)
    u = np.random.default_rng(11).random(lam.size)
    np.testing.assert_array_equal(got, stats.poisson.ppf(u, lam))


@pytest.mark.parametrize("numpy_stream", [False, True])
@pytest.mark.parametrize("lam", [0.05, 0.7, 4.0, 9.99, 10.0, 15.0, 29.9, 37.0, 49.99, 50.0,
                                 300.0])
def test_noise_follows_the_poisson_law(lam, numpy_stream):
    """Chi-square goodness of fit of 40000 draws to Poisson(lam) (no read noise), over
    the bins holding 99.99 % of the mass; a fixed seed, so not flaky.  Both streams: the
    lanes (the default: the vectorised first terms of the inversion, the search going on
    past them at 9.99-29.9, PTRS above) and numpy's."""
    draws = add_detector_noise(np.full(40000, lam), 0.0, np.random.default_rng(int(lam * 100)),
                               numpy_stream=numpy_stream)
    assert np.all(draws == np.round(draws)) and draws.min() >= 0
    lo, hi = stats.poisson.ppf([5e-5, 1 - 5e-5], lam).astype(int)
    k = np.arange(lo, hi + 1)
    p = stats.poisson.pmf(k, lam)
    p[0] += stats.poisson.cdf(lo - 1, lam)
    p[-1] += stats.poisson.sf(hi, lam)
    obs = np.bincount(np.clip(draws.astype(int), lo, hi) - lo, minlength=k.size)
    exp = p * draws.size
    keep = exp >= 5                                  # merge sparse tails into their neighbours
    obs_m = np.add.reduceat(obs, np.flatnonzero(np.r_[True, keep[1:]]))
    exp_m = np.add.reduceat(exp, np.flatnonzero(np.r_[True, keep[1:]]))
    pval = stats.chisquare(obs_m, exp_m * obs_m.sum() / exp_m.sum()).pvalue
    assert pval > 1e-4, (lam, pval)


@pytest.mark.parametrize("numpy_stream", [False, True])
def test_read_noise_is_added_gaussian_and_last(rng, numpy_stream):
    lam = np.full(50000, 3.0)
    with_ron = add_detector_noise(lam, 1.5, np.random.default_rng(9), numpy_stream=numpy_stream)
    without = add_detector_noise(lam, 0.0, np.random.default_rng(9), numpy_stream=numpy_stream)
    resid = with_ron - without                      # same Poisson draws, then the normals
    assert abs(resid.mean()) < 5 * 1.5 / np.sqrt(lam.size)
    assert abs(resid.std() / 1.5 - 1) < 5 * np.sqrt(0.5 / lam.size)
    assert stats.normaltest(resid).pvalue > 1e-4


@pytest.mark.parametrize("scale", [0.01, 1.0, 5.0])
def test_bulk_uniforms_give_the_one_at_a_time_draws_and_state(rng, scale):
    # a SH-sized frame (faint and PTRS pixels mixed) through the bulk-uniform path equals
    # the kernel drawing one uniform at a time, and leaves the generator in the same state,
    # including a buffered 32-bit half
    lam = scale * rng.exponential(8.0, size=BULK_UNIFORMS_MIN + 3000)
    lam[::97] = 300.0 * scale
    g_bulk, g_seq = np.random.default_rng(21), np.random.default_rng(21)
    g_bulk.integers(0, 9, dtype=np.uint32)
    g_seq.integers(0, 9, dtype=np.uint32)
    got = add_detector_noise(lam, 0.6, g_bulk, numpy_stream=True)
    ref = np.empty(lam.size)
    assert poisson_normal_numba(lam, np.exp(-lam), 0.6, g_seq, ref) == 0
    np.testing.assert_array_equal(got, ref)
    assert g_bulk.bit_generator.state == g_seq.bit_generator.state
    assert g_bulk.integers(0, 2**31, dtype=np.uint32) == g_seq.integers(0, 2**31,
                                                                        dtype=np.uint32)


def test_bulk_kernel_reports_running_out_of_uniforms(rng):
    lam = np.array([3.0, 500.0, 2.0])
    out = np.empty(3)
    u = rng.random(10)
    assert poisson_buffer_numba(lam, np.exp(-lam), u, out) >= 4    # 1 + >= 2 + 1 used
    assert poisson_buffer_numba(lam, np.exp(-lam), u[:2], out) == -1


@pytest.mark.parametrize("bad", [np.nan, np.inf, -1e-9, 1e19])
def test_invalid_means_raise_before_any_draw(bad):
    g = np.random.default_rng(1)
    state = g.bit_generator.state
    for size in (4, BULK_UNIFORMS_MIN):              # the one-at-a-time and the bulk path
        lam = np.full(size, 2.0)
        lam[2] = bad
        for numpy_stream in (False, True):
            with pytest.raises(ValueError):
                add_detector_noise(lam, 0.5, g, numpy_stream=numpy_stream)
            assert g.bit_generator.state == state


# ---- the lanes generator and its exp / log / Box-Muller (the default noise stream) -------

@njit
def _log_array(x, out):
    for i in range(x.size):
        out[i] = log_fast(x[i])


@njit
def _sincos_turn_array(t, out):
    for i in range(t.size):
        out[i, 0], out[i, 1] = sincos_turn(t[i])


def _xoshiro256plus_python(s, n):
    """The reference xoshiro256+ (Blackman & Vigna's next()) in Python integers."""
    s = [int(w) for w in s]
    mask = (1 << 64) - 1
    out = []
    for _ in range(n):
        out.append((s[0] + s[3]) & mask)
        t = (s[1] << 17) & mask
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = ((s[3] << 45) | (s[3] >> 19)) & mask
    return out


def test_lanes_are_xoshiro256plus_with_the_top_52_bits_as_mantissa(rng):
    state = lane_state(rng, 4)
    _start = state.copy()
    ref = [_xoshiro256plus_python(state[:, j], 7) for j in range(4)]
    got = np.empty(26)                               # 7 blocks of 4, the last one cut
    fill_unit_doubles(state, got)
    for i in range(26):
        r = ref[i % 4][i // 4]
        assert got[i] == 1.0 + (r >> 12) * 2.0 ** -52
    nxt = np.empty(4)                                # every lane advanced 7 times
    fill_unit_doubles(state, nxt)
    ref8 = [_xoshiro256plus_python(_start[:, j], 8)[7] for j in range(4)]
    assert list(nxt) == [1.0 + (r >> 12) * 2.0 ** -52 for r in ref8]


def test_lane_state_comes_from_the_generator_and_advances_it_by_its_size():
    g, h = np.random.default_rng(5), np.random.default_rng(5)
    st = lane_state(g)
    assert st.shape == (4, N_LANES) and st.dtype == np.uint64
    np.testing.assert_array_equal(st.ravel(), h.bit_generator.random_raw(4 * N_LANES))
    assert g.bit_generator.state == h.bit_generator.state


def test_fast_exp_log_and_turn_sincos_against_numpy(rng):
    x = np.concatenate([[0.0, 1e-300, 700.0], rng.uniform(0, 700, 100000),
                        rng.uniform(0, 30, 100000)])
    got = np.empty(x.size)
    exp_neg_clipped(x, got)
    ref = np.exp(-x)
    assert np.max(np.abs(got - ref) / np.spacing(ref)) <= 2
    u = np.concatenate([[1.0, 2.0 ** -52, 0.5], rng.random(100000),
                        10.0 ** rng.uniform(-300, 0, 10000)])
    lg = np.empty(u.size)
    _log_array(u, lg)
    np.testing.assert_allclose(lg, np.log(u), rtol=2.5e-16, atol=0)
    t = np.concatenate([[0.0, 0.125, 0.25, 0.375, 0.5, 0.75, 1 - 2.0 ** -52], rng.random(2000)])
    sc = np.empty((t.size, 2))
    _sincos_turn_array(t, sc)
    # (numpy's argument 2 pi t is itself rounded, by up to ~4.4e-16 rad: the bound)
    np.testing.assert_allclose(sc[:, 0], np.sin(2 * np.pi * t), rtol=0, atol=1.5e-15)
    np.testing.assert_allclose(sc[:, 1], np.cos(2 * np.pi * t), rtol=0, atol=1.5e-15)


def test_box_muller_normals_are_standard_normal(rng):
    n = 200001                                       # odd: the unpaired last value too
    d = np.empty(n + 1)
    fill_unit_doubles(lane_state(rng), d)
    z = np.zeros(n)
    add_box_muller(d, 1.0, z)
    # the pairing of add_box_muller's docstring, in numpy
    b = BM_BLOCK
    nb = n // (2 * b)
    j = np.arange(nb * b)
    o = 2 * b * (j // b)
    first, second = o + j % b, o + b + j % b
    o_last = 2 * b * nb
    h = (n - o_last + 1) // 2
    first = np.r_[first, o_last + np.arange((n - o_last) // 2)]
    second = np.r_[second, o_last + h + np.arange((n - o_last) // 2)]
    r = np.sqrt(-2 * np.log(2 - d[first]))
    ang = 2 * np.pi * (d[second] - 1)
    np.testing.assert_allclose(z[first], r * np.cos(ang), rtol=0, atol=1e-14)
    np.testing.assert_allclose(z[second], r * np.sin(ang), rtol=0, atol=1e-14)
    mid = o_last + (n - o_last) // 2
    assert abs(z[mid] - np.sqrt(-2 * np.log(2 - d[mid])) * np.cos(2 * np.pi * (d[n] - 1))) < 1e-14
    assert abs(z.mean()) < 5 / np.sqrt(n)
    assert abs(z.var() - 1) < 5 * np.sqrt(2 / n)
    assert stats.kstest(z, "norm").pvalue > 1e-4
    assert abs(np.corrcoef(z[first], z[second])[0, 1]) < 5 / np.sqrt(first.size)


@pytest.mark.parametrize("lam,ron", [(0.02, 0.5), (0.8, 0.5), (3.0, 0.0), (7.0, 0.5),
                                     (INVERSION_TERMS - 0.5, 2.0), (25.0, 0.5),
                                     (40.0, 0.5), (400.0, 3.0)])
def test_lanes_noise_has_the_moments_of_poisson_plus_read_noise(lam, ron):
    """Poisson(lam) + N(0, ron^2): mean lam, variance lam + ron^2, third central moment
    lam (the Gaussian adds none), over 200000 draws (5-standard-error bounds; the
    variance of the sample variance and third moment from the law's cumulants
    k2 = lam + ron^2, k4 = lam, k6 = lam)."""
    n = 200000
    x = add_detector_noise(np.full(n, lam), ron, np.random.default_rng(int(lam * 77) + 1))
    var = lam + ron ** 2
    m = x.mean()
    assert abs(m - lam) < 5 * np.sqrt(var / n)
    c = x - m
    v = (c ** 2).mean()
    assert abs(v - var) < 5 * np.sqrt((lam + 2 * var ** 2) / n)
    m3 = (c ** 3).mean()
    # n Var(m3) = mu6 - mu3^2 - 6 mu4 mu2 + 9 mu2^3 in cumulants (k3 = k4 = k6 = lam)
    var_m3 = lam + 9 * lam * var + 9 * lam ** 2 + 6 * var ** 3
    assert abs(m3 - lam) < 5 * np.sqrt(var_m3 / n)


def test_lanes_noise_is_reproducible_and_fresh_per_call(rng):
    lam = rng.exponential(6.0, size=(996, 6, 6))
    lam[:, 2:4, 2:4] = 40.0
    a = add_detector_noise(lam, 0.5, np.random.default_rng(4))
    g = np.random.default_rng(4)
    b = add_detector_noise(lam, 0.5, g)
    np.testing.assert_array_equal(a, b)
    c = add_detector_noise(lam, 0.5, g)              # the next frame: other draws
    assert np.mean(a == c) < 0.5
    assert abs(np.corrcoef((a - lam).ravel(), (c - lam).ravel())[0, 1]) < 0.02


def test_lanes_gaussian_photon_noise_branch():
    """The fast path's ``N(lam, lam)`` above ``gaussian_above_e``, Poisson below."""
    n = 100000
    lam = np.where(np.arange(n) % 2, 50.0, 5.0)
    x = add_detector_noise(lam, 0.0, np.random.default_rng(8), gaussian_above_e=30.0)
    hi, lo = x[1::2], x[0::2]
    assert not np.all(hi == np.round(hi)) and np.all(lo == np.round(lo))
    assert abs(hi.mean() - 50) < 5 * np.sqrt(50 / hi.size)
    assert abs(hi.var() / 50 - 1) < 5 * np.sqrt(2 / hi.size)
    assert abs(lo.mean() - 5) < 5 * np.sqrt(5 / lo.size)


# ---- DM surface -----------------------------------------------------------------------

@pytest.mark.parametrize("npx,n_act", [(216, 37), (216, 19), (108, 19), (72, 13), (60, 11)])
def test_stencil_surface_equals_the_sparse_product(npx, n_act, rng):
    dm = make_dm(make_pupil(8.0, 1.16, npx), n_act)
    st = surface_stencils(dm)
    assert st is not None and st.stencils.shape[0] == 1    # whole-pixel pitch: 1 stencil
    c = rng.normal(size=dm.n_valid) * 1e-7
    ref = dm.influence @ c
    np.testing.assert_allclose(dm.surface_m(c), ref, rtol=0, atol=1e-14 * np.abs(ref).max())
    c[::3] = 0.0                                            # skipped actuators
    np.testing.assert_allclose(dm.surface_m(c), dm.influence @ c, rtol=0,
                               atol=1e-14 * np.abs(ref).max())
    cols = rng.normal(size=(dm.n_valid, 3))                 # 2-D: the CSR product
    np.testing.assert_array_equal(dm.surface_m(cols), dm.influence @ cols)
    with pytest.raises(ValueError):
        dm.surface_m(np.zeros(dm.n_valid + 1))


@pytest.mark.parametrize("npx,n_act", [(216, 37), (216, 19), (108, 19), (72, 13), (60, 11)])
def test_lattice_surface_equals_the_stencil_scatter_bit_for_bit(npx, n_act, rng):
    """The polyphase convolution (``dm_lattice_numba``, used for a whole-pixel pitch)
    adds the same products in the same order as the stencil scatter: the same bits,
    with zero, negative-zero and skipped commands; its surface is the CSR product's to
    rounding."""
    dm = make_dm(make_pupil(8.0, 1.16, npx), n_act)
    st, la = surface_stencils(dm), dm._lattice
    assert la is not None and la.pitch == round(dm.pitch_m / dm.pixel_m)
    for trial in range(3):
        c = rng.normal(size=dm.n_valid) * 10.0 ** rng.uniform(-9, -6)
        c[rng.random(dm.n_valid) < 0.2 * trial] = 0.0
        c[::7] *= -0.0 if trial == 2 else 1.0
        ref = np.empty(dm.influence.shape[0])
        dm_surface_numba(c, st.stencils, st.col_lo, st.col_hi, st.group, st.origin_y,
                         st.origin_x, st.pupil_index, st.map_px, np.empty(st.map_px ** 2), ref)
        got = dm.surface_m(c)
        assert got.tobytes() == ref.tobytes()
        csr = dm.influence @ c
        np.testing.assert_allclose(got, csr, rtol=0, atol=1e-14 * np.abs(csr).max())


def test_surface_scratch_map_and_out_reuse(rng):
    """The mirror keeps its scratch map between calls and may write into ``out``: a
    sequence of surfaces equals the same surfaces from fresh mirrors, bit for bit."""
    pupil = make_pupil(8.0, 1.16, 72)
    dm = make_dm(pupil, 13)
    buf = np.empty(pupil.n_valid)
    for _ in range(3):
        c = rng.normal(size=dm.n_valid) * 1e-7
        c[rng.random(dm.n_valid) < 0.3] = 0.0
        got = dm.surface_m(c, out=buf)
        assert got is buf
        np.testing.assert_array_equal(got, make_dm(pupil, 13).surface_m(c))
    with pytest.raises(ValueError):
        dm.surface_m(c, out=np.empty(pupil.n_valid - 1))


def test_stencil_groups_for_a_fractional_pitch(rng):
    dm = make_dm(make_pupil(8.0, 1.16, 200), 37)            # pitch 5.56 px: 9 x 9 phases
    st = surface_stencils(dm)
    assert st is not None and st.stencils.shape[0] == 81
    assert dm._lattice is None                              # the stencil scatter
    c = rng.normal(size=dm.n_valid)
    ref = dm.influence @ c
    np.testing.assert_allclose(dm.surface_m(c), ref, rtol=0, atol=1e-14 * np.abs(ref).max())
    assert surface_stencils(dm, max_groups=80) is None


# ---- atmosphere --------------------------------------------------------------------------

def test_pupil_runs_cover_the_mask_in_its_order():
    mask = make_pupil(8.0, 1.16, 216).mask
    runs = pupil_runs(mask)
    idx = np.full(mask.shape, -1)
    for r, c0, c1, o in runs:
        idx[r, c0:c1] = np.arange(o, o + c1 - c0)
    np.testing.assert_array_equal(idx >= 0, mask)
    np.testing.assert_array_equal(idx[mask], np.arange(mask.sum()))


def test_pupil_atmosphere_equals_the_masked_numpy_reference(rng):
    pup = make_pupil(8.0, 1.16, 72)
    cfg = AtmosphereConfig(screen_px=128)
    atm = make_atmosphere(cfg, 72, pup.pixel_m, rng)
    runs = pupil_runs(pup.mask)
    out = np.empty(pup.n_valid)
    for t in (0.0, 0.0137, 0.9, 11.1):
        ref = atm.opd_m_reference(t)[pup.mask]
        got = atm.opd_pupil_m(t, runs, out=out)
        assert got is out
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-14 * np.abs(ref).max())
    with pytest.raises(ValueError):
        atm.opd_pupil_m(0.0, runs, out=np.empty(pup.n_valid - 1))
    with pytest.raises(ValueError):
        atm.opd_pupil_m(0.0, pupil_runs(np.ones((80, 80), bool)))


def test_pupil_window_equals_the_stateless_pupil_atmosphere_bit_for_bit(rng):
    """The loop's PupilWindow (a contiguous copy of the screens around the window, copied
    again when the window leaves it) gives opd_pupil_m's numbers to the bit, across
    refreshes and the wrap-around of the periodic screens (fast wind, small margin)."""
    pup = make_pupil(8.0, 1.16, 72)
    cfg = AtmosphereConfig(screen_px=128, wind_scale=8.0)
    atm = make_atmosphere(cfg, 72, pup.pixel_m, rng)
    runs = pupil_runs(pup.mask)
    win = atm.pupil_window(pup.mask, margin_px=6)
    dt = 2.5e-4
    origins = set()
    for k in range(0, 3000, 7):
        got = win.opd_m(k * dt)
        origins.add(tuple(win._origin.ravel()))
        np.testing.assert_array_equal(got, atm.opd_pupil_m(k * dt, runs))
    # the copies moved many times, and some layer wrapped around the periodic screen
    assert len(origins) > 50
    shifts = np.abs(atm.layer_offsets_px(3000 * dt))
    assert shifts.max() > cfg.screen_px
    with pytest.raises(ValueError):
        win.opd_m(0.0, out=np.empty(pup.n_valid - 1))
    with pytest.raises(ValueError):
        atm.pupil_window(np.ones((80, 80), bool))


# ---- science camera --------------------------------------------------------------------

@pytest.mark.parametrize("npx,screen,scale,atol", [
    (72, "white", 100e-9, 1e-6),
    (72, "white", 1e-3, 1e-6),                              # 1e-3 m: the libm branch
    (216, "smooth", 300e-9, 1e-7),                          # the paper's pupil, -11/3 screen
])
def test_coronagraphic_pupil_field_equals_the_numpy_reference(npx, screen, scale, atol, rng):
    pup = make_pupil(8.0, 1.16, npx)
    amp = pup.amplitude
    opd = (rng.normal(size=(npx, npx)) * scale if screen == "white"
           else smooth_screen(rng, npx, scale, pup.mask))
    idx = np.flatnonzero(amp.ravel() != 0).astype(np.int64)
    out = np.zeros(npx * npx, dtype=np.complex64)
    c = _coro_pupil_field_numba(opd.ravel(), idx, np.ascontiguousarray(amp.ravel()[idx]),
                                2 * np.pi / 760e-9, out)
    _, e_c, c_ref = _coro_pupil_field_numpy(opd, amp, 760e-9)
    assert abs(c - c_ref) <= 1e-12
    if screen == "white":
        np.testing.assert_allclose(out.reshape(npx, npx), e_c.astype(np.complex64), rtol=0,
                                   atol=atol)
    else:
        assert np.abs(out.reshape(npx, npx) - e_c).max() < atol      # complex64 storage
    assert np.all(out.reshape(npx, npx)[~pup.mask] == 0)
