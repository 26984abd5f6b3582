"""Sweep specs, expansion, keys and seeds, the executor's crash safety and resume."""

import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from conftest import run_cli, small_spec_text

from caosweep.store.hdf5 import read_table
from caosweep.sweep.executor import SweepRunner
from caosweep.sweep.expand import flux_point, grid_jobs, job_seed, search1_jobs
from caosweep.sweep.spec import SpecError, load_spec, parse_spec_text


def write(tmp_path, text, name="spec.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# ---- spec validation --------------------------------------------------------------

@pytest.mark.parametrize("text,needle", [
    ("[sweep]\nname = 'x'\n[axes]\nmag = []\n", "axes.mag: must be a non-empty list"),
    ("[sweep]\nname = 'x'\n[axes]\nmag = [3, 'a']\n", "axes.mag: must be a list of numbers"),
    ("[sweep]\nname = 'x'\n[axes]\nsplit = [1.5]\n", "axes.split: values must be <= 1"),
    ("[sweep]\nname = 'x'\n[axes]\nfoo = [1]\n", "axes.foo: unknown axis"),
    ("[sweep]\nnme = 'x'\n", "sweep.nme: unknown key"),
    ("[sweep]\nname = 'x'\nduration_s = -1\n", "sweep.duration_s: must be a number in (0"),
    ("[sweep]\nname = 'x'\n[system]\nstage2.ron_e = -1\n",
     "system.stage2.ron_e: must be >= 0, got -1"),
    ("[sweep]\nname = 'x'\n[system]\nstage9.x = 1\n", "system.stage9.x: unknown key"),
    ("[sweep]\nname = 'x'\n[axes]\nstages = [3]\n", "axes.stages: values must be"),
    ("[sweep]\nname = 'x'\n[axes]\ngain1 = [0.5]\ngain1_factor = [1.0]\n", "not both"),
    ("[sweep]\nname = 'x'\n[axes]\nbeam = ['prism']\n", "axes.beam: values must be"),
    ("[sweep\nname = 'x'\n", "TOML syntax error"),
    ("[sweep]\nname = 'x'\noutputs = ['budget', 'psd']\n",
     "sweep.outputs: must be a list of ['budget', 'optical_gains', 'speckle'], got"),
])
def test_bad_specs_name_file_and_key(tmp_path, text, needle):
    p = write(tmp_path, text)
    with pytest.raises(SpecError) as e:
        load_spec(p)
    msg = str(e.value)
    assert msg.startswith(str(p)) and needle in msg and "\n" not in msg


def test_missing_spec_file(tmp_path):
    with pytest.raises(SpecError, match="no such spec file"):
        load_spec(tmp_path / "nope.toml")


def test_cli_bad_spec_exit_2_one_line_and_results_untouched(tmp_path):
    out = tmp_path / "r.h5"
    out.write_bytes(b"precious")
    p = write(tmp_path, "[sweep]\nname = 'x'\n[axes]\nmag = []\n")
    r = run_cli(["run", p, "--out", out])
    assert r.code == 2
    assert len(r.err.strip().splitlines()) == 1 and "axes.mag" in r.err
    assert "Traceback" not in r.err
    assert out.read_bytes() == b"precious"


# ---- expansion ----------------------------------------------------------------------

def test_expansion_order_keys_and_seeds():
    spec = parse_spec_text(small_spec_text(axes="mag = [3.0, 5.0]\nr0 = [0.1, 0.157]\n"
                                                "stages = [1, 2]"))
    jobs = grid_jobs(spec)
    assert len(jobs) == 8
    assert [j.params["stages"] for j in jobs[:2]] == [1, 2]          # last axis fastest
    assert jobs[0].params["mag"] == 3.0 and jobs[-1].params["mag"] == 5.0
    assert len({j.key for j in jobs}) == 8
    again = grid_jobs(parse_spec_text(small_spec_text(axes="mag = [3.0, 5.0]\n"
                                                           "r0 = [0.1, 0.157]\n"
                                                           "stages = [1, 2]")))
    assert [j.key for j in jobs] == [j.key for j in again]
    # common random numbers: one seed for every job of the sweep, from the root seed
    assert {j.seed for j in jobs} == {job_seed(5)}
    assert job_seed(5) != job_seed(6)
    # a changed parameter changes the key
    other = grid_jobs(parse_spec_text(small_spec_text(axes="mag = [3.0, 5.5]\n"
                                                           "r0 = [0.1, 0.157]\n"
                                                           "stages = [1, 2]")))
    assert jobs[0].key == other[0].key and jobs[-1].key != other[-1].key


# ---- running ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def env_cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep-cache")
    os.environ["CAOSWEEP_CACHE"] = str(d)
    return d


def test_sequential_and_parallel_give_identical_results(tmp_path, env_cache):
    spec = parse_spec_text(small_spec_text(), str(tmp_path / "s.toml"))
    a = tmp_path / "a.h5"
    b = tmp_path / "b.h5"
    SweepRunner(spec, a, n_jobs=1).run()
    SweepRunner(spec, b, n_jobs=2, backend="loky").run()
    ta = read_table(a).sort_values("key").reset_index(drop=True)
    tb = read_table(b).sort_values("key").reset_index(drop=True)
    assert list(ta["key"]) == list(tb["key"])
    for col in ("wfe_nm", "wfe_stage1_nm", "contrast_40mas", "seed"):
        assert np.array_equal(ta[col].to_numpy(), tb[col].to_numpy(), equal_nan=True), col
    with h5py.File(a) as f:
        assert f.attrs["schema_version"] == 1 and "spec_text" in f.attrs
        assert f["results/contrast"].shape[0] == 4


def test_resume_skips_finished_and_changed_spec_is_refused(tmp_path, env_cache):
    spec = parse_spec_text(small_spec_text(), str(tmp_path / "s.toml"))
    out = tmp_path / "r.h5"
    p1 = SweepRunner(spec, out, n_jobs=1).run()
    p2 = SweepRunner(spec, out, n_jobs=1).run()
    assert p1.skipped == 0 and p2.skipped == 4
    assert len(read_table(out)) == 4
    with h5py.File(out) as f:
        assert f["results/key"].shape[0] == 4                   # nothing appended twice
    changed = parse_spec_text(small_spec_text(axes="mag = [4.0]\nstages = [1, 2]"),
                              str(tmp_path / "s.toml"))
    with pytest.raises(SpecError, match="--force-new"):
        SweepRunner(changed, out, n_jobs=1).run()
    SweepRunner(changed, out, n_jobs=1, force_new=True).run()
    assert len(read_table(out)) == 2
    assert list(tmp_path.glob("r.h5.bak-*"))                     # old results kept


def test_corrupted_results_file_is_rebuilt_from_parts(tmp_path, env_cache):
    spec = parse_spec_text(small_spec_text(), str(tmp_path / "s.toml"))
    out = tmp_path / "r.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    before = read_table(out).sort_values("key")
    data = out.read_bytes()
    out.write_bytes(data[: len(data) // 3])                      # truncated file
    p = SweepRunner(spec, out, n_jobs=1).run()
    assert p.skipped == 4
    after = read_table(out).sort_values("key")
    assert np.array_equal(before["wfe_nm"].to_numpy(), after["wfe_nm"].to_numpy())


def test_a_job_that_raises_is_recorded_and_others_finish(tmp_path, env_cache, monkeypatch):
    import caosweep.engine.loop as loop

    real = loop.simulate_batch

    def flaky(cfgs, **kw):
        if any(cfg.star.mag_I == 9.0 and cfg.run.stages == 2 for cfg in cfgs):
            raise RuntimeError("boom")
        return real(cfgs, **kw)

    # the failing job's batch fails; its jobs are then run alone and only it fails
    monkeypatch.setattr(loop, "simulate_batch", flaky)
    spec = parse_spec_text(small_spec_text(), str(tmp_path / "s.toml"))
    out = tmp_path / "r.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    t = read_table(out)
    bad = t[(t["mag"] == 9.0) & (t["stages"] == 2)]
    assert list(bad["status"]) == ["failed"] and "boom" in bad["message"].iloc[0]
    assert (t[~t.index.isin(bad.index)]["status"] == "ok").all()


def test_sigkill_mid_sweep_then_resume_loses_nothing(tmp_path, env_cache):
    spec_path = write(tmp_path, small_spec_text(axes="mag = [3.0, 5.0, 7.0, 9.0]\n"
                                                     "stages = [1, 2]", duration=0.05))
    out = tmp_path / "r.h5"
    args = ["run", str(spec_path), "--out", str(out), "--jobs", "1", "-q"]
    # a real process: the test kills it (SIGKILL) in the middle of the sweep
    proc = subprocess.Popen([sys.executable, "-m", "caosweep", *args], start_new_session=True)
    parts = tmp_path / "r.parts"
    deadline = time.time() + 300
    while time.time() < deadline and len(list(parts.glob("*.npz"))) < 2:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    n_parts = len(list(parts.glob("*.npz")))
    assert 2 <= n_parts < 8
    r = run_cli(args)                             # the resume, in this process
    assert r.code == 0, r.err
    t = read_table(out)
    assert len(t) == 8 and (t["status"] == "ok").all()
    with h5py.File(out) as f:
        keys = [k.decode() if isinstance(k, bytes) else k for k in f["results/key"][:]]
    assert len(keys) == len(set(keys)) == 8


def test_optional_outputs_speckle_and_optical_gains_are_stored_and_reported(tmp_path,
                                                                            env_cache):
    from caosweep.report import build_report

    text = small_spec_text(axes="mag = [5.0]\nstages = [1, 2]", duration=0.06,
                           extra_sweep='outputs = ["speckle", "optical_gains"]')
    spec = parse_spec_text(text, str(tmp_path / "s.toml"))
    out = tmp_path / "r.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    t = read_table(out).sort_values("stages")
    assert (t["status"] == "ok").all()
    with h5py.File(out) as f:
        r = f["results"]
        lag = r["speckle_lag_s"][:]
        assert r["speckle_corr"].shape[1:] == (3, lag.size)
        corr = r["speckle_corr"][:]
        assert np.allclose(corr[:, :, 0], 1.0)           # zero-lag autocorrelation
        assert np.all(np.isfinite(r["decorrelation_time_s"][:]))
        og = r["optical_gains"][:]
    keys = list(t["key"])
    with h5py.File(out) as f:
        rows = [k.decode() if isinstance(k, bytes) else k for k in f["results/key"][:]]
    og_cao = og[rows.index(keys[1])]
    assert np.all(np.isnan(og[rows.index(keys[0])]))    # stage 1 alone: no pyramid
    assert np.all((og_cao > 0) & (og_cao <= 1.05))
    assert 0 < t["optical_gain_mean"].iloc[1] <= 1.05
    build_report(out, tmp_path / "rep")
    html = (tmp_path / "rep" / "index.html").read_text()
    assert "speckle.png" in html and "optical_gains.png" in html


def test_budget_output_is_stored_per_flux_point_and_reported(tmp_path, env_cache):
    """outputs = ["budget"]: after the grid, one budget job per flux point and section
    (stage 1 alone, CAO) with the best grid job's gains; its terms are stored as plain
    arrays in /results (one row per term of BUDGET_TERMS), the report draws them, and a
    second run finds everything done (resume: same budget keys)."""
    from caosweep.engine.budget import TERMS
    from caosweep.report import build_report
    from caosweep.store.hdf5 import BUDGET_ARRAYS, BUDGET_TERMS

    assert BUDGET_TERMS == ("total", *TERMS, "quadrature_sum")
    text = small_spec_text(axes="mag = [5.0]\ngain2 = [0.3, 0.6]\nstages = [2]",
                           duration=0.02, extra_sweep='outputs = ["budget"]')
    spec = parse_spec_text(text, str(tmp_path / "s.toml"))
    out = tmp_path / "r.h5"
    prog = SweepRunner(spec, out, n_jobs=1).run()
    assert prog.total == prog.done == 4
    t = read_table(out)
    assert (t["status"] == "ok").all(), t["message"].tolist()
    grid, bud = t[t["kind"] == "grid"], t[t["kind"] == "budget"]
    assert sorted(bud["stages"]) == [1, 2]
    best = grid.loc[grid["wfe_nm"].idxmin()]
    assert (bud["gain1"] == best["gain1"]).all()
    assert bud.loc[bud["stages"] == 2, "gain2"].item() == best["gain2"]
    assert not set(bud["key"]) & set(grid["key"])
    with h5py.File(out) as f:
        r = f["results"]
        rows = [k.decode() for k in r["key"][:]]
        n_sep = r["budget_separation_lambda_d"].shape[0]
        assert [s.decode() for s in r["budget_terms"][:]] == list(BUDGET_TERMS)
        assert h5py.check_string_dtype(r["budget_terms"].dtype).encoding == "utf-8"
        assert r["budget_wfe_nm"].shape == (4, 6) and r["budget_contrast"].shape == (4, 6,
                                                                                     n_sep)
        assert r["budget_decorrelation_time_s"].shape == (4, 6, 3)
        assert r["budget_runs_wfe_nm"].shape == (4, 3)
        assert all(r[n].dtype == np.float64 for n in BUDGET_ARRAYS)
        w = r["budget_wfe_nm"][:]
        for key in grid["key"]:
            assert np.isnan(w[rows.index(key)]).all()
        for _, row in bud.iterrows():
            wb = w[rows.index(row["key"])]
            assert np.all(wb[:5] >= 0) and wb[0] > 0
            assert wb[-1] == pytest.approx(np.sqrt(np.sum(wb[1:5] ** 2)))
            assert row["wfe_nm"] == wb[0]
    rep = build_report(out, tmp_path / "rep")
    assert "budget" in [f.name for f in rep.figures]
    assert "budget.png" in (tmp_path / "rep" / "index.html").read_text()
    csv = (tmp_path / "rep" / "budget.csv").read_text().splitlines()
    assert len(csv) == 1 + 2 * len(BUDGET_TERMS)
    again = SweepRunner(spec, out, n_jobs=1).run()
    assert again.skipped == 4 and len(read_table(out)) == 4


def test_jobs_sharing_a_key_run_once(tmp_path, env_cache):
    """Stage-1-alone jobs ignore gain2: across a gain2 axis they are one simulation."""
    spec = parse_spec_text(small_spec_text(axes="mag = [5.0]\ngain2 = [0.3, 0.6]\n"
                                                "stages = [1, 2]"), str(tmp_path / "s.toml"))
    jobs = grid_jobs(spec)
    assert len(jobs) == 4 and len({j.key for j in jobs}) == 3
    out = tmp_path / "r.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    with h5py.File(out) as f:
        keys = [k.decode() if isinstance(k, bytes) else k for k in f["results/key"][:]]
    assert len(keys) == len(set(keys)) == 3
    t = read_table(out)
    assert len(t) == 4 and (t["status"] == "ok").all()


def test_factor_sweep_without_any_stable_search_falls_back_to_lowest_gain(tmp_path, env_cache,
                                                                          monkeypatch):
    import caosweep.engine.loop as loop

    real = loop.simulate_batch

    def no_stage1_alone(cfgs, **kw):
        if any(cfg.run.stages == 1 for cfg in cfgs):
            raise RuntimeError("unstable")
        return real(cfgs, **kw)

    monkeypatch.setattr(loop, "simulate_batch", no_stage1_alone)
    spec = parse_spec_text(small_spec_text(axes="mag = [5.0]\ngain1_factor = [1.0]\n"
                                                "stages = [2]",
                                           extra_sweep="gain_search1 = [0.2, 0.4]"),
                           str(tmp_path / "s.toml"))
    out = tmp_path / "r.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    t = read_table(out)
    grid = t[t["kind"] == "grid"]
    assert len(grid) == 1 and grid["status"].iloc[0] == "ok"
    assert grid["gain1"].iloc[0] == pytest.approx(0.2)
    assert (t[t["kind"] == "search1"]["status"] == "failed").all()


def test_batches_change_no_number_and_group_by_turbulence(tmp_path, env_cache):
    """--batch 4 (jobs sharing a turbulence run in lock step) gives the file --batch 1
    gives, bit for bit; batches never mix turbulences."""
    from caosweep.engine.loop import turbulence_group
    from caosweep.sweep.executor import make_batches

    spec = parse_spec_text(small_spec_text(axes="mag = [4.0, 9.0]\nr0 = [0.1, 0.157]\n"
                                                "stages = [1, 2]"), str(tmp_path / "s.toml"))
    runner = SweepRunner(spec, tmp_path / "x.h5")
    jobs = runner.planned_jobs()
    batches = make_batches(jobs, 4, 1)
    assert sorted(len(b) for b in batches) == [4, 4]
    assert all(len({turbulence_group(j.config) for j in b}) == 1 for b in batches)
    assert max(len(b) for b in make_batches(jobs, 4, 8)) == 1      # keep 8 workers busy
    files = {}
    for n in (1, 4):
        files[n] = tmp_path / f"b{n}.h5"
        SweepRunner(spec, files[n], n_jobs=1, batch_size=n).run()
    with h5py.File(files[1]) as a, h5py.File(files[4]) as b:
        ka, kb = list(a["results/key"][:]), list(b["results/key"][:])
        ia, ib = np.argsort(ka), np.argsort(kb)
        assert sorted(ka) == sorted(kb) and len(ka) == 8
        for name in ("wfe_nm", "wfe_stage1_nm", "contrast", "psf", "wfe_series_nm"):
            assert np.array_equal(a["results"][name][:][ia], b["results"][name][:][ib],
                                  equal_nan=True), name


def test_fast_fidelity_sweep_runs_end_to_end(tmp_path, env_cache):
    spec = parse_spec_text(small_spec_text(axes="mag = [4.0]\nstages = [2]",
                                           extra_sweep='fidelity = "fast"'),
                           str(tmp_path / "s.toml"))
    assert spec.base.run.fidelity == "fast"
    out = tmp_path / "f.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    t = read_table(out)
    assert list(t["status"]) == ["ok"]
    from caosweep.store.hdf5 import read_attrs

    assert read_attrs(out)["fidelity"] == "fast"
    with pytest.raises(SpecError, match="sweep.fidelity"):
        parse_spec_text(small_spec_text(extra_sweep='fidelity = "quick"'), "s.toml")


def test_fast_sweeps_run_shorter_gain_searches_only():
    text = small_spec_text(axes="mag = [4.0]\ngain1_factor = [1.0]\ngain2_factor = [1.0]",
                           duration=0.5,
                           extra_sweep='fidelity = "fast"\nsearch_duration_s = 0.1')
    spec = parse_spec_text(text, "s.toml")
    s1 = search1_jobs(spec, 0)
    assert s1 and all(j.config.run.duration_s == 0.1 for j in s1)
    assert all(j.config.run.burn_in_s == 0.005 for j in s1)
    grid = grid_jobs(spec, {flux_point(s1[0].params): 0.3}, {flux_point(s1[0].params): 0.4})
    assert [j.config.run.duration_s for j in grid] == [0.5]
    physical = parse_spec_text(text.replace('fidelity = "fast"\nsearch_duration_s = 0.1', ""),
                               "s.toml")
    assert all(j.config.run.duration_s == 0.5 for j in search1_jobs(physical, 0))
    # an explicit sweep.search_duration_s holds for any fidelity
    short = parse_spec_text(text.replace('fidelity = "fast"', ""), "s.toml")
    assert all(j.config.run.duration_s == 0.1 for j in search1_jobs(short, 0))


def test_search_duration_is_a_sweep_setting_and_old_system_keys_warn_in_one_line():
    """sweep.search_duration_s / sweep.fidelity are the sweep's; the same keys in [system]
    (an earlier layout) are read with one ConfigWarning line naming file, key, new place."""
    import warnings

    from caosweep.config import ConfigWarning

    axes = "mag = [4.0]\ngain1_factor = [1.0]\ngain2_factor = [1.0]"
    new = parse_spec_text(small_spec_text(axes=axes, duration=0.5, extra_sweep=(
        'fidelity = "fast"\nsearch_duration_s = 0.1')), "s.toml")
    old_text = small_spec_text(axes=axes, duration=0.5).replace(
        "[system]\n", '[system]\nfast.search_duration_s = 0.1\nrun.fidelity = "fast"\n')
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        old = parse_spec_text(old_text, "old.toml")
    msgs = [str(x.message) for x in w if issubclass(x.category, ConfigWarning)]
    assert msgs == [
        "old.toml: system.run.fidelity: deprecated, set sweep.fidelity instead (read as "
        "sweep.fidelity = 'fast')",
        "old.toml: system.fast.search_duration_s: deprecated, set sweep.search_duration_s "
        "instead (read as sweep.search_duration_s = 0.1)"]
    assert (old.fidelity, old.search_duration) == (new.fidelity, new.search_duration) \
        == ("fast", 0.1)
    assert [j.key for j in search1_jobs(old, 0)] == [j.key for j in search1_jobs(new, 0)]
    # the physical path: searches as long as the grid jobs unless the spec says otherwise
    phys = parse_spec_text(small_spec_text(axes=axes, duration=0.5), "s.toml")
    assert phys.search_duration is None
    assert all(j.config.run.duration_s == 0.5 for j in search1_jobs(phys, 0))
    for bad in ("search_duration_s = 0", 'search_duration_s = "long"'):
        with pytest.raises(SpecError, match=r"^s.toml: sweep.search_duration_s: must be a "
                                            r"number in \(0, 3600\]"):
            parse_spec_text(small_spec_text(extra_sweep=bad), "s.toml")
    with pytest.raises(SpecError, match="system.fast.search_duration_s: set it with "
                                        "sweep.search_duration_s only"):
        parse_spec_text(small_spec_text(extra_sweep="search_duration_s = 0.2").replace(
            "[system]\n", "[system]\nfast.search_duration_s = 0.1\n"), "s.toml")


def test_old_flat_stage_keys_in_a_spec_warn_and_give_the_same_jobs():
    import warnings

    from caosweep.config import ConfigWarning

    new = parse_spec_text(small_spec_text().replace(
        "[system]\n", '[system]\nstage1.sh.centroid = "cog"\n'), "s.toml")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        old = parse_spec_text(small_spec_text().replace(
            "[system]\n", '[system]\nstage1.sh_centroid = "cog"\n'), "old.toml")
    msgs = [str(x.message) for x in w if issubclass(x.category, ConfigWarning)]
    assert msgs == ["old.toml: system.stage1.sh_centroid: renamed system.stage1.sh.centroid "
                    "(the old name is read for now)"]
    assert [j.key for j in grid_jobs(old)] == [j.key for j in grid_jobs(new)]
    nested = parse_spec_text(small_spec_text() + '[system.stage1.sh]\ncentroid = "cog"\n',
                             "s.toml")                  # a sensor section as a TOML table
    assert [j.key for j in grid_jobs(nested)] == [j.key for j in grid_jobs(new)]
    assert nested.base.stage1.sh.centroid == "cog"
    with pytest.raises(SpecError, match=r"^s.toml: system.stage2.sh.nyquist: only for "
                                        r"stage2.wfs = 'shack-hartmann', got stage2.wfs = "
                                        r"'pyramid'$"), pytest.warns(ConfigWarning):
        parse_spec_text(small_spec_text().replace("[system]\n", "[system]\nstage2.sh_nyquist"
                                                  " = 3\n"), "s.toml")


def test_fidelity_option_overrides_the_spec_and_is_recorded(tmp_path):
    from caosweep.sweep.spec import with_fidelity

    (tmp_path / "s.toml").write_text(small_spec_text(axes="mag = [4.0]\nstages = [2]"))
    spec = load_spec(tmp_path / "s.toml")
    fast = with_fidelity(spec, "fast")
    assert (fast.fidelity, fast.base.run.fidelity) == ("fast", "fast")
    assert all(j.config.run.fidelity == "fast" for j in grid_jobs(fast))
    assert SweepRunner(fast, tmp_path / "f.h5")._attrs()["fidelity"] == "fast"
    from caosweep.sweep.executor import spec_fingerprint

    assert spec_fingerprint(fast) != spec_fingerprint(spec)  # a file is not mixed
    with pytest.raises(SpecError, match=r"^--fidelity: must be one of physical, fast, "
                                        r"analytic, got 'quick'$"):
        with_fidelity(spec, "quick")
    code, out, err = run_cli(["run", str(tmp_path / "s.toml"), "--fidelity", "quick",
                              "--dry-run"])
    assert code == 2 and err.strip() == ("cao-sweep: error: --fidelity: must be one of "
                                         "physical, fast, analytic, got 'quick'")


def test_one_parameter_table_drives_expansion_columns_and_units():
    from caosweep.params import AXES, PARAMS, UNITS, config_overrides, params_of_config
    from caosweep.store.hdf5 import PARAMETER_UNITS
    from caosweep.store.xarray_view import PARAMETERS
    from caosweep.sweep.executor import JOB_COLUMNS
    from caosweep.sweep.spec import AXES_ORDER

    assert AXES_ORDER == AXES == ("mag", "r0", "split", "beam", "gain1", "gain2",
                                  "gain1_factor", "gain2_factor", "stages", "controller2")
    # the column names of existing results files stay (controller2, issue 22, appended)
    assert JOB_COLUMNS == ("key", "index", "kind", "seed", "mag", "r0", "beam", "split",
                           "gain1", "gain2", "stages", "gain1_factor", "gain2_factor",
                           "controller2")
    assert set(PARAMETERS) == set(JOB_COLUMNS[3:]) and PARAMETER_UNITS == UNITS
    assert set(JOB_COLUMNS[4:]) == set(PARAMS)
    assert UNITS["r0"] == "m" and PARAMS["r0"].config_key == "atmosphere.r0_m"
    assert PARAMS["r0"].option == "--r0"
    spec = parse_spec_text(small_spec_text(axes="r0 = [0.1, 0.2]\nstages = [1, 2]"), "s.toml")
    for j in grid_jobs(spec):
        # every job's configuration holds the job's parameters under their config keys
        got = params_of_config(j.config)
        assert got == {n: j.params[n] for n in got}, (got, j.params)
        assert set(config_overrides(j.params)) == {p.config_key for p in PARAMS.values()
                                                   if p.config_key}
