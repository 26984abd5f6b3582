"""``--backend dask``: a LocalCluster, and a real scheduler with two worker processes on
loopback through the CLI, give results identical, key for key and bit for bit, to loky's."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import SMALL_SYSTEM, cache_env, run_cli

pytest.importorskip("distributed")

from caosweep.store.hdf5 import read_jobs  # noqa: E402
from caosweep.sweep.backends import job_pool  # noqa: E402
from caosweep.sweep.executor import SweepRunner  # noqa: E402
from caosweep.sweep.spec import SpecError, parse_spec_text  # noqa: E402

THREADS = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "NUMBA_NUM_THREADS": "1"}


def spec_text() -> str:
    """Two geometries (a dichroic and a grey beam: two calibrations), stage 1 alone and the
    cascade, gain factors: three phases (stage-1 search, stage-2 search, grid)."""
    system = "\n".join(f"{k} = {json.dumps(v)}" for k, v in SMALL_SYSTEM.items())
    return ('[sweep]\nname = "dask"\nseed = 7\nduration_s = 0.02\nburn_in_s = 0.005\n'
            'gain_search1 = [0.3, 0.5]\ngain_search2 = [0.4]\n'
            f'[system]\n{system}\n'
            '[axes]\nmag = [5.0]\nbeam = ["dichroic", 0.5]\ngain1_factor = [1.0]\n'
            'gain2_factor = [1.0]\nstages = [1, 2]\n')


#: /results datasets shared by all rows (not one row per job)
SHARED = ("separation_lambda_d", "separation_mas", "speckle_lag_s")


def results(path: Path) -> tuple[list[str], dict[str, np.ndarray]]:
    """(sorted keys, every /results dataset with its rows in key order); wall times left
    out (they are the only columns that may differ)."""
    with h5py.File(path, "r") as f:
        r = f["results"]
        keys = [k.decode() if isinstance(k, bytes) else k for k in r["key"][:]]
        order = np.argsort(keys)
        out = {}
        for name, d in r.items():
            if not isinstance(d, h5py.Dataset) or name.endswith("wall_s"):
                continue
            a = d[:]
            per_row = a.shape[:1] == (len(keys),) and name not in SHARED
            out[name] = a[order] if per_row else a
    return sorted(keys), out


def assert_identical(a: Path, b: Path) -> None:
    ka, ra = results(a)
    kb, rb = results(b)
    assert ka == kb and len(ka) == len(set(ka))
    assert set(ra) == set(rb)
    assert {"psf", "coronagraphic_psf", "contrast", "wfe_nm", "wfe_series_nm"} <= set(ra)
    for name in ra:
        x, y = ra[name], rb[name]
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name    # bit for bit
    ja = read_jobs(a).sort_values("key").reset_index(drop=True)
    jb = read_jobs(b).sort_values("key").reset_index(drop=True)
    assert ja.equals(jb)
    with h5py.File(a) as fa, h5py.File(b) as fb:
        for name in ("gain1_opt", "gain2_opt"):
            assert np.array_equal(fa["optima"][name][:], fb["optima"][name][:],
                                  equal_nan=True), name


@pytest.fixture(scope="module")
def env_cache(tmp_path_factory):
    yield from cache_env(tmp_path_factory, "dask-cache")


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("dask-work")


@pytest.fixture(scope="module")
def spec_path(work):
    p = work / "dask.toml"
    p.write_text(spec_text())
    return p


@pytest.fixture(scope="module")
def loky_file(env_cache, work, spec_path):
    out = work / "loky.h5"
    spec = parse_spec_text(spec_text(), str(spec_path))
    SweepRunner(spec, out, n_jobs=2, backend="loky").run()
    return out


def _worker_env(_):
    return {k: os.environ.get(k) for k in (*THREADS, "NUMBA_CACHE_DIR")}


def test_local_cluster_matches_loky_bit_for_bit(loky_file, work, spec_path):
    out = work / "local.h5"
    spec = parse_spec_text(spec_text(), str(spec_path))
    SweepRunner(spec, out, n_jobs=2, backend="dask").run()
    assert_identical(loky_file, out)
    with h5py.File(out) as f:
        assert (f["results/status"][:].astype(str) == "ok").all()


def test_local_cluster_workers_one_thread_shared_numba_cache(env_cache):
    with job_pool("dask", n_jobs=2) as pool:
        envs = list(pool.imap_unordered(_worker_env, [(i,) for i in range(4)]))
        assert len(pool.client.scheduler_info()["workers"]) == 2
        nthreads = pool.client.nthreads()
    assert set(nthreads.values()) == {1}
    expect = os.environ.get("NUMBA_CACHE_DIR")          # the parent's, or numba's default
    for env in envs:
        assert {k: env[k] for k in THREADS} == THREADS
        assert env["NUMBA_CACHE_DIR"] == expect


# ---- a scheduler and two workers on loopback, through the CLI ----------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(procs) -> None:
    deadline = time.time() + 10              # after shutdown(): let them exit on their own
    while time.time() < deadline and any(p.poll() is None for p in procs):
        time.sleep(0.1)
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture
def scheduler(tmp_path):
    """``dask scheduler`` and two ``dask worker`` processes whose cache folder is NOT the
    parent's (as on other hosts): calibrations must be shipped, screens regenerated."""
    from dask.distributed import Client

    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    wcache = tmp_path / "worker-cache"
    env = dict(os.environ, CAOSWEEP_CACHE=str(wcache), **THREADS)
    procs = []
    logs = []
    try:            # real processes: a scheduler and workers as on other hosts (own cache)
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port",
             str(port), "--no-dashboard"], env=env, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL))
        for i in range(2):
            log = tmp_path / f"worker{i}.log"
            logs.append(log)
            with open(log, "w") as fh:
                procs.append(subprocess.Popen(
                    [sys.executable, "-m", "dask", "worker", addr, "--nthreads", "1",
                     "--nworkers", "1", "--no-dashboard", "--host", "127.0.0.1",
                     "--memory-limit", "0", "--local-directory", str(tmp_path / f"w{i}")],
                    env=env, stdout=subprocess.DEVNULL, stderr=fh))
        deadline = time.time() + 60
        while True:
            try:
                with Client(addr, timeout=5, set_as_default=False) as c:
                    c.wait_for_workers(2, timeout=max(deadline - time.time(), 1))
                break
            except OSError:
                if time.time() > deadline:
                    raise
                time.sleep(0.5)
        yield addr, wcache, logs
        with Client(addr, timeout=5, set_as_default=False) as c:
            c.shutdown()                     # scheduler and workers: a clean, quick exit
    finally:
        _stop(procs)


