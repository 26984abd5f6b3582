"""engine.stats: batch means and the segment jackknife against series of known statistics."""

import math

import numpy as np
import pytest

from caosweep.engine.stats import (
    SegmentedExposure,
    batch_means_stderr,
    jackknife_stderr,
    paired_wfe_difference_stderr_nm,
    segment_steps,
    wfe_stderr_nm,
)


def ar1(n, rho, sigma, rng):
    """AR(1) x_t = rho x_{t-1} + e_t, stationary variance sigma^2."""
    e = rng.normal(0.0, sigma * math.sqrt(1 - rho ** 2), n)
    x = np.empty(n)
    x[0] = rng.normal(0.0, sigma)
    for t in range(1, n):
        x[t] = rho * x[t - 1] + e[t]
    return x


def var_of_mean_ar1(n, rho, sigma):
    """Exact variance of the mean of n samples of a stationary AR(1):
    sigma^2 / n^2 * sum_{|k|<n} (n - |k|) rho^|k|."""
    k = np.arange(1, n)
    return sigma ** 2 / n ** 2 * (n + 2 * np.sum((n - k) * rho ** k))


def test_batch_means_matches_ar1_variance_of_the_mean():
    # rho = 0.9: correlation time (1 + rho) / (1 - rho) = 19 samples; batches of 400 samples
    rng = np.random.default_rng(3)
    n, rho, sigma, b = 8000, 0.9, 2.0, 20
    exact = math.sqrt(var_of_mean_ar1(n, rho, sigma))
    se = np.array([batch_means_stderr(ar1(n, rho, sigma, rng), b)[1] for _ in range(200)])
    # the mean of the estimated variances is within a few percent of the exact variance
    # (each estimate has B - 1 = 19 degrees of freedom: relative scatter sqrt(2/19) = 32 %,
    # of the mean over 200 series 2.3 %)
    assert np.mean(se ** 2) == pytest.approx(exact ** 2, rel=0.08)
    # the naive std / sqrt(n) underestimates it by sqrt(19) = 4.4x
    naive = sigma / math.sqrt(n)
    assert exact > 4 * naive


def test_batch_means_detects_too_short_batches():
    # batches shorter than the correlation time underestimate the error: the estimator is
    # not a constant (a check that the test above can fail)
    rng = np.random.default_rng(4)
    n, rho, sigma = 8000, 0.99, 1.0
    exact = math.sqrt(var_of_mean_ar1(n, rho, sigma))
    se = np.array([batch_means_stderr(ar1(n, rho, sigma, rng), 800)[1] for _ in range(50)])
    assert np.mean(se ** 2) < 0.5 * exact ** 2


def test_jackknife_equals_batch_means_for_the_mean():
    rng = np.random.default_rng(5)
    x = ar1(1000, 0.5, 1.0, rng)
    b = 10
    seg = x.reshape(b, -1)
    jk = jackknife_stderr(seg.sum(axis=1), np.full(b, seg.shape[1]), lambda m: m)
    assert float(jk) == pytest.approx(batch_means_stderr(x, b)[1], rel=1e-12)


def test_jackknife_of_a_square_root_is_the_delta_method():
    # sqrt(mean v): se ~ se(mean v) / (2 sqrt(mean v)) for small relative errors
    rng = np.random.default_rng(6)
    v = 100.0 + ar1(4000, 0.8, 5.0, rng)
    b = 20
    seg = v.reshape(b, -1)
    jk = float(jackknife_stderr(seg.sum(axis=1), np.full(b, seg.shape[1]), np.sqrt))
    delta = batch_means_stderr(v, b)[1] / (2 * math.sqrt(v.mean()))
    assert jk == pytest.approx(delta, rel=0.02)


def test_wfe_stderr_nm_and_too_few_segments():
    rng = np.random.default_rng(7)
    wfe_m = 100e-9 * (1 + 0.05 * ar1(2000, 0.7, 1.0, rng))
    se = wfe_stderr_nm(wfe_m, 100)
    v = wfe_m ** 2
    expect = batch_means_stderr(v, 20)[1] / (2 * math.sqrt(v.mean())) * 1e9
    assert se == pytest.approx(expect, rel=0.03)
    assert math.isnan(wfe_stderr_nm(wfe_m, 1500))          # one segment only


