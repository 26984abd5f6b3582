"""``cao-sweep system``: print the resolved configuration and its derived quantities."""

from __future__ import annotations

import json

import typer

from caosweep.config import SystemConfig, apply_overrides, parse_set_options


def resolve_config(sets: list[str] | None) -> SystemConfig:
    """The default configuration with ``--set KEY=VALUE`` overrides applied."""
    return apply_overrides(SystemConfig(), parse_set_options(sets or []))


def register(app: typer.Typer) -> None:
    @app.command("system")
    def system(
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
        sets: list[str] = typer.Option(None, "--set", help="Override KEY=VALUE, e.g. "
                                       "stage2.rate_hz=1000 (repeatable)."),
    ):
        """Print the resolved system configuration (paper defaults) and derived values.

        Example: cao-sweep system --set atmosphere.r0_m=0.10 --json
        """
        cfg = resolve_config(sets)
        doc = {"config": cfg.to_dict(), "derived": cfg.derived(),
               "pupil_px": cfg.telescope.pupil_px}
        if json_out:
            typer.echo(json.dumps(doc, indent=2, sort_keys=True))
            return
        for sec, vals in doc["config"].items():
            typer.echo(f"[{sec}]")
            for k, v in vals.items():
                if not isinstance(v, dict):
                    typer.echo(f"  {k} = {v}")
            for k, v in vals.items():            # a stage's sensor section
                if isinstance(v, dict):
                    typer.echo(f"[{sec}.{k}]")
                    for kk, vv in v.items():
                        typer.echo(f"  {kk} = {vv}")
        typer.echo("[derived]")
        for k, v in doc["derived"].items():
            typer.echo(f"  {k} = {v}")