def _cli(*args):
    return run_cli(list(args))


def test_cli_scheduler_two_workers_matches_loky(loky_file, env_cache, spec_path, work,
                                                scheduler):
    addr, wcache, logs = scheduler
    out = work / "remote.h5"
    r = _cli("run", spec_path, "--backend", "dask", "--scheduler", addr, "--out", out, "-q")
    assert r.code == 0, r.err
    assert "Traceback" not in r.err
    assert_identical(loky_file, out)
    # the calibrations reached the workers' own cache as the parent's files (shipped,
    # not rebuilt), once per geometry; the screens were regenerated there
    parent = sorted(p.name for p in env_cache.glob("calib-*.npz"))
    assert len(parent) == 2
    assert sorted(p.name for p in wcache.glob("calib-*.npz")) == parent
    for name in parent:
        assert (wcache / name).read_bytes() == (env_cache / name).read_bytes()
    assert list((wcache / "screens").glob("screens-*.npy"))
    text = "".join(log.read_text() for log in logs)
    for name in parent:
        key = name.removeprefix("calib-").removesuffix(".npz")
        assert f"caosweep-calibration-{key}" in text


# ---- errors: one line, exit 2 ----------------------------------------------------------

def test_scheduler_without_dask_backend_is_one_line_error(spec_path, work):
    r = _cli("run", spec_path, "--scheduler", "tcp://127.0.0.1:8786", "--out",
             work / "x.h5")
    assert r.code == 2
    assert r.err.strip().splitlines() == [
        "cao-sweep: error: --scheduler: only valid with --backend dask (got --backend loky)"]
    assert not (work / "x.h5").exists()


def test_unreachable_scheduler_is_one_line_error_naming_it(spec_path, work):
    addr = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.perf_counter()
    r = _cli("run", spec_path, "--backend", "dask", "--scheduler", addr, "--out",
             work / "y.h5")
    assert r.code == 2
    lines = r.err.strip().splitlines()
    assert len(lines) == 1 and addr in lines[0] and "cannot connect" in lines[0], r.err
    assert "Traceback" not in r.err
    assert time.perf_counter() - t0 < 60
    assert not (work / "y.h5").exists()


def test_dask_missing_is_one_line_error(monkeypatch):
    import caosweep.sweep.backends as backends

    monkeypatch.setattr(backends, "dask_available", lambda: False)
    with pytest.raises(SpecError) as e:
        backends.check_backend("dask")
    assert str(e.value) == "--backend dask needs the optional extra: pip install " \
                           "'caosweep[dask]'"
    with pytest.raises(SpecError, match="must be one of loky, sequential, dask"):
        backends.check_backend("ray")