def test_segment_length_rule():
    dt = 1 / 4000
    assert segment_steps(2000, dt) == 400                    # 0.1 s minimum
    assert segment_steps(40000, dt) == 2000                  # 20 segments of a 10 s run


def test_segmented_exposure_contrast_error_of_a_linear_statistic():
    # the contrast function replaced by the mean coronagraphic intensity (linear): the
    # jackknife error is the batch-means error of the per-segment means of the frames
    rng = np.random.default_rng(8)
    n_steps, burn = 4000, 400
    acc = SegmentedExposure(burn, n_steps, 1 / 4000, lambda psf, coro: np.array([coro.mean()]))
    frames = []
    for k in range(burn, n_steps, 5):
        coro = rng.exponential(1.0, (4, 4))
        psf = np.ones((4, 4))
        acc.add(k, psf, coro)
        frames.append((k, coro.mean()))
    seg = acc.seg_steps
    means = {}
    for k, m in frames:
        means.setdefault(min((k - burn) // seg, acc.n_segments - 1), []).append(m)
    per = np.array([np.mean(v) for v in means.values()])
    expect = per.std(ddof=1) / math.sqrt(per.size)
    assert acc.n_segments == 9
    assert float(acc.contrast_stderr()[0]) == pytest.approx(expect, rel=1e-9)


def test_a_job_reports_its_errors_and_the_store_keeps_them(tmp_path, monkeypatch):
    from caosweep.config import SystemConfig, apply_overrides
    from caosweep.engine.loop import simulate
    from caosweep.store import hdf5
    from tests.conftest import SMALL_SYSTEM

    monkeypatch.setenv("CAOSWEEP_CACHE", str(tmp_path / "cache"))
    cfg = apply_overrides(SystemConfig(), dict(SMALL_SYSTEM, **{
        "run.duration_s": 0.35, "run.burn_in_s": 0.05, "run.stages": 2, "star.mag_I": 8.0}))
    r = simulate(cfg)
    assert r.status == "ok"
    assert r.n_segments == 3 and r.segment_s == pytest.approx(0.1)
    assert 0 < r.wfe_nm_stderr < 0.2 * r.wfe_nm
    assert r.contrast_stderr.shape == r.contrast.shape
    assert np.all(np.isfinite(r.contrast_stderr)) and np.all(r.contrast_stderr > 0)
    assert 0 < r.contrast_40mas_stderr < r.contrast_40mas
    # the store: a column beside wfe_nm, an array beside contrast
    rec = hdf5.record_from_result("k1", r)
    assert rec["wfe_nm_stderr"] == r.wfe_nm_stderr
    path = tmp_path / "r.h5"
    hdf5.create_file(path, {}, {}, {"key": ["k1"]})
    hdf5.append_records(path, [rec])
    t = hdf5.read_table(path)
    assert float(t["wfe_nm_stderr"].iloc[0]) == pytest.approx(r.wfe_nm_stderr)
    keys, arr = hdf5.read_array(path, "contrast_stderr")
    assert np.allclose(arr[0], r.contrast_stderr)


def test_paired_difference_cancels_the_common_part():
    # two series sharing a slow common fluctuation (the turbulence) plus small own noise:
    # the paired error of the WFE difference is far below the combined per-job errors
    rng = np.random.default_rng(9)
    common = ar1(4000, 0.995, 10.0, rng)
    a = 100 + common + rng.normal(0, 1, 4000)
    b = 90 + 0.9 * common + rng.normal(0, 1, 4000)
    paired = paired_wfe_difference_stderr_nm(a, b, 200)
    combined = math.hypot(wfe_stderr_nm(a * 1e-9, 200), wfe_stderr_nm(b * 1e-9, 200))
    assert 0 < paired < 0.3 * combined
    # independent series: the paired error is the combined one (within its scatter)
    c, d = 100 + ar1(4000, 0.5, 5, rng), 100 + ar1(4000, 0.5, 5, rng)
    p2 = paired_wfe_difference_stderr_nm(c, d, 200)
    c2 = math.hypot(wfe_stderr_nm(c * 1e-9, 200), wfe_stderr_nm(d * 1e-9, 200))
    assert 0.5 < p2 / c2 < 1.5
    assert math.isnan(paired_wfe_difference_stderr_nm(a, b[:-1], 200))
