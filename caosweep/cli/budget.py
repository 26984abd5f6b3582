"""``cao-sweep budget``: the residual of stage 1 alone and of the CAO split into fitting,
servo-lag, aliasing and noise (``docs/physics/budget.md``; engine/budget.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from caosweep.cli.simulate import (
    R0,
    BurnIn,
    Dichroic,
    Duration,
    Gain1,
    Gain2,
    JsonOut,
    Mag,
    Seed,
    Sets,
    Split,
    _Progress,
    job_config,
)


def _fmt_t(v) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v * 1e3:.1f}"


def register(app: typer.Typer) -> None:
    @app.command("budget")
    def budget_cmd(
        r0: R0 = None, mag: Mag = None, split: Split = None, dichroic: Dichroic = False,
        gain1: Gain1 = None, gain2: Gain2 = None, duration: Duration = None,
        burn_in: BurnIn = None, seed: Seed = None, sets: Sets = None,
        json_out: JsonOut = False,
        plot: str = typer.Option(None, "--plot", help="Write the stacked budget figure "
                                 "(budget.png, budget.csv) into DIR."),
    ):
        """Error budget of one configuration: fitting, servo-lag, aliasing and noise, for
        stage 1 alone and for the CAO (six loops on the same turbulence + the DM fit).

        Example: cao-sweep budget --r0 0.157 --mag 5 --duration 0.5 --plot budget/
        """
        from caosweep.engine.budget import SECTIONS, TERMS, run_budget

        if plot:
            from caosweep.cli.files import check_writable_dir

            check_writable_dir(Path(plot), "--plot")          # before any work
        cfg = job_config(sets, stages=None, r0=r0, mag=mag, split=split, dichroic=dichroic,
                         gain1=gain1, gain2=gain2, duration=duration, burn_in=burn_in,
                         seed=seed, noise=None)
        prog = _Progress(cfg.run.duration_s) if not json_out else None
        try:
            b = run_budget(cfg, progress=prog)
        except RuntimeError as exc:
            from caosweep.cli import UserError

            raise UserError(str(exc)) from None
        doc = b.summary()
        if plot:
            from caosweep.report.figures.budget import plot_budget

            plot_budget(doc, Path(plot), title=f"r0 = {cfg.atmosphere.r0_m:g} m, I = "
                        f"{cfg.star.mag_I:g}, {cfg.run.duration_s:g} s")
        if json_out:
            typer.echo(json.dumps(doc))
            return
        for sec in SECTIONS.values():
            typer.echo(f"{sec}:  {'term':<15}{'WFE [nm]':>9}{'diff [nm]':>10}"
                       f"{'A1':>10}{'A2':>10}{'A3':>10}   tau A1/A2/A3 [ms]")
            for t in ("total", *TERMS, "quadrature_sum"):
                r = doc[sec][t]
                a = r["annulus_contrast"]
                d = r["wfe_difference_nm"]
                tau = "/".join(_fmt_t(r["decorrelation_time_s"][k]) for k in ("A1", "A2",
                                                                              "A3"))
                typer.echo(f"        {t:<15}{r['wfe_nm']:9.1f}"
                           f"{'' if d is None else f'{d:.1f}':>10}"
                           f"{a['A1']:10.2e}{a['A2']:10.2e}{a['A3']:10.2e}   {tau}")
