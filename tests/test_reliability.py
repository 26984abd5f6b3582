"""What a user does must not break a run (issue 17): an install from a wheel, two runs on one
results file, unwritable outputs, a full disk, and the progress wording.  Each guarantee of
docs/ARCHITECTURE.md ("Reliability") has a test here."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


# ---- the wheel ships the default sweep ------------------------------------------------

def test_default_sweep_is_a_real_file_equal_to_sweeps_default():
    data = ROOT / "caosweep" / "data" / "default.toml"
    assert data.is_file() and not data.is_symlink()
    assert data.read_bytes() == (ROOT / "sweeps" / "default.toml").read_bytes(), (
        "sweeps/default.toml is a copy of caosweep/data/default.toml (the one shipped in the "
        "wheel): copy it over after editing")


def _build_wheel(tmp_path: Path) -> Path:
    """Build the wheel from a copy of the sources (no build/ or egg-info in the repo)."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "caosweep", src / "caosweep",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc"))
    dist = tmp_path / "dist"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                        "--no-build-isolation", "--no-index", "-q", "-w", str(dist), str(src)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = dist.glob("caosweep-*.whl")
    return wheel


def test_wheel_installs_outside_the_repository_and_runs(tmp_path):
    pytest.importorskip("wheel", reason="the test extra installs wheel (build backend)")
    wheel = _build_wheel(tmp_path)
    import zipfile

    assert "caosweep/data/default.toml" in zipfile.ZipFile(wheel).namelist()
    # a fresh venv; its dependencies come from this interpreter's site-packages (a path in a
    # .pth, so no editable caosweep finder is run), caosweep itself only from the wheel
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False)
    py = env_dir / "bin" / "python"
    site = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba")
    r = subprocess.run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                        "--ignore-installed", str(wheel)], capture_output=True, text=True,
                       env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = subprocess.run([py, "-c", "import caosweep; print(caosweep.__file__)"], cwd=work,
                           capture_output=True, text=True, env=env, check=True).stdout
    assert Path(where.strip()).is_relative_to(env_dir), where
    exe = env_dir / "bin" / "cao-sweep"
    r = subprocess.run([exe, "run", "--dry-run"], cwd=work, capture_output=True, text=True,
                       env=env)
    assert r.returncode == 0, r.stderr
    assert "sweep 'default'" in r.stdout and "results/default.h5" in r.stdout
    r = subprocess.run([exe, "system", "--json"], cwd=work, capture_output=True, text=True,
                       env=env)
    assert r.returncode == 0, r.stderr
    assert "telescope" in json.loads(r.stdout)["config"]
    assert not (work / "results").exists()               # a dry run writes nothing
