"""The analytic tier's evaluation plumbing (issue 18's speed work): the numba kernels equal
their numpy forms bit for bit, the real-FFT images equal the full complex form to rounding,
and a job's record does not depend on what its worker ran before."""

import json

import numpy as np
import pytest
from conftest import SMALL_SYSTEM, small_spec_text

from caosweep.analytic import kernels as K
from caosweep.analytic import model
from caosweep.analytic import psf as psfm
from caosweep.analytic import temporal as tm
from caosweep.analytic.setup import geometry
from caosweep.analytic.temporal import Loops, make_tables
from caosweep.config import SystemConfig, apply_overrides


def _case(rng, shape=(6, 301)):
    """A table (some lines clipped at its ends) and line frequencies of 4 layers, one of
    weight 1 (the kernels skip that multiplication, as the numpy form did)."""
    tab = make_tables(Loops(1000.0, 4000.0, 0.4, 0.3, 2, 2), 700.0, points=2001)
    fx, fy = rng.uniform(-60, 60, (2,) + shape)
    vel = np.array([[10.0, 3.0], [-5.0, 12.0], [0.0, -8.0], [4.0, 4.0]])
    wl = np.array([0.5, 1.0, 0.3, 0.2])
    return tab, fx, fy, vel, wl


def test_interp_lines_equals_numpy_bit_for_bit(rng):
    tab, fx, fy, vel, wl = _case(rng)
    assert np.abs(fx * 10 + fy * 3).max() > tab.f_hz[-1]          # clipping exercised
    for name in ("h_stage1", "h_cao", "q1_cao", "q2", "m1"):
        y = getattr(tab, name)
        got = K.interp_lines(tab.f_hz, y, fx, fy, vel, wl)
        ref = K.interp_lines_reference(tab.f_hz, y, fx, fy, vel, wl)
        assert got.shape == (4,) + fx.shape
        assert np.array_equal(got, ref)
        # the Tables' own interpolation, per layer
        assert np.array_equal(got[1], tab(name, fx * vel[1, 0] + fy * vel[1, 1]))


def test_scatter_lines_equals_numpy_bit_for_bit(rng):
    tab, fx, fy, vel, wl = _case(rng, (500,))
    scale = rng.random(500)
    pos = np.sort(rng.choice(2000, 500, replace=False))
    base = rng.random((4, 40, 50))
    ref = base.copy()
    ref.reshape(4, -1)[:, pos] = K.interp_lines_reference(tab.f_hz, tab.h_stage1, fx, fy,
                                                          vel, wl) * scale
    got = base.copy()
    K.scatter_lines(tab.f_hz, tab.h_stage1, fx, fy, vel, wl, scale, pos, got)
    assert np.array_equal(got, ref)
    with pytest.raises(ValueError, match="C-contiguous"):
        K.scatter_lines(tab.f_hz, tab.h_stage1, fx, fy, vel, wl, scale, pos,
                        np.zeros((50, 40, 4)).T)


def test_alias_sum_and_pyramid_layers_equal_numpy_bit_for_bit(rng):
    tab, gx, gy, vel, wl = _case(rng, (24, 301))
    src = rng.random(gx.shape) * 1e-12
    ones = np.ones_like(wl)
    m1 = K.interp_lines_reference(tab.f_hz, tab.m1, gx, gy, vel, wl)
    q1 = K.interp_lines_reference(tab.f_hz, tab.q1_cao, gx, gy, vel, ones)
    ref = np.sum(src[None] * (m1 * q1), axis=(0, 1))
    assert np.array_equal(K.alias_sum(tab.f_hz, m1, tab.q1_cao, ones, gx, gy, vel, src), ref)
    in1 = rng.random(gx.shape) < 0.3
    h1 = K.interp_lines_reference(tab.f_hz, tab.h_stage1, gx, gy, vel, wl)
    q2 = K.interp_lines_reference(tab.f_hz, tab.q2, gx, gy, vel, ones)
    ref = np.sum(np.where(in1[None], h1, wl[:, None, None]) * q2, axis=0)
    got = K.pyramid_layers(tab.f_hz, tab.h_stage1, tab.q2, gx, gy, vel, wl, in1)
    assert np.array_equal(got, ref)


