"""Shared test fixtures.  Slow physics tests are marked ``@pytest.mark.slow`` and run
only with ``CAOSWEEP_SLOW=1`` (``make test-all``) or ``--runslow``."""

import contextlib
import io
import json
import os
import sys
from typing import NamedTuple

import numpy as np
import pytest


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run slow tests")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow") or os.environ.get("CAOSWEEP_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: run with CAOSWEEP_SLOW=1 or --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


#: A reduced system (12x12 SH, 6x6 pyramid, 72 px pupil) for fast engine and sweep tests.
SMALL_SYSTEM = {
    "telescope.pupil_px": 72, "stage1.n_subap": 12, "stage1.n_act": 13,
    "stage1.n_modes": 100, "stage1.detector_px": 72, "stage2.n_subap": 6, "stage2.n_act": 7,
    "stage2.n_modes": 20, "stage2.detector_px": 72, "atmosphere.screen_px": 256,
}


def small_spec_text(name="t", axes='mag = [4.0, 9.0]\nstages = [1, 2]', duration=0.02,
                    extra_sweep=""):
    """A sweep spec over :data:`SMALL_SYSTEM` with short jobs (fast sweep tests)."""
    system = "\n".join(f"{k} = {json.dumps(v)}" for k, v in SMALL_SYSTEM.items())
    return (f'[sweep]\nname = "{name}"\nseed = 5\nduration_s = {duration}\nburn_in_s = 0.005\n'
            f'{extra_sweep}\n[system]\n{system}\n[axes]\n{axes}\n')


def cache_env(tmp_path_factory, name: str):
    """Generator for a module fixture: a fresh calibration cache in ``$CAOSWEEP_CACHE``
    (inherited by workers and subprocesses), restored afterwards."""
    d = tmp_path_factory.mktemp(name)
    old = os.environ.get("CAOSWEEP_CACHE")
    os.environ["CAOSWEEP_CACHE"] = str(d)
    yield d
    if old is None:
        os.environ.pop("CAOSWEEP_CACHE", None)
    else:
        os.environ["CAOSWEEP_CACHE"] = old


@pytest.fixture
def small_cfg():
    from caosweep.config import SystemConfig, apply_overrides

    return apply_overrides(SystemConfig(), dict(SMALL_SYSTEM, **{
        "run.duration_s": 0.1, "run.burn_in_s": 0.02}))


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """One calibration cache for the whole test session."""
    return tmp_path_factory.mktemp("calib-cache")


class CliResult(NamedTuple):
    """What :func:`run_cli` returns (also unpacks as ``code, out, err``)."""

    code: int
    out: str
    err: str


def run_cli(args: list, *, env: dict | None = None, cwd=None) -> CliResult:
    """Run ``cao-sweep ARGS`` through the console entry point (``caosweep.cli.main``, with
    its one-line error handling), in this process, and return (exit code, stdout, stderr).

    The one way the tests drive the CLI.  ``env``: variables set for the call (a value of
    None unsets one); ``cwd``: working directory for the call; both are restored after.
    A test uses a subprocess instead only where it needs a real process (a lock held by
    another process, a signal, an installed wheel, a terminal, a fresh interpreter); it
    says why in a comment.
    """
    from caosweep.cli import main

    out, err = io.StringIO(), io.StringIO()
    argv, sys.argv = sys.argv, ["cao-sweep", *map(str, args)]
    old_env = {k: os.environ.get(k) for k in (env or {})}
    old_cwd = os.getcwd()
    code = 0
    try:
        for k, v in (env or {}).items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = str(v)
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = argv
        os.chdir(old_cwd)
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return CliResult(code, out.getvalue(), err.getvalue())
