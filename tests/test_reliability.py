"""What a user does must not break a run (issue 17): an install from a wheel, two runs on one
results file, unwritable outputs, a full disk, and the progress wording.  Each guarantee of
docs/ARCHITECTURE.md ("Reliability") has a test here."""

import contextlib
import json
import os
import re
import resource
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import venv
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import cache_env, run_cli, small_spec_text

import caosweep.engine.loop
import caosweep.report
import caosweep.store.fits_export
import caosweep.store.hdf5 as hdf5
import caosweep.sweep.executor
from caosweep.engine.calibration import cache_files
from caosweep.store.hdf5 import read_array, read_table
from caosweep.store.lock import ResultsLock, lock_path
from caosweep.sweep.executor import SweepRunner
from caosweep.sweep.spec import parse_spec_text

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
    """Real processes throughout: the installed wheel's own interpreter and console script."""
    pytest.importorskip("wheel", reason="the test extra installs wheel (build backend)")
    wheel = _build_wheel(tmp_path)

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


# ---- fast specs and a finished results file -------------------------------------------

@pytest.fixture(scope="module")
def env_cache(tmp_path_factory):
    """One calibration cache for this module (workers and subprocesses inherit it)."""
    yield from cache_env(tmp_path_factory, "reliability-cache")


@pytest.fixture(scope="module")
def finished(tmp_path_factory, env_cache):
    """(spec path, results path) of a finished 4-job sweep."""

    d = tmp_path_factory.mktemp("finished")
    spec = d / "s.toml"
    spec.write_text(small_spec_text())
    out = d / "r.h5"
    code, _, err = run_cli(["run", str(spec), "--out", str(out), "--jobs", "1", "-q"])
    assert code == 0, err
    return spec, out


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _snapshot(directory: Path) -> dict:
    return {p.relative_to(directory).as_posix(): p.read_bytes()
            for p in sorted(directory.rglob("*")) if p.is_file()}


# ---- one run per results file -----------------------------------------------------------

def test_second_run_on_a_locked_file_gets_one_line_and_changes_nothing(finished):
    spec, out = finished
    before = _snapshot(out.parent)
    lock = ResultsLock(out)                  # "another run" (another open file: flock conflicts)
    assert lock.acquire() is None
    try:
        # --force-new would move the file and the parts away: nothing may happen
        code, stdout, err = run_cli(["run", str(spec), "--out", str(out), "--force-new"])
    finally:
        lock.release()
    assert code == 2
    line = _one_line(err)
    assert str(out) in line and f"pid {os.getpid()}" in line and socket.gethostname() in line
    after = _snapshot(out.parent)
    assert after == before                   # same files, same bytes (the lock file too)
    assert not lock_path(out).exists()


def test_stale_lock_of_a_dead_run_is_taken_over_with_a_note(tmp_path, env_cache):
    spec = tmp_path / "s.toml"
    spec.write_text(small_spec_text(axes="mag = [4.0]\nstages = [2]"))
    out = tmp_path / "r.h5"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])   # a real pid, no longer running
    dead.wait()                               # its pid is no longer running
    lock_path(out).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(),
                                          "started_utc": "2026-01-01T00:00:00Z"}))
    code, stdout, err = run_cli(["run", str(spec), "--out", str(out), "--jobs", "1"])
    assert code == 0, err
    assert f"took over the lock of a run that is no longer running (pid {dead.pid}" in err
    assert (read_table(out)["status"] == "ok").all()
    assert not lock_path(out).exists()        # released at the end
    # progress wording: "N/M done, F failed, D diverged"
    assert re.search(r"^1/1 done, 0 failed, 0 diverged  elapsed", err, re.M), err


