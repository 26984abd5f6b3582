"""sweep.gainsearch: bounded gain searches and the stage-2 rate choice inside a sweep."""

import math
import os

import numpy as np
import pytest

from caosweep.store.hdf5 import read_table
from caosweep.store.heatmaps import read_heatmaps, read_optima, read_optima_evaluations
from caosweep.sweep.executor import SweepRunner, spec_fingerprint
from caosweep.sweep.optimize import n_evaluations
from caosweep.sweep.spec import SpecError, parse_spec_text
from tests.conftest import small_spec_text


@pytest.fixture(scope="module")
def env_cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("gainsearch-cache")
    old = os.environ.get("CAOSWEEP_CACHE")
    os.environ["CAOSWEEP_CACHE"] = str(d)
    yield d
    if old is None:
        os.environ.pop("CAOSWEEP_CACHE", None)
    else:
        os.environ["CAOSWEEP_CACHE"] = old


def test_spec_keys_and_errors():
    s = parse_spec_text(small_spec_text(extra_sweep='gain_optimizer = "bounded"\n'
                                                    'gain_max2 = 0.8\nrate_search2 = [4000, 2000]'))
    assert s.gain_optimizer == "bounded" and s.gain_max2 == 0.8
    assert s.rate_search2 == (4000.0, 2000.0)
    # the default optimiser (issue 19): "analytic", or "grid" when the spec gives the lists
    plain = parse_spec_text(small_spec_text())
    assert plain.gain_optimizer == "analytic"
    assert plain.search_options() == {"gain_optimizer": "analytic"}
    explicit = parse_spec_text(small_spec_text(extra_sweep='gain_optimizer = "analytic"'))
    assert spec_fingerprint(explicit) == spec_fingerprint(plain)
    for lists in ("gain_search1 = [0.2, 0.4]", "gain_search2 = [0.3]",
                  'gain_search1 = [0.2]\ngain_search2 = [0.3]\ngain_optimizer = "grid"'):
        grid = parse_spec_text(small_spec_text(extra_sweep=lists))
        assert grid.gain_optimizer == "grid"
        assert grid.search_options() == {}        # grid specs keep their fingerprint
        assert spec_fingerprint(grid) != spec_fingerprint(s)
    both = parse_spec_text(small_spec_text(extra_sweep='gain_search1 = [0.2]\n'
                                                       'gain_optimizer = "bounded"'))
    assert both.gain_optimizer == "bounded"
    for bad, key in (('gain_optimizer = "nelder"', "sweep.gain_optimizer"),
                     ("gain_max1 = 0", "sweep.gain_max1"), ("gain_xtol = 1.0", "sweep.gain_xtol"),
                     ("rate_search2 = [2500]", "sweep.rate_search2")):
        with pytest.raises(SpecError, match=key):
            parse_spec_text(small_spec_text(extra_sweep=bad), "s.toml")


def test_bounded_search_with_rates(tmp_path, env_cache):
    spec = parse_spec_text(small_spec_text(
        axes="mag = [6.0]\ngain1_factor = [1.0]\ngain2_factor = [1.0]\nstages = [1, 2]",
        duration=0.04,
        extra_sweep='gain_optimizer = "bounded"\ngain_xtol = 0.2\nrate_search2 = [4000, 2000]'),
        str(tmp_path / "s.toml"))
    out = tmp_path / "r.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    t = read_table(out)
    n1 = n_evaluations(0, 1, 0.2)
    assert (t["kind"] == "search1").sum() == n1
    assert (t["kind"] == "search2").sum() == 2 * n1          # one search per rate
    opt = read_optima(out)
    assert len(opt) == 1
    row = opt.iloc[0]
    assert row["rate2_opt"] in (4000.0, 2000.0)
    assert row["n_eval1"] == n1 and row["n_eval2"] == 2 * n1
    ev = read_optima_evaluations(out)
    # every searched point plus the derived "stage 2 off" point at the configured rate
    assert len(ev) == 3 * n1 + 1
    off = ev[(ev["stage"] == 2) & (ev["gain"] == 0.0)]
    assert len(off) == 1 and (off["key"] == "").all() and off["rate2_hz"].iloc[0] == 4000
    st1 = read_table(out)
    st1 = st1[(st1["kind"] == "search1") & (st1["gain1"] == row["gain1_opt"])]
    assert off["wfe_nm"].iloc[0] == pytest.approx(float(st1["wfe_stage1_nm"].iloc[0]))
    s2 = ev[ev["stage"] == 2]
    assert row["wfe_opt_nm"] == pytest.approx(s2["wfe_nm"].min())
    # the grid CAO job runs at the chosen rate and gain; the stage-1 one at the base rate
    grid = t[t["kind"] == "grid"]
    cao = grid[grid["stages"] == 2].iloc[0]
    assert cao["gain2"] == pytest.approx(row["gain2_opt"])
    assert cao["rate2"] == row["rate2_opt"]
    assert grid[grid["stages"] == 1].iloc[0]["rate2"] == 4000.0
    if row["gain2_opt"] > 0:
        assert cao["wfe_nm"] == pytest.approx(row["wfe_opt_nm"])
    hm = read_heatmaps(out)
    assert "rate2_opt" in hm.maps and "wfe_nm_stderr" in hm.maps
    # the report draws every evaluated point
    from caosweep.report import build_report

    rep = build_report(out, tmp_path / "rep")
    assert "gain_searches" in {f.name for f in rep.figures}
    # resumed: the searches replay on the finished jobs and run nothing new
    n_rows = len(t)
    prog = SweepRunner(spec, out, n_jobs=1).run()
    assert prog.skipped == prog.done and len(read_table(out)) == n_rows


