"""``cao-sweep status``: the progress and failures of a sweep's results file."""

from __future__ import annotations

import typer

from caosweep.cli.files import existing_results, in_progress


def register(app: typer.Typer) -> None:
    @app.command("status")
    def status_cmd(path: str = typer.Argument(..., help="Results file (.h5).")):
        """Print the progress and failures of a sweep.

        Example: cao-sweep status results/default.h5
        """
        from caosweep.store.hdf5 import read_attrs, read_consistent, read_table

        p = existing_results(path)
        attrs, df = read_consistent(p, lambda q: (read_attrs(q), read_table(q)))
        counts = df["status"].value_counts().to_dict()
        typer.echo(f"{p}: sweep {attrs.get('sweep_name')!r}, created {attrs.get('created_utc')}"
                   f", commit {str(attrs.get('git_commit'))[:10]}"
                   + (" (dirty)" if attrs.get("git_dirty") else ""))
        typer.echo(f"jobs: {len(df)}  " + "  ".join(f"{k}: {v}" for k, v in
                                                   sorted(counts.items())))
        running = in_progress(p)
        if running:
            typer.echo(running)
        for _, row in df[df["status"].isin(["failed", "diverged"])].iterrows():
            typer.echo(f"  {row['status']:8s} {row['key']} {row['kind']} mag={row['mag']:g} "
                       f"r0={row['r0']:g} {row['beam']} split={row['split']:g} "
                       f"g1={row['gain1']:g} g2={row['gain2']:g}: {row['message']}")
