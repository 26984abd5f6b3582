"""docs/TUTORIAL.md, run as a new user would, so that it stays true.

Every ``sh`` line of the tutorial is run in order in a fresh directory (the ``cao-sweep``
lines in-process through the console entry point ``caosweep.cli.main``, the others in a
shell), the ``toml`` block is written to the file it names and the ``python`` blocks are
executed; the output of each step is checked against what the tutorial says about it.  To
keep it to seconds, the sweep and the single simulation run on the reduced ``SMALL_SYSTEM``
with 0.02 s runs.  The install lines, which need the network or change the user's shell, are
listed in ``NOT_RUN`` and checked against the Makefile and pyproject.toml instead.

The HDF5 listing of docs/ARCHITECTURE.md is the listing of the tutorial's results file; the
last test checks it is still what the code writes.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from conftest import SMALL_SYSTEM, run_cli

pytest.importorskip("xarray")
pytest.importorskip("astropy")

ROOT = Path(__file__).resolve().parents[1]
TUTORIAL = ROOT / "docs" / "TUTORIAL.md"
ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"

#: Tutorial lines the test does not run, and why (checked statically below).
NOT_RUN = {
    "make install": "creates .venv from PyPI: the Makefile target is checked instead",
    ".venv/bin/pip install -e '.[xarray,fits]'": "needs PyPI: the extras are checked in "
                                                  "pyproject.toml instead",
    "source .venv/bin/activate": "the test calls the entry point directly",
    "cao-sweep --install-completion": "would edit the user's shell start-up file",
}

#: Markers around the generated listing in docs/ARCHITECTURE.md.
LISTING_BEGIN = "<!-- listing of results/my-first.h5: begin -->"
LISTING_END = "<!-- listing of results/my-first.h5: end -->"


def tutorial_blocks() -> list[tuple[str, str]]:
    """(language, body) of every fenced block of the tutorial, in order."""
    text = TUTORIAL.read_text()
    return [(m.group(1), m.group(2)) for m in
            re.finditer(r"^```(\w*)\n(.*?)^```", text, flags=re.S | re.M)]


def sh_lines() -> list[str]:
    return [ln.strip() for lang, body in tutorial_blocks() if lang == "sh"
            for ln in body.splitlines() if ln.strip() and not ln.strip().startswith("#")]


def small_spec(text: str) -> str:
    """The tutorial's spec on the reduced system with 0.02 s runs."""
    out, n = re.subn(r"^duration_s = .*$", "duration_s = 0.02", text, flags=re.M)
    assert n == 1, "the tutorial spec must set sweep.duration_s"
    out, n = re.subn(r"^burn_in_s = .*$", "burn_in_s = 0.005", out, flags=re.M)
    assert n == 1, "the tutorial spec must set sweep.burn_in_s"
    small = "\n".join(f"{k} = {json.dumps(v)}" for k, v in SMALL_SYSTEM.items())
    out, n = re.subn(r"^\[system\]$", "[system]\n" + small, out, flags=re.M)
    assert n == 1, "the tutorial spec must have a [system] table"
    return out


def small_command(args: list[str]) -> list[str]:
    """A tutorial ``simulate`` command on the reduced system with a 0.02 s run."""
    if args[:1] != ["simulate"]:
        return args
    args = list(args)
    i = args.index("--duration")
    args[i + 1] = "0.02"
    for k, v in SMALL_SYSTEM.items():
        args += ["--set", f"{k}={v}"]
    return args


def registered_commands() -> set[str]:
    import typer

    from caosweep.cli import app

    return set(typer.main.get_command(app).commands)


def check_step(args: list[str], out: str, err: str, cwd: Path, seen: dict) -> None:
    """What the tutorial says about each command's result."""
    from caosweep import __version__

    cmd = args[0] if args else ""
    if args == ["--version"]:
        assert out.strip() == f"cao-sweep {__version__}"
    elif args[:1] == ["--show-completion"]:
        assert "complete" in out and "cao-sweep" in out
    elif cmd == "system":
        assert "[atmosphere]" in out and "r0_m = 0.157" in out and "[derived]" in out
    elif cmd == "photometry":
        line = next(ln for ln in out.splitlines() if ln.strip().startswith("photons/subap"))
        assert line.split()[1:] == ["6.7", "1.7"], line
    elif cmd == "simulate":
        assert "status: ok" in out and "after stage 2" in out and "raw contrast" in out
    elif cmd == "run" and "--dry-run" in args:
        assert "8 jobs known now, 0 already done" in out
    elif cmd == "run":
        seen["run"] = seen.get("run", 0) + 1
        expect = "(0 already there)" if seen["run"] == 1 else "(8 already there)"
        assert "8/8 jobs done" in out and expect in out and "0 failed" in out, out
    elif cmd == "status":
        assert "jobs: 8" in out and "ok: 8" in out
    elif cmd == "export":
        rows = list(csv.DictReader(open(cwd / "results" / "my-first.csv")))
        assert len(rows) == 8 and {r["status"] for r in rows} == {"ok"}
        fits_dir = cwd / "results" / "my-first-fits"
        assert len(list(fits_dir.glob("*.fits"))) == 8 and (fits_dir / "index.csv").exists()
    elif cmd == "report":
        assert (cwd / "results" / "my-first-report" / "index.html").exists()