def test_mean_last_equals_numpy_bit_for_bit(rng):
    x = rng.random((9, 81, 81, 16)) * 10.0 ** rng.uniform(-20, 0, (9, 81, 81, 16))
    assert np.array_equal(K.mean_last(x), x.mean(-1))
    y = rng.random((5, 7))                        # not 16 points: numpy itself
    assert np.array_equal(K.mean_last(y), y.mean(-1))
    z = x[:, ::2]                                 # not C-contiguous: numpy itself
    assert np.array_equal(K.mean_last(z), z.mean(-1))


def small(**over):
    return apply_overrides(SystemConfig(), {**SMALL_SYSTEM, "run.duration_s": 0.3,
                                            "run.burn_in_s": 0.1, **over})


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("analytic-speed-cache")


def test_images_equal_the_full_complex_form(cache):
    """psf.images (real FFTs, crop only) against psf.images_reference (the full complex
    form used before) for a CAO and a stage-1 residual: PSF and coronagraphic image within
    1e-12 of their maxima, B(0) within 1e-13."""
    for over in ({"run.stages": 2, "star.mag_I": 8.0}, {"run.stages": 1, "star.mag_I": 5.0}):
        cfg = small(**over)
        geo = geometry(cfg, cache)
        res = model.residual(cfg, geo)
        args = (res.w_final, res.df_cpm, cfg.science.wavelength_m, geo)
        (p, c, b), (p0, c0, b0) = psfm.images(*args), psfm.images_reference(*args)
        assert p.shape == p0.shape == c.shape == c0.shape
        np.testing.assert_allclose(p, p0, rtol=0, atol=1e-12 * p0.max())
        np.testing.assert_allclose(c, c0, rtol=0, atol=1e-12 * c0.max())
        assert b == pytest.approx(b0, rel=1e-13)


def _fresh():
    for d in (model._MEMO, model._LINES, model._STAGE1_MEMO, tm._KEPT, psfm._PUPIL_MEMO):
        d.clear()


def test_records_identical_in_a_fresh_and_a_reused_worker(cache):
    """The sweep worker's entry point (executor.run_batch) on the analytic jobs of a small
    spec: each record equal in every number, bit for bit, whether its worker starts fresh
    (nothing kept) or has run the spec's other jobs before (kept grid, regions, lines,
    stage-1 parts, temporal responses, pupil transforms)."""
    from caosweep.sweep.executor import run_batch
    from caosweep.sweep.expand import grid_jobs
    from caosweep.sweep.spec import parse_spec_text

    spec = parse_spec_text(small_spec_text(
        axes='mag = [5.0, 9.0]\nstages = [1, 2]\ngain2 = [0.3, 0.6]',
        extra_sweep='fidelity = "analytic"'))
    jobs = grid_jobs(spec)
    assert len(jobs) >= 6
    cfgs = tuple(j.config.to_json() for j in jobs)
    keys = tuple(j.key for j in jobs)
    fresh = []
    for c, k in zip(cfgs, keys):
        _fresh()
        fresh.extend(run_batch((c,), (k,), str(cache)))
    _fresh()
    reused = run_batch(cfgs, keys, str(cache)) + run_batch(cfgs[::-1], keys[::-1], str(cache))
    by_key = {r["key"]: r for r in reused[len(jobs):]}
    assert any(r["status"] == "ok" for r in fresh)
    for a, b, c in zip(fresh, reused[:len(jobs)], (by_key[k] for k in keys)):
        assert a["key"] == b["key"] == c["key"]
        assert set(a) == set(b) == set(c)
        for name, v in a.items():
            if name == "wall_s":
                continue
            for other in (b, c):
                w = other[name]
                if isinstance(v, np.ndarray) or isinstance(w, np.ndarray):
                    assert np.array_equal(np.asarray(v), np.asarray(w), equal_nan=True), name
                elif isinstance(v, float):
                    assert (v == w) or (np.isnan(v) and np.isnan(w)), name
                else:
                    assert json.dumps(v, default=str) == json.dumps(w, default=str), name