@pytest.mark.parametrize("mag,optimizer", [(3.0, None), (7.0, None), (10.0, None),
                                           (12.0, None), (10.0, "bounded"),
                                           (12.0, "bounded")])
def test_optimised_cao_never_worse_than_stage1_alone(tmp_path, env_cache, mag, optimizer):
    """At the same split, the CAO with its searched gains is at or below stage 1 alone
    within the stated error (gain 0 = stage 2 off is one of the candidates), with the
    default optimiser (None: no gain_optimizer, i.e. "analytic") and the bounded one."""
    opt = f'gain_optimizer = "{optimizer}"\n' if optimizer else ""
    spec = parse_spec_text(small_spec_text(
        axes=f"mag = [{mag}]\ngain1_factor = [1.0]\ngain2_factor = [1.0]\nstages = [1, 2]",
        duration=0.06, extra_sweep=f'{opt}gain_xtol = 0.15'), str(tmp_path / "s.toml"))
    assert spec.gain_optimizer == (optimizer or "analytic")
    out = tmp_path / "r.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    t = read_table(out)
    grid = t[t["kind"] == "grid"].set_index("stages")
    w1, w2 = float(grid.loc[1, "wfe_nm"]), float(grid.loc[2, "wfe_nm"])
    se = float(np.nan_to_num(grid.loc[2, "wfe_nm_stderr"])) + \
        float(np.nan_to_num(grid.loc[1, "wfe_nm_stderr"]))
    assert math.isfinite(w1) and math.isfinite(w2)
    assert w2 <= w1 + 2 * se


def test_joint_optimum_by_coordinate_descent(tmp_path, env_cache):
    spec = parse_spec_text(small_spec_text(
        axes="mag = [6.0]\ngain1_factor = [1.0]\ngain2_factor = [1.0]\nstages = [2]",
        duration=0.04,
        extra_sweep='gain_optimizer = "bounded"\ngain_xtol = 0.3\njoint_gains = true'),
        str(tmp_path / "s.toml"))
    out = tmp_path / "j.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    n = n_evaluations(0, 1, 0.3)
    t = read_table(out)
    assert (t["kind"] == "joint").sum() == 2 * n
    row = read_optima(out).iloc[0]
    ev = read_optima_evaluations(out)
    joint = ev[ev["search"] == "joint"]
    assert len(joint) == 2 * n
    # the joint optimum is the best CAO point seen, never worse than the individual one
    assert row["wfe_joint_nm"] <= row["wfe_opt_nm"]
    assert row["wfe_joint_nm"] == pytest.approx(min(joint["wfe_nm"].min(), row["wfe_opt_nm"]))


def _run_fp(tmp_path, name, optimizer, mag=10.0, duration=0.06, xtol=0.05, extra=""):
    spec = parse_spec_text(small_spec_text(
        axes=f"mag = [{mag}]\ngain1_factor = [1.0]\ngain2_factor = [1.0]\nstages = [2]",
        duration=duration, extra_sweep=f'gain_optimizer = "{optimizer}"\ngain_xtol = {xtol}'
        f'\n{extra}'), str(tmp_path / f"{name}.toml"))
    out = tmp_path / f"{name}.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    t = read_table(out)
    return read_optima(out).iloc[0], read_optima_evaluations(out), t, spec, out


