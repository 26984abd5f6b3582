"""`cao-sweep simulate`: JSON keys, --out results file, one-line errors."""

import json

from conftest import SMALL_SYSTEM, run_cli

from caosweep.store.hdf5 import read_table

SETS = [a for k, v in SMALL_SYSTEM.items() for a in ("--set", f"{k}={v}")]


def run(args, tmp_path):
    return run_cli(["simulate", *args, *SETS], env={"CAOSWEEP_CACHE": tmp_path / "cache"})


def test_simulate_json_has_the_documented_keys(tmp_path):
    out = tmp_path / "one.h5"
    r = run(["--stages", "2", "--r0", "0.157", "--mag", "6", "--split", "0.8",
             "--duration", "0.03", "--burn-in", "0.01", "--seed", "3", "--json",
             "--out", str(out)], tmp_path)
    assert r.code == 0, r.err
    d = json.loads(r.out)
    for key in ("status", "wfe_nm", "wfe_stage1_nm", "wfe_turbulence_nm",
                "stage1_photons_per_subap_frame", "stage2_photons_per_subap_frame",
                "separation_lambda_d", "contrast", "stage1_frames", "loop_wall_s", "wall_s"):
        assert key in d, key
    assert d["status"] == "ok" and d["stage1_frames"] == 30
    assert len(d["contrast"]) == len(d["separation_lambda_d"]) > 10
    assert d["wfe_nm"] < d["wfe_turbulence_nm"]
    t = read_table(out)
    assert len(t) == 1 and t["wfe_nm"].iloc[0] == d["wfe_nm"]


def test_simulate_human_output_and_dichroic(tmp_path):
    r = run(["--dichroic", "--duration", "0.02", "--burn-in", "0.005"], tmp_path)
    assert r.code == 0, r.err
    assert "WFE [nm RMS]" in r.out and "dichroic" in r.out


def test_simulate_bad_options_are_one_line(tmp_path):
    r = run(["--split", "0.8", "--dichroic"], tmp_path)
    assert r.code == 2 and len(r.err.strip().splitlines()) == 1
    r = run(["--gain1", "-1"], tmp_path)
    assert r.code == 2 and "stage1.gain: must be >= 0" in r.err
    assert "Traceback" not in r.err
