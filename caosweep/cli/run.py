"""``cao-sweep run``: a sweep into one crash-safe, resumable HDF5 results file (``status``
and ``export`` read it back: cli/status.py, cli/export.py)."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import typer

from caosweep.cli import output
from caosweep.cli.files import check_writable_file
from caosweep.config import FIDELITIES
from caosweep.params import CONFIG_PARAMETERS
from caosweep.sweep.spec import load_spec, with_fidelity

#: The embedded default sweep, shipped inside the package (package data); sweeps/default.toml
#: is a copy kept equal by tests/test_reliability.py.
DEFAULT_SPEC = Path(__file__).resolve().parents[1] / "data" / "default.toml"


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    m, s = divmod(int(s), 60)
    h, m = divmod(m, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class ProgressPrinter:
    """Progress of a sweep: a redrawn bar on a terminal, plain lines otherwise (not a
    terminal, ``NO_COLOR`` set: see :func:`caosweep.cli.output.plain`); nothing with
    ``quiet`` or ``cao-sweep --quiet``; with ``cao-sweep --verbose`` also one line per
    finished job with its key and wall time."""

    def __init__(self, quiet: bool = False):
        self.tty = not output.plain(sys.stderr)
        self.quiet = quiet or output.is_quiet()

    def __call__(self, kind: str, info: dict) -> None:
        if self.quiet:
            return
        if kind == "calibrate":
            self._line(f"calibration {info['key']}: from the cache" if info.get("cached") else
                       f"calibrating geometry {info['key']} (once; kept in the cache for "
                       f"later runs)")
        elif kind == "note":
            self._line(f"note: {info['message']}")
        elif kind == "rebuild":
            self._line(f"{info['path']}: unreadable or inconsistent, rebuilding from "
                       f"{info['parts']} part files")
        elif kind == "job":
            p = info["progress"]
            rec = info["record"]
            rate = p.elapsed_s / max(p.done - p.skipped, 1)
            remaining = rate * max(p.total - p.done, 0)
            status = rec["status"]
            wfe = rec.get("wfe_nm", math.nan)
            msg = (f"{p.done}/{p.total} done, {p.failed} failed, {p.diverged} diverged  "
                   f"elapsed {_fmt_s(p.elapsed_s)}  remaining {_fmt_s(remaining)}  "
                   f"last: {status}"
                   + (f" {wfe:.1f} nm" if status == "ok" else ""))
            if output.is_verbose():
                self._line(f"  job {rec['key']}: {status}"
                           + (f" {wfe:.1f} nm" if status == "ok" else "")
                           + f", {rec.get('wall_s', math.nan):.1f} s"
                           + (f" ({rec['message']})" if rec.get("message") else ""))
            if self.tty:
                width = 24
                fill = int(width * p.done / max(p.total, 1))
                sys.stderr.write("\r\033[K|" + "#" * fill + "." * (width - fill) + "| " + msg)
                sys.stderr.flush()
            else:
                self._line(msg)

    def _line(self, text: str) -> None:
        if self.tty:
            sys.stderr.write("\r\033[K")
        sys.stderr.write(text + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.tty and not self.quiet:
            sys.stderr.write("\n")


def register(app: typer.Typer) -> None:
    @app.command("run")
    def run_cmd(
        spec_path: str = typer.Argument(None, metavar="[SPEC]",
                                        help="Sweep spec (TOML); default: the embedded "
                                             "sweeps/default.toml."),
        out: str = typer.Option(None, "--out", help="Results file (default results/<name>.h5)."),
        jobs: int = typer.Option(2, "--jobs", "-j", min=1, help="Parallel worker processes."),
        backend: str = typer.Option("loky", "--backend", help="Where jobs run: loky "
                                    "(worker processes here), sequential, or dask (a "
                                    "LocalCluster of --jobs workers, or --scheduler; needs "
                                    "the 'dask' extra)."),
        scheduler: str = typer.Option(None, "--scheduler", metavar="ADDRESS",
                                      help="With --backend dask: connect to this running "
                                           "dask scheduler (e.g. tcp://host:8786) instead of "
                                           "starting a LocalCluster; see docs/SWEEPS.md."),
        batch: int = typer.Option(4, "--batch", min=1, help="Jobs sharing a turbulence (same "
                                  "r0, seed, duration) run together in one worker, up to "
                                  "this many: the atmosphere is computed once for them; "
                                  "their numbers do not change (1: one job per task; "
                                  "analytic jobs: at least 16 per task)."),
        dry_run: bool = typer.Option(False, "--dry-run", help="List the jobs; run nothing."),
        select: str = typer.Option(None, "--select", help="Run only grid jobs matching a "
                                   "pandas query, e.g. 'mag < 5 and stages == 2'."),
        force_new: bool = typer.Option(False, "--force-new", help="Start a new results file "
                                       "even if one exists (the old one is kept as .bak)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress output."),
        fidelity: str = typer.Option(None, "--fidelity", metavar="NAME",
                                     help=f"Override the spec's sweep.fidelity: one of "
                                          f"{', '.join(FIDELITIES)} (recorded in the "
                                          f"results file)."),
    ):
        """Run a parameter sweep into one crash-safe, resumable HDF5 results file.

        Example: cao-sweep run sweeps/default.toml --jobs 2
        """
        from caosweep.sweep.backends import check_backend
        from caosweep.sweep.executor import SweepRunner, SweepStopped

        check_backend(backend, scheduler)
        spec = load_spec(spec_path or DEFAULT_SPEC)
        if fidelity is not None:
            spec = with_fidelity(spec, fidelity)
        out_path = Path(out) if out else Path("results") / f"{spec.name}.h5"
        if not dry_run:
            check_writable_file(out_path, "--out")
        printer = ProgressPrinter(quiet)
        runner = SweepRunner(spec, out_path, n_jobs=jobs, backend=backend, select=select,
                             on_event=printer, force_new=force_new, scheduler=scheduler,
                             batch_size=batch)
        if dry_run:
            _dry_run(runner, out_path)
            return
        t0 = time.perf_counter()
        try:
            prog = runner.run()
        except SweepStopped as exc:         # disk full: what finished is kept
            printer.close()
            typer.echo(f"cao-sweep: stopped: {exc}", err=True)
            raise typer.Exit(1) from None
        printer.close()
        from caosweep.store.hdf5 import read_table

        df = read_table(out_path)
        n_div = int((df["status"] == "diverged").sum())
        n_fail = int((df["status"] == "failed").sum())
        typer.echo(f"{out_path}: {int((df['status'] != 'missing').sum())}/{len(df)} jobs done "
                   f"({prog.skipped} already there), {n_div} diverged, {n_fail} failed, "
                   f"{time.perf_counter() - t0:.0f} s")
        if n_fail:
            raise typer.Exit(1)


def _dry_run(runner, out_path: Path) -> None:
    import pandas as pd

    from caosweep.store.hdf5 import finished_keys
    from caosweep.store.parts import list_parts

    runner.check_compatible()
    jobs = runner.planned_jobs()
    done = set(list_parts(runner.parts))
    if out_path.exists():
        try:
            done |= finished_keys(out_path)
        except Exception:
            pass
    rows = [dict(index=j.index, kind=j.kind, key=j.key,
                 **{k: j.params[k] for k in CONFIG_PARAMETERS}, done=j.key in done)
            for j in jobs]
    df = pd.DataFrame(rows)
    spec = runner.spec
    n_done = int(df["done"].sum()) if len(df) else 0
    typer.echo(f"sweep {spec.name!r}: {len(df)} jobs known now, {n_done} already "
               f"done -> {out_path}")
    from caosweep.sweep.gainsearch import estimate_jobs, uses_rounds

    if uses_rounds(spec):
        typer.echo(f"gain searches ({spec.gain_optimizer}"
                   + (", rate_search2" if spec.rate_search2 else "")
                   + (", joint_gains" if spec.joint_gains else "")
                   + f"): about {estimate_jobs(spec)} search jobs, asked in rounds as the "
                   f"searches go, then the grid")
    elif spec.uses_factors:
        typer.echo("gain factors: the stage-2 search and the grid jobs are listed once the "
                   "individual optima are known (after the stage-1 search below)")
    if "budget" in spec.outputs:
        typer.echo("outputs budget: the budget jobs (one per flux point and section) are "
                   "known once the grid has finished")
    if len(df):
        with pd.option_context("display.max_rows", 500, "display.width", 160):
            typer.echo(df.to_string(index=False))