def test_analytic_seeded_search_matches_bounded_with_fewer_jobs(tmp_path, env_cache):
    """gain_optimizer = "analytic": the analytic tier proposes each optimum, the physical
    golden section refines it on +-gain_bracket; on this case (I = 10, small system) it
    finds the full bounded search's optimum within gain_xtol with about half the jobs."""
    xtol = 0.05
    a, ev, ta, spec, out = _run_fp(tmp_path, "a", "analytic")
    b, _, tb, _, _ = _run_fp(tmp_path, "b", "bounded")
    assert a["analytic1_status"] == "ok" and a["analytic2_status"] == "ok"
    assert abs(a["gain1_opt"] - b["gain1_opt"]) <= xtol
    assert abs(a["gain2_opt"] - b["gain2_opt"]) <= xtol
    # the physical search ran inside the bracket around the analytic proposal
    for s in (1, 2):
        lo, hi, g = a[f"refine{s}_lo"], a[f"refine{s}_hi"], a[f"gain{s}_analytic"]
        assert lo == pytest.approx(max(0.0, g - spec.gain_bracket), abs=1e-4)
        assert hi == pytest.approx(min(1.0, g + spec.gain_bracket), abs=1e-4)
        phys = ev[(ev["search"] == f"search{s}") & (ev["key"] != "")]
        assert ((phys["gain"] >= lo - 1e-9) & (phys["gain"] <= hi + 1e-9)).all()
        assert a[f"n_eval{s}"] == len(phys) == n_evaluations(lo, hi, xtol)
    # the analytic points are stored (key "", no physical job) and counted
    for s in (1, 2):
        an = ev[ev["search"] == f"analytic{s}"]
        assert (an["key"] == "").all() and len(an) >= a[f"n_analytic{s}"]
        assert a[f"gain{s}_analytic"] in set(an["gain"])
    n_phys = lambda t: int(t["kind"].isin(["search1", "search2"]).sum())  # noqa: E731
    assert n_phys(ta) == a["n_eval1"] + a["n_eval2"]
    assert n_phys(tb) == 2 * n_evaluations(0, 1, xtol)
    assert n_phys(ta) < n_phys(tb) < 2 * n_phys(ta) + 1
    print(f"\nphysical search jobs per flux point: bounded {n_phys(tb)}, analytic-seeded "
          f"{n_phys(ta)} (+{a['n_analytic1'] + a['n_analytic2']} analytic); grid lists "
          f"{len(spec.gain_search1) + len(spec.gain_search2)}")
    # a resumed sweep replays the analytic proposals and the searches: no new job
    n_rows = len(ta)
    prog = SweepRunner(spec, out, n_jobs=1).run()
    assert prog.skipped == prog.done and len(read_table(out)) == n_rows


def test_analytic_divergence_falls_back_to_full_bounded_search(tmp_path, env_cache,
                                                               monkeypatch):
    """Where the analytic tier diverges at every gain (as at faint CAO today), the stage
    falls back to the full bounded search on [0, gain_max] and /optima says so."""
    from types import SimpleNamespace

    import caosweep.analytic

    real = caosweep.analytic.simulate

    def diverged(cfg, cache_dir=None):   # the CAO diverges, stage 1 alone is modelled
        if cfg.run.stages == 2:
            return SimpleNamespace(status="diverged", wfe_nm=math.nan,
                                   wfe_stage1_nm=math.nan)
        return real(cfg, cache_dir=cache_dir)

    monkeypatch.setattr(caosweep.analytic, "simulate", diverged)
    a, ev, t, spec, _ = _run_fp(tmp_path, "f", "analytic", mag=8.0, duration=0.04, xtol=0.3)
    assert a["analytic1_status"] == "ok"
    assert a["analytic2_status"] == "diverged: full bounded search"
    assert math.isnan(a["gain2_analytic"])
    assert (a["refine2_lo"], a["refine2_hi"]) == (0.0, 1.0)
    assert a["n_eval2"] == n_evaluations(0, 1, 0.3)
    assert math.isfinite(a["gain2_opt"])
    assert ev[ev["search"] == "analytic2"]["wfe_nm"].isna().all()


def test_spec_gain_bracket():
    s = parse_spec_text(small_spec_text(extra_sweep='gain_optimizer = "analytic"\n'
                                                    'gain_bracket = 0.2'))
    assert s.gain_optimizer == "analytic" and s.gain_bracket == 0.2
    assert s.search_options() == {"gain_optimizer": "analytic", "gain_bracket": 0.2}
    for bad in ("gain_bracket = 0", "gain_bracket = 1.5", 'gain_bracket = "x"'):
        with pytest.raises(SpecError, match="sweep.gain_bracket"):
            parse_spec_text(small_spec_text(extra_sweep=bad), "s.toml")