@pytest.fixture(scope="module")
def tutorial_run(tmp_path_factory):
    """Run the whole tutorial once.

    Returns (directory, steps not run because the command is not registered or the tool not
    installed, the namespace of the python blocks, the external tools run).
    """
    cwd = tmp_path_factory.mktemp("tutorial")
    old_cwd, old_env = Path.cwd(), dict(os.environ)
    os.chdir(cwd)
    os.environ["CAOSWEEP_CACHE"] = str(cwd / "cache")
    os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + os.environ["PATH"]
    skipped, namespace, seen, tools = [], {}, {}, []
    try:
        for lang, body in tutorial_blocks():
            if lang == "toml":
                first = body.splitlines()[0]
                assert first.startswith("# file: "), "a toml block must name its file"
                path = cwd / first[len("# file: "):].strip()
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(small_spec(body))
                tomllib.loads(path.read_text())
            elif lang == "python":
                out = io.StringIO()
                with contextlib.redirect_stdout(out):
                    exec(compile(body, str(TUTORIAL), "exec"), namespace)  # noqa: S102
                namespace.setdefault("_printed", []).append(out.getvalue())
            elif lang == "sh":
                for line in body.splitlines():
                    line = line.strip()
                    if not line or line.startswith("#") or line in NOT_RUN:
                        continue
                    args = shlex.split(line, comments=True)
                    if args[0] == "cao-sweep":
                        args = args[1:]
                        if args[:1] == ["report"] and "report" not in registered_commands():
                            skipped.append(line)
                            continue
                        code, out, err = run_cli(small_command(args))
                        assert code == 0, f"{line}: exit {code}\n{out}\n{err}"
                        check_step(args, out, err, cwd, seen)
                    elif shutil.which(args[0]) is None:
                        skipped.append(line)
                    else:                   # another tool the tutorial uses (h5dump, ...)
                        r = subprocess.run(args, capture_output=True, text=True, cwd=cwd,
                                           timeout=60)
                        assert r.returncode == 0, f"{line}: {r.stderr}"
                        tools.append((args, r.stdout))
    finally:
        os.chdir(old_cwd)
        os.environ.clear()
        os.environ.update(old_env)
    return cwd, skipped, namespace, tools


def test_not_run_lines_are_the_install_lines_and_hold():
    lines = sh_lines()
    assert set(NOT_RUN) <= set(lines), "NOT_RUN lists a line the tutorial no longer has"
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^install:", makefile, flags=re.M)
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    assert {"xarray", "fits"} <= set(extras)
    assert any(d.startswith("xarray") for d in extras["test"])
    assert any(d.startswith("astropy") for d in extras["test"])


def test_every_tutorial_command_runs_and_says_what_the_tutorial_says(tutorial_run):
    cwd, skipped, ns, _ = tutorial_run
    commands = [ln for ln in sh_lines() if ln not in NOT_RUN]
    assert any(ln.startswith("cao-sweep run") for ln in commands)
    assert all(ln.startswith(("cao-sweep ", "h5dump ")) for ln in commands), \
        "a new kind of tutorial command: teach this test how to run and check it"
    # the python steps: labelled data over the spec's axes, and plain h5py
    ds = ns["ds"]
    assert ds.wfe_nm.dims == ("mag", "split", "stages")
    assert set(ds.status.values.ravel()) == {"ok"}
    contrast_printed = float(ns["_printed"][0].strip().splitlines()[-1])
    assert math.isfinite(contrast_printed) and contrast_printed > 0
    assert "['mag', 'split', 'stages'] nm" in ns["_printed"][1]
    missing = [ln for ln in skipped if ln.startswith("cao-sweep ")]
    if missing:
        pytest.skip(f"command not registered yet, not run: {missing}")


def test_h5dump_step_shows_the_dimension_scales(tutorial_run):
    _, skipped, _, tools = tutorial_run
    if any(ln.startswith("h5dump ") for ln in skipped):
        pytest.skip("h5dump is not installed here (Debian package hdf5-tools)")
    (args, out), = [t for t in tools if t[0][0] == "h5dump"]
    assert 'DATASET "wfe_nm"' in out and 'ATTRIBUTE "units"' in out
    assert 'ATTRIBUTE "DIMENSION_LIST"' in out and 'ATTRIBUTE "CLASS"' in out


def test_architecture_listing_is_the_tutorial_file(tutorial_run):
    from caosweep.store.listing import h5dump_listing

    cwd = tutorial_run[0]
    got = h5dump_listing(cwd / "results" / "my-first.h5", title="results/my-first.h5")
    text = ARCHITECTURE.read_text()
    assert LISTING_BEGIN in text and LISTING_END in text
    block = text.split(LISTING_BEGIN)[1].split(LISTING_END)[0]
    documented = block.strip().removeprefix("```").removesuffix("```").strip() + "\n"
    if documented != got:
        new = cwd / "listing.txt"
        new.write_text(got)
        pytest.fail(f"docs/ARCHITECTURE.md: the listing between the markers is not what the "
                    f"code writes now; the current listing is in {new}")
