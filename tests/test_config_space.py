"""The configuration space, searched: every configuration that validation accepts runs a
short job, and every other one is refused with one line naming the key; never a traceback.

A seeded random search (no extra dependency): each sample overrides 1 to 5 keys of the
reduced test system (``conftest.SMALL_SYSTEM``) with values drawn around and beyond their
allowed ranges (geometry keys only from small values, so that each calibration takes well
under a second), and runs ``cao-sweep simulate`` for 0.01 s in this process.  Also: the DM
coupling range 0.1..0.5 calibrates (issue 17: coupling 0.3 used to stop in the KL basis).
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest
from conftest import SMALL_SYSTEM, run_cli

from caosweep.config import SENSOR_CONFIGS, SystemConfig, allowed_keys, apply_overrides

#: The base of every sample: the reduced system, a 0.01 s job.
BASE = dict(SMALL_SYSTEM, **{"run.duration_s": 0.01, "run.burn_in_s": 0.0})

#: Keys whose values set the size (cost) of the job: drawn from these small values only,
#: each list including values that validation must refuse or that break a divisibility.
SMALL_VALUES = {
    "telescope.pupil_px": [16, 24, 36, 48, 72, 73],
    "stage1.n_subap": [2, 3, 4, 6, 8, 12, 13], "stage1.n_act": [2, 3, 5, 7, 13, 14],
    "stage1.n_modes": [1, 2, 20, 100, 168, 170], "stage1.detector_px": [2, 12, 36, 72, 73],
    "stage2.n_subap": [2, 3, 4, 6, 8, 12], "stage2.n_act": [2, 3, 5, 7, 13],
    "stage2.n_modes": [1, 2, 20, 48, 50], "stage2.detector_px": [2, 12, 24, 72],
    "atmosphere.screen_px": [63, 64, 72, 128, 256],
    "science.field_lambda_d": [1.0, 1.01, 2.0, 5.0, 20.0],
    "science.sampling_px_per_lambda_d": [0.5, 1, 1.5, 2, 3],
    "stage1.pyramid.gap_px": [0, 1, 8, 24], "stage2.pyramid.gap_px": [0, 1, 8, 24, 100],
    "run.duration_s": [0.01, 0.001, 1e-5, 0.0], "run.burn_in_s": [0, 0.005, 0.0099, 0.01],
    "fast.pyramid_binning": [1, 2, 3, 4],
    "stage1.rate_hz": [1, 100, 500, 1000, 1500, 4000],
    "stage2.rate_hz": [1, 1000, 2000, 3000, 4000, 8000],
    "stage1.delay_frames": [0, 1, 2, 10], "stage2.delay_frames": [0, 1, 2, 10],
    "fast.psf_every_steps": [1, 8, 1000], "science.psf_every_steps": [1, 4, 1000],
}
CHOICES = {"stage1.wfs": ["shack-hartmann", "pyramid", "sh"],
           "stage2.wfs": ["shack-hartmann", "pyramid"],
           "beam.mode": ["grey", "dichroic", "red"], "run.fidelity": ["physical", "fast", "x"],
           "stage1.sh.centroid": ["expected-flux", "cog", "mean"],
           "stage2.sh.centroid": ["expected-flux", "cog"]}
_DEFAULT = SystemConfig()


def default_value(key: str):
    """The default of ``key`` (a sensor-section key: that section's default)."""
    parts = key.split(".")
    if len(parts) == 3:                          # stageN.sh.FIELD / stageN.pyramid.FIELD
        return getattr(SENSOR_CONFIGS[parts[1]](), parts[2])
    return getattr(getattr(_DEFAULT, parts[0]), parts[1])


def draw(key: str, rng: np.random.Generator):
    """A value for ``key``: small geometry, a choice, or a number around the default
    (0, -1, tiny, huge, or the default times 10^U(-2, 2))."""
    if key in SMALL_VALUES:
        return SMALL_VALUES[key][rng.integers(len(SMALL_VALUES[key]))]
    if key in CHOICES:
        return CHOICES[key][rng.integers(len(CHOICES[key]))]
    cur = default_value(key)
    if isinstance(cur, bool):
        return bool(rng.integers(2))
    if isinstance(cur, str):                     # a string key missing from CHOICES
        return [cur, "no-such-value"][rng.integers(2)]
    if isinstance(cur, tuple):
        n = int(rng.choice([len(cur), len(cur), 1, 2]))
        vals = np.array(cur[:n]) * 10 ** rng.uniform(-1, 1, n) * rng.choice([1, 1, -1])
        return [float(v) for v in vals]
    kind = rng.integers(6)
    if kind == 0:
        v = 0.0
    elif kind == 1:
        v = float(rng.choice([-1, 1, 1e-9, 1e6, 0.5, 2, 10]))
    else:
        v = (cur or 1) * 10 ** rng.uniform(-2, 2)
    return int(round(v)) if isinstance(cur, int) else float(v)


def _fmt(v) -> str:
    if isinstance(v, list):
        return "[" + ",".join(repr(x) for x in v) + "]"
    return str(v).lower() if isinstance(v, bool) else str(v)


KEYS = [k for k in allowed_keys() if k != "run.seed"]


def samples(seed: int, n: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        o = dict(BASE)
        for k in rng.choice(KEYS, size=int(rng.integers(1, 6)), replace=False):
            o[str(k)] = draw(str(k), rng)
        out.append(o)
    return out


def check_one(overrides: dict) -> str:
    """Run one sample through the CLI: 'ran' or 'refused'; raises (the test fails with
    the traceback) for anything else."""
    args = ["simulate", "--json"]
    for k, v in overrides.items():
        args += ["--set", f"{k}={_fmt(v)}"]
    changed = {k: v for k, v in overrides.items() if BASE.get(k, object()) != v}
    try:
        code, out, err = run_cli(args)
    except Exception as exc:
        raise AssertionError(f"traceback for {changed}: {exc!r}") from exc
    if code == 0:
        assert '"status"' in out, (changed, out)
        return "ran"
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, (changed, code, err)
    msg = lines[0].removeprefix("cao-sweep: error: ")
    key = msg.split(":")[0]
    # a key, or a stage's sensor section of the other sensor type ("stage1.pyramid")
    assert key in allowed_keys() or key in {f"stage{i}.{n}" for i in (1, 2)
                                            for n in SENSOR_CONFIGS}, (changed, msg)
    return "refused"


def test_random_configurations_run_or_are_refused_in_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("CAOSWEEP_CACHE", str(tmp_path))
    outcome = [check_one(o) for o in samples(20260617, 40)]
    # the search must exercise both outcomes, or it tests nothing
    assert 5 <= outcome.count("ran") <= 35, outcome


def test_sampler_covers_every_key():
    seen = {k for o in samples(20260617, 40) for k in o}
    # keys are drawn 1-5 at a time: 40 samples cover most of them; over a dozen seeds, all
    # (with 89 keys, seeds 1-9 are needed: the draw is random, so keep a margin)
    seen |= {k for s in range(1, 13) for o in samples(s, 40) for k in o}
    assert seen >= set(KEYS)
    flat = {f"{s.name}.{f.name}" for s in fields(SystemConfig)
            for f in fields(getattr(_DEFAULT, s.name))}
    sensors = {f"stage{i}.{name}.{f.name}" for i in (1, 2)
               for name, cls in SENSOR_CONFIGS.items() for f in fields(cls)}
    assert (flat - {f"stage{i}.{n}" for i in (1, 2) for n in SENSOR_CONFIGS}) | sensors \
        == set(allowed_keys())


@pytest.mark.parametrize("coupling", [0.1, 0.2, 0.3, 0.35, 0.4, 0.5])
def test_dm_couplings_calibrate_small_geometry(coupling, tmp_path):
    from caosweep.engine.calibration import calibrate

    cfg = apply_overrides(SystemConfig(), dict(SMALL_SYSTEM, **{
        "stage1.dm_coupling": coupling, "stage2.dm_coupling": coupling}))
    cal = calibrate(cfg, cache_dir=tmp_path)
    for i in (1, 2):
        st = cal.stage(i)
        assert st.basis.n_modes == cfg.stage(i).n_modes
        assert np.all(np.isfinite(st.reconstructor))
        # the controlled modes are reconstructed: R D = 1 on them
        assert np.allclose(st.reconstructor @ st.interaction, np.eye(st.basis.n_modes),
                           atol=1e-6)


@pytest.mark.parametrize("coupling, n_modes", [(0.2, 169), (0.5, 160)])
def test_modes_that_do_not_exist_are_dropped_with_one_warning(tmp_path, monkeypatch,
                                                              coupling, n_modes):
    # more modes than the 12x12 SH senses on the 13x13 DM (168 at most: piston excluded),
    # or, at coupling 0.5, than the DM produces of them: every mode there is is
    # controlled, and one warning line says how many
    monkeypatch.setenv("CAOSWEEP_CACHE", str(tmp_path))
    o = dict(BASE, **{"stage1.dm_coupling": coupling, "stage1.n_modes": n_modes})
    code, out, err = run_cli(["simulate", "--json",
                              *sum((["--set", f"{k}={v}"] for k, v in o.items()), [])])
    assert code == 0, err
    lines = [ln for ln in err.splitlines() if "n_modes" in ln]
    assert len(lines) == 1 and lines[0].startswith(
        f"cao-sweep: warning: stage1.n_modes: {n_modes} requested"), err
    n_ctrl = int(lines[0].split("controlling ")[1])
    assert 100 < n_ctrl < n_modes


@pytest.mark.slow
@pytest.mark.parametrize("coupling", [0.3, 0.5])
def test_full_size_couplings_calibrate_and_run(tmp_path, coupling):
    from caosweep.engine.calibration import calibrate
    from caosweep.engine.loop import simulate

    cfg = apply_overrides(SystemConfig(), {"stage1.dm_coupling": coupling,
                                           "stage2.dm_coupling": coupling,
                                           "run.duration_s": 0.02, "run.burn_in_s": 0.0})
    cal = calibrate(cfg, cache_dir=tmp_path)
    assert cal.stage1.basis.n_modes == 800
    # at 0.5 the 19x19 DM produces ~171 of the pyramid's sensed modes: all are controlled
    assert (cal.stage2.basis.n_modes == 200) if coupling < 0.5 else \
        (150 < cal.stage2.basis.n_modes <= 200)
    assert simulate(cfg, calibration=cal).status == "ok"