def test_joint_search_is_analytic_seeded(tmp_path, env_cache):
    """gain_optimizer = "analytic" with joint_gains: each line of the coordinate descent
    starts from the refined individual optimum, the analytic CAO WFE along the line
    proposes the gain and the physical golden section refines it on +-gain_bracket (the
    full bounded search of each line would take n_evaluations(0, 1, xtol) jobs)."""
    xtol = 0.05
    a, ev, t, spec, out = _run_fp(tmp_path, "ja", "analytic", mag=10.0, xtol=xtol,
                                  extra="joint_gains = true")
    joint = ev[ev["search"] == "joint"]
    n_joint = int((t["kind"] == "joint").sum())
    assert a["n_eval_joint"] == len(joint) == n_joint
    for s in (1, 2):
        st = a[f"joint{s}_status"]
        lo, hi = a[f"joint{s}_lo"], a[f"joint{s}_hi"]
        phys = joint[joint["stage"] == s]
        assert ((phys["gain"] >= lo - 1e-9) & (phys["gain"] <= hi + 1e-9)).all()
        an = ev[(ev["search"] == "analytic_joint") & (ev["stage"] == s)]
        assert (an["key"] == "").all()
        if st == "ok":
            g = a[f"gain{s}_joint_analytic"]
            assert lo == pytest.approx(max(0.0, g - spec.gain_bracket), abs=1e-4)
            assert hi == pytest.approx(min(1.0, g + spec.gain_bracket), abs=1e-4)
            assert len(phys) == n_evaluations(lo, hi, xtol) < n_evaluations(0, 1, xtol)
            assert g in set(an["gain"])
        else:
            assert st.endswith("full bounded search") and (lo, hi) == (0.0, 1.0)
    # the stage-1 line searches the CAO at the individual stage-2 optimum, the stage-2
    # line at the joint stage-1 gain
    assert a["n_analytic_joint"] == len(ev[ev["search"] == "analytic_joint"])
    assert a["wfe_joint_nm"] <= a["wfe_opt_nm"]
    assert a["wfe_joint_nm"] == pytest.approx(min(joint["wfe_nm"].min(), a["wfe_opt_nm"]))
    n_ind = a["n_eval1"] + a["n_eval2"]
    print(f"\nI = 10, physical jobs per flux point: individual {n_ind} + joint {n_joint} "
          f"(statuses {a['joint1_status']} / {a['joint2_status']}; analytic "
          f"{a['n_analytic1'] + a['n_analytic2']} + {a['n_analytic_joint']}); a full "
          f"bounded joint pass {2 * n_evaluations(0, 1, xtol)}; individual "
          f"{a['gain1_opt']:.3f} / {a['gain2_opt']:.3f} ({a['wfe_opt_nm']:.1f} nm), joint "
          f"{a['gain1_joint']:.3f} / {a['gain2_joint']:.3f} ({a['wfe_joint_nm']:.1f} nm)")
    n_rows = len(t)                       # resumed: the joint replays on finished jobs
    prog = SweepRunner(spec, out, n_jobs=1).run()
    assert prog.skipped == prog.done and len(read_table(out)) == n_rows


def test_joint_over_the_grid_lists(tmp_path, env_cache):
    """joint_gains with gain_optimizer = "grid" (sweeps/paper-joint-gains.toml): each line
    of the coordinate descent tries the list of its stage; a point of the individual
    search (same configuration) is its job again, not a new simulation."""
    spec = parse_spec_text(small_spec_text(
        axes="mag = [6.0]\ngain1_factor = [1.0]\ngain2_factor = [1.0]\nstages = [2]",
        duration=0.04, extra_sweep='gain_search1 = [0.3, 0.5]\ngain_search2 = [0.2, 0.4]\n'
                                   'joint_gains = true'), str(tmp_path / "s.toml"))
    assert spec.gain_optimizer == "grid"
    out = tmp_path / "g.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    t = read_table(out)
    row = read_optima(out).iloc[0]
    ev = read_optima_evaluations(out)
    joint = ev[ev["search"] == "joint"]
    assert row["n_eval_joint"] == len(joint) == 4
    assert sorted(joint[joint["stage"] == 1]["gain"]) == [0.3, 0.5]
    assert sorted(joint[joint["stage"] == 2]["gain"]) == [0.2, 0.4]
    assert row["wfe_joint_nm"] <= row["wfe_opt_nm"]
    assert row["wfe_joint_nm"] == pytest.approx(min(joint["wfe_nm"].min(), row["wfe_opt_nm"]))
    # the stage-2 line at an unchanged stage-1 gain repeats the search2 jobs (same keys)
    s2 = set(t[t["kind"] == "search2"]["key"])
    if row["gain1_joint"] == row["gain1_opt"]:
        assert set(joint[joint["stage"] == 2]["key"]) <= s2
    assert "gain1_joint_analytic" not in row