def test_concurrent_run_is_refused_and_readers_work_while_a_run_writes(tmp_path, env_cache):
    spec = tmp_path / "s.toml"
    spec.write_text(small_spec_text(axes="mag = [3.0, 5.0, 7.0, 9.0]\nstages = [1, 2]",
                                   duration=0.05))
    out = tmp_path / "r.h5"
    cmd = [sys.executable, "-m", "caosweep", "run", str(spec), "--out", str(out), "--jobs",
           "1", "-q"]
    a = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)   # the lock: another process
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not (out.exists() and lock_path(out).exists()
                                              and list(tmp_path.glob("r.parts/*.npz"))):
            assert a.poll() is None, a.stderr.read()
            time.sleep(0.1)
        # the second run, while the first is paused (so that it cannot end meanwhile)
        os.kill(a.pid, signal.SIGSTOP)
        try:
            code, _, err = run_cli(cmd[3:])
        finally:
            os.kill(a.pid, signal.SIGCONT)
        assert code == 2
        line = _one_line(err)
        assert str(out) in line and f"pid {a.pid}" in line and socket.gethostname() in line
        # readers while the run writes: never a failure (HDF5 file locking is not used)
        n_reads = overlapped = 0
        while a.poll() is None and n_reads < 200:
            code, text, err = run_cli(["status", str(out)])
            assert code == 0, err
            running = a.poll() is None
            assert "in progress" in text or not running
            code, _, err = run_cli(["export", str(out), "--csv", str(tmp_path / "x.csv")])
            assert code == 0, err
            if n_reads == 1:
                code, _, err = run_cli(["report", str(out), "--out", str(tmp_path / "rep")])
                assert code == 0, err
            n_reads += 1
            overlapped += running
        assert overlapped >= 1, "the run ended before the readers could overlap it"
    finally:
        if a.poll() is None:
            a.kill()
        a.wait()
    assert a.returncode == 0, a.stderr.read()
    t = read_table(out)
    assert len(t) == 8 and (t["status"] == "ok").all()
    assert not list(tmp_path.glob("r.h5.corrupt-*")) and not lock_path(out).exists()


# ---- unwritable outputs -------------------------------------------------------------------

@pytest.mark.parametrize("args,path", [
    (["run", "{spec}", "--out", "/proc/r.h5"], "/proc/r.h5"),
    (["export", "{out}", "--csv", "/proc/x.csv"], "/proc/x.csv"),
    (["export", "{out}", "--fits", "/proc/fits-out"], "/proc/fits-out"),
    (["export", "{out}", "--fits", "{spec}"], "{spec}"),        # a file, not a folder
    (["report", "{out}", "--out", "/proc/rep"], "/proc/rep"),
    (["simulate", "--duration", "0.01", "--out", "/proc/s.h5"], "/proc/s.h5"),
])
def test_unwritable_outputs_one_line_exit_2_before_any_work(finished, args, path, monkeypatch):
    spec, out = finished

    def no_work(*a, **k):
        raise AssertionError("work started before the output was checked")

    monkeypatch.setattr(caosweep.sweep.executor.SweepRunner, "run", no_work)
    monkeypatch.setattr(caosweep.store.fits_export, "export_fits", no_work)
    monkeypatch.setattr(caosweep.report, "build_report", no_work)
    monkeypatch.setattr(caosweep.engine.loop, "simulate", no_work)
    fill = {"spec": str(spec), "out": str(out)}
    code, stdout, err = run_cli([a.format(**fill) for a in args])
    assert code == 2
    line = _one_line(err)
    assert path.format(**fill) in line and "cannot write there (" in line


@pytest.mark.parametrize("args,path", [
    (["analyze", "--plot", "/proc/an"], "/proc/an"),
    (["optical-gains", "--plot", "/proc/og.png"], "/proc/og.png"),
    (["speckle", "--plot", "/proc/sp"], "/proc/sp"),
    (["budget", "--plot", "/proc/bu"], "/proc/bu"),
])
def test_unwritable_plot_dir_one_line_exit_2_before_any_work(args, path, monkeypatch):
    """``--plot`` of the single-configuration commands is checked like ``--out`` above."""
    import caosweep.cli.analyze
    import caosweep.engine.budget
    import caosweep.engine.calibration
    import caosweep.engine.optical_gains
    import caosweep.engine.speckle

    def no_work(*a, **k):
        raise AssertionError("work started before the output was checked")

    for mod, name in ((caosweep.cli.analyze, "run_analysis"),
                      (caosweep.engine.budget, "run_budget"),
                      (caosweep.engine.calibration, "calibrate"),
                      (caosweep.engine.optical_gains, "estimate_optical_gains"),
                      (caosweep.engine.speckle, "run_speckle")):
        monkeypatch.setattr(mod, name, no_work)
    code, _, err = run_cli(args)
    assert code == 2
    line = _one_line(err)
    assert f"--plot {path}" in line and "cannot write there (" in line


