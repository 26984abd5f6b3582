"""The report figure "controllers" (issue 22) on a real tiny sweep with the controller2
axis: the executor stores the axis and each job's controller, the report draws WFE and A1
contrast per controller from the same jobs."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pandas as pd

from caosweep.report import build_report


def test_controllers_figure_from_a_real_tiny_sweep(tmp_path):
    from conftest import SMALL_SYSTEM

    system = "\n".join(f"{k} = {json.dumps(v)}" for k, v in SMALL_SYSTEM.items())
    spec = tmp_path / "c.toml"
    spec.write_text('[sweep]\nname = "c"\nseed = 1\nduration_s = 0.03\nburn_in_s = 0.01\n'
                    f'[system]\n{system}\n[axes]\nmag = [7.0]\n'
                    'controller2 = ["integrator", "integrator_notch"]\n')
    out = tmp_path / "c.h5"
    env = {"OPENBLAS_NUM_THREADS": "1", "CAOSWEEP_CACHE": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-m", "caosweep", "run", str(spec), "--out", str(out),
                        "--jobs", "1", "--quiet"], env={**os.environ, **env},
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    with h5py.File(out, "r") as f:
        assert [v.decode() for v in f["grid/controller2"][()]] == ["integrator",
                                                                    "integrator_notch"]
        assert [v.decode() for v in f["jobs/controller2"][()]] == ["integrator",
                                                                    "integrator_notch"]
        wfe = f["heatmaps/wfe_nm"][()].ravel()
    rep = build_report(out, tmp_path / "rep")
    assert "controllers" in {fo.name for fo in rep.figures}
    df = pd.read_csv(tmp_path / "rep" / "controllers.csv")
    assert list(df["controller2"]) == ["integrator", "integrator_notch"]
    np.testing.assert_allclose(df["wfe_nm"], wfe, rtol=1e-5)
    assert (df["contrast_A1"] > 0).all()
