"""``cao-sweep export``: a results file out as one CSV row per job and/or FITS images."""

from __future__ import annotations

from pathlib import Path

import typer

from caosweep.cli import output
from caosweep.cli.files import (
    check_writable_dir,
    check_writable_file,
    existing_results,
    in_progress,
)
from caosweep.sweep.spec import SpecError


def register(app: typer.Typer) -> None:
    @app.command("export")
    def export_cmd(path: str = typer.Argument(..., help="Results file (.h5)."),
                   csv: str = typer.Option(None, "--csv", help="Write one row per job here."),
                   fits: str = typer.Option(None, "--fits", metavar="DIR",
                                            help="Write each job's PSF and coronagraphic "
                                                 "image as FITS into DIR (needs the 'fits' "
                                                 "extra: astropy).")):
        """Export a results file: one CSV row per job (key, axes, scalar results), and/or
        one FITS file per job with its PSF and coronagraphic image (pixel scale in mas,
        wavelength and configuration in the headers).

        Example: cao-sweep export results/default.h5 --csv default.csv --fits default-fits/
        """
        from caosweep.store.hdf5 import read_consistent, read_table

        p = existing_results(path)
        if not csv and not fits:
            raise SpecError("export: give --csv OUT.csv and/or --fits DIR")
        if fits:
            from caosweep.store import fits_export

            if not fits_export.available():
                raise SpecError(f"--fits: {fits_export.MISSING_MESSAGE}")
        if csv:
            check_writable_file(Path(csv), "--csv")
        if fits:
            check_writable_dir(Path(fits), "--fits")
        running = in_progress(p)
        if running:
            output.info(f"note: {running}: exporting the jobs finished so far")
        if csv:
            df = read_consistent(p, read_table)
            df.to_csv(csv, index=False, float_format="%.17g")
            typer.echo(f"{csv}: {len(df)} rows")
        if fits:
            res = read_consistent(p, lambda q: fits_export.export_fits(q, fits))
            for note in res.notes:
                output.info(f"note: {note}")
            typer.echo(f"{fits}: {len(res.files)} FITS files ({res.skipped} jobs without "
                       f"images skipped), index {res.index}")
