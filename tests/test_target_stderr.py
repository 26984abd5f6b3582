"""sweep.target_rel_stderr: grid jobs extended until their WFE error meets a target."""

import math

import pytest

from caosweep.store.hdf5 import read_table
from caosweep.sweep.executor import SweepRunner, duration_ladder, meets_target, spec_fingerprint
from caosweep.sweep.spec import SpecError, parse_spec_text
from tests.conftest import cache_env, small_spec_text


@pytest.fixture(scope="module")
def env_cache(tmp_path_factory):
    yield from cache_env(tmp_path_factory, "target-cache")


def test_spec_key_and_errors():
    s = parse_spec_text(small_spec_text(extra_sweep="target_rel_stderr = 0.02"))
    assert s.target_rel_stderr == 0.02
    plain = parse_spec_text(small_spec_text())
    assert plain.target_rel_stderr is None
    assert spec_fingerprint(plain) != spec_fingerprint(s)
    for bad in ("target_rel_stderr = 0", "target_rel_stderr = 1.5",
                'target_rel_stderr = "x"', "target_rel_stderr = -0.1"):
        with pytest.raises(SpecError, match=r"^s\.toml: sweep\.target_rel_stderr: .*\(0, 1\]"):
            parse_spec_text(small_spec_text(extra_sweep=bad), "s.toml")


def test_duration_ladder_and_target():
    assert duration_ladder(2.0, 0.1) == (0.5, 1.0, 2.0)
    # steps with fewer than two 0.1 s error segments after the burn-in are skipped
    assert duration_ladder(0.48, 0.005) == (0.24, 0.48)
    assert duration_ladder(0.3, 0.05) == (0.3,)
    assert meets_target({"wfe_nm": 100.0, "wfe_nm_stderr": 2.0}, 0.02)
    assert not meets_target({"wfe_nm": 100.0, "wfe_nm_stderr": 2.1}, 0.02)
    assert not meets_target({"wfe_nm": 100.0, "wfe_nm_stderr": math.nan}, 0.5)
    assert not meets_target({"wfe_nm": math.nan, "wfe_nm_stderr": 1.0}, 0.5)


def _grid_row(tmp_path, name, extra=""):
    spec = parse_spec_text(small_spec_text(axes="mag = [6.0]\nstages = [2]", duration=0.48,
                                           extra_sweep=extra), str(tmp_path / f"{name}.toml"))
    out = tmp_path / f"{name}.h5"
    SweepRunner(spec, out, n_jobs=1).run()
    t = read_table(out)
    assert len(t) == 1 and t["status"].iloc[0] == "ok"
    return t.iloc[0], spec, out


def test_jobs_extended_until_target(tmp_path, env_cache):
    plain, _, _ = _grid_row(tmp_path, "plain")
    assert plain["duration_used_s"] == 0.48
    # a loose target is met at the first step (0.24 s: two 0.1 s segments after burn-in)
    loose, _, _ = _grid_row(tmp_path, "loose", "target_rel_stderr = 0.5")
    assert loose["duration_used_s"] == 0.24
    assert loose["wfe_nm_stderr"] / loose["wfe_nm"] <= 0.5
    assert loose["key"] != plain["key"]               # its own job key
    # an unreachable target runs to duration_s: the same job as without a target
    strict, spec, out = _grid_row(tmp_path, "strict", "target_rel_stderr = 1e-6")
    assert strict["duration_used_s"] == 0.48
    for c in ("wfe_nm", "wfe_nm_stderr", "wfe_stage1_nm", "contrast_40mas", "strehl"):
        assert strict[c] == plain[c]                  # bit for bit
    assert strict["wall_s"] >= strict["loop_wall_s"]  # both runs counted
    # resumed: the finished job is not run again
    prog = SweepRunner(spec, out, n_jobs=1).run()
    assert prog.skipped == prog.done == 1
