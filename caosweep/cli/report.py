"""``cao-sweep report``: figures, tables and an index.html from a results file."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    @app.command("report")
    def report_cmd(
        path: str = typer.Argument(..., metavar="FILE.h5", help="Results file (complete or "
                                   "partial)."),
        out: str = typer.Option(None, "--out", help="Report directory (default "
                                "results/<name>-report/)."),
        compare: str = typer.Option(None, "--compare", metavar="B.h5",
                                    help="A second results file (the same sweep at another "
                                         "fidelity) to overlay: figure 'fidelity overlay'."),
    ):
        """Write a self-contained report: index.html, PNG figures with their data as CSV,
        summary.csv / summary.md.

        Example: cao-sweep report results/default.h5 --out results/default-report
        """
        from pathlib import Path

        from caosweep.cli.files import check_writable_dir, in_progress
        from caosweep.report import build_report, default_out_dir

        if Path(path).is_file():            # else build_report says what is wrong with it
            check_writable_dir(Path(out) if out else default_out_dir(path), "--out")
        running = in_progress(Path(path))
        if running:
            typer.echo(f"note: {running}: reporting the jobs finished so far", err=True)
        rep = build_report(path, out, compare=compare)
        for note in rep.notes:
            typer.echo(f"note: {note}", err=True)
        typer.echo(f"{rep.index}: {len(rep.figures)} figures, {len(rep.summary)} summary rows")