# ---- a full disk ---------------------------------------------------------------------------

def _limit_file_size(limit_bytes: int):
    def preexec():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)       # writes fail with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, resource.RLIM_INFINITY))
    return preexec


@contextlib.contextmanager
def _small_tmpfs(directory: Path, size_bytes: int):
    """``directory`` as a tmpfs of ``size_bytes`` (skips the test where mounting is not
    allowed: not root, or no CAP_SYS_ADMIN in a container); yields a function that
    enlarges it (the space "freed")."""
    directory.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs",
                        str(directory)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")

    def enlarge():
        subprocess.run(["mount", "-o", "remount,size=64m", str(directory)], check=True)
    try:
        yield enlarge
    finally:
        subprocess.run(["umount", "-l", str(directory)], capture_output=True)


@pytest.mark.parametrize("limit", ["ulimit -f", "small tmpfs"])
def test_full_disk_stops_with_one_line_file_opens_and_resume_gives_the_same_numbers(
        tmp_path, finished, limit):
    spec, ref = finished                      # the uninterrupted run of the same spec
    size = ref.stat().st_size
    with contextlib.ExitStack() as stack:
        if limit == "ulimit -f":              # room for some of the jobs only
            out = tmp_path / "r.h5"
            kw, expect = {"preexec_fn": _limit_file_size(int(0.6 * size))}, "file-size limit"
        else:                                 # the .h5 and the parts share the space
            disk = tmp_path / "disk"
            make_room = stack.enter_context(_small_tmpfs(disk, int(1.2 * size)))
            out = disk / "r.h5"
            kw, expect = {}, "free disk space"
        cmd = [sys.executable, "-m", "caosweep", "run", str(spec), "--out", str(out),
               "--jobs", "1", "-q"]
        # a real process: the file-size limit (ulimit -f) must not hit the test process
        r = subprocess.run(cmd, capture_output=True, text=True, **kw)
        assert r.returncode == 1, r.stderr
        line = _one_line(r.stderr)
        assert str(out) in line and "cannot write" in line and expect in line
        assert "run the same command again to resume" in line
        with h5py.File(out, "r") as f:        # the results file still opens, consistent
            n_rows = f["results/key"].shape[0]
            assert all(f[f"results/{c}"].shape[0] == n_rows for c in ("status", "wfe_nm"))
        assert n_rows < 4 and list(out.parent.glob("r.parts/*.npz"))   # a part awaits
        code, text, err = run_cli(["status", str(out)])
        assert code == 0 and "missing" in text, err
        if limit == "small tmpfs":
            make_room()
        code, _, err = run_cli(cmd[3:])                              # the limit lifted
        assert code == 0, err
        b = read_table(out).sort_values("key").reset_index(drop=True)
        kb, cb = read_array(out, "contrast")
    a = read_table(ref).sort_values("key").reset_index(drop=True)
    assert list(a["key"]) == list(b["key"]) and (b["status"] == "ok").all()
    for col in ("wfe_nm", "wfe_stage1_nm", "wfe_stage2_nm", "contrast_40mas", "strehl"):
        assert np.array_equal(a[col].to_numpy(), b[col].to_numpy(), equal_nan=True), col
    ka, ca = read_array(ref, "contrast")
    order = [kb.index(k) for k in ka]
    assert np.array_equal(ca, cb[order], equal_nan=True)


# ---- calibration once per geometry and run, before the workers start ----------------------

def test_each_calibration_is_announced_and_built_once_before_the_workers(tmp_path):
    text = small_spec_text(axes="mag = [5.0]\ngain1_factor = [1.0]\ngain2_factor = [1.0]\n"
                               "stages = [1, 2]",
                          extra_sweep="gain_search1 = [0.3, 0.5]\ngain_search2 = [0.2, 0.5]")
    spec = parse_spec_text(text, str(tmp_path / "s.toml"))
    cache = tmp_path / "cache"                # fresh: the parent has to build it
    events, stats = [], {}

    def on_event(kind, info):
        events.append((kind, info))
        if kind == "job" and not stats:       # first job done: the calibration files now
            stats.update({p.name: (p.stat().st_ino, p.stat().st_mtime_ns)
                          for p in cache.glob("calib-*.npz")})

    runner = SweepRunner(spec, tmp_path / "r.h5", n_jobs=2, backend="loky",
                         cache_dir=str(cache), on_event=on_event, batch_size=1)
    prog = runner.run()
    assert prog.done == 6 and prog.failed == prog.diverged == 0   # 3 phases of 2 jobs
    announced = [info["key"] for kind, info in events if kind == "calibrate"]
    expected = set(cache_files(spec.base))
    assert sorted(announced) == sorted(expected)                  # once each, all phases
    assert events[0][0] == "calibrate" and not events[0][1]["cached"]
    # no worker wrote a calibration again (an atomic rewrite would change inode and mtime)
    assert stats and stats == {p.name: (p.stat().st_ino, p.stat().st_mtime_ns)
                               for p in cache.glob("calib-*.npz")}


# ---- other programs holding the file open with HDF5's own lock ---------------------------

def _hold_open(path: Path, mode: str) -> subprocess.Popen:
    """A process that opens ``path`` with h5py's default (locking) and keeps it open."""
    p = subprocess.Popen([sys.executable, "-c", f"import h5py, sys, time\n"
                          f"f = h5py.File({str(path)!r}, {mode!r})\nprint('open', flush=True)\n"
                          f"time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "open"
    return p


def test_readers_do_not_fail_on_a_file_another_program_writes(finished, tmp_path):
    out = tmp_path / "r.h5"
    shutil.copy(finished[1], out)
    holder = _hold_open(out, "a")             # an exclusive HDF5 lock on the file
    try:
        code, text, err = run_cli(["status", str(out)])
        assert code == 0 and "ok: 4" in text, err
        code, _, err = run_cli(["export", str(out), "--csv", str(tmp_path / "x.csv")])
        assert code == 0, err
    finally:
        holder.kill()
        holder.wait()


def test_a_run_blocked_by_another_programs_hdf5_lock_stops_with_one_line(finished, tmp_path,
                                                                         monkeypatch):
    monkeypatch.setattr(hdf5, "WRITE_WAIT_S", 0.5)
    spec, ref = finished
    out = tmp_path / "r.h5"
    shutil.copy(ref, out)
    holder = _hold_open(out, "r")             # e.g. a notebook reading the results
    try:
        code, _, err = run_cli(["run", str(spec), "--out", str(out), "--jobs", "1", "-q"])
    finally:
        holder.kill()
        holder.wait()
    assert code == 1
    line = _one_line(err)
    assert str(out) in line and "another program has it open" in line
    code, _, err = run_cli(["run", str(spec), "--out", str(out), "--jobs", "1", "-q"])
    assert code == 0, err                     # closed: the same command carries on


def test_h5_and_hdf5_results_in_one_folder_keep_separate_parts_and_locks(tmp_path):
    """r.h5 keeps r.parts / r.lock (existing sweeps resume); r.hdf5 gets its own."""
    from caosweep.store.parts import parts_dir
    assert parts_dir(tmp_path / "r.h5") == tmp_path / "r.parts"
    assert lock_path(tmp_path / "r.h5") == tmp_path / "r.lock"
    assert parts_dir(tmp_path / "r.hdf5") == tmp_path / "r.hdf5.parts"
    assert lock_path(tmp_path / "r.hdf5") == tmp_path / "r.hdf5.lock"
    assert parts_dir(tmp_path / "r.h5") != parts_dir(tmp_path / "r.hdf5")
