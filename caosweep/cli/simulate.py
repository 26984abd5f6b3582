"""``cao-sweep simulate``: run one closed-loop job and print its result."""

from __future__ import annotations

import json
import sys
import time
from typing import Annotated

import typer

from caosweep.cli import output
from caosweep.cli.system import resolve_config
from caosweep.config import ConfigError, apply_overrides
from caosweep.params import PARAMS, config_overrides


def job_config(sets, *, stages, r0, mag, split, dichroic, gain1, gain2, duration, burn_in,
               seed, noise):
    """The configuration of one job from the command-line options (None = default)."""
    cfg = resolve_config(sets)
    given = {"stages": stages, "r0": r0, "mag": mag, "split": split, "gain1": gain1,
             "gain2": gain2}
    o = config_overrides({k: v for k, v in given.items() if v is not None})
    for key, val in (("run.duration_s", duration), ("run.burn_in_s", burn_in),
                     ("run.seed", seed), ("run.noise", noise)):
        if val is not None:
            o[key] = val
    if dichroic and split is not None:
        raise ConfigError("--split and --dichroic: give one or the other")
    if dichroic:
        o[PARAMS["beam"].config_key] = "dichroic"
    elif split is not None:
        o[PARAMS["beam"].config_key] = "grey"
    if "run.burn_in_s" not in o and "run.duration_s" in o:
        o["run.burn_in_s"] = min(cfg.run.burn_in_s, 0.5 * o["run.duration_s"])
    return apply_overrides(cfg, o)


class _Progress:
    """A one-line progress display on a terminal (nothing in plain mode, i.e. not a
    terminal or ``NO_COLOR`` set, or under ``cao-sweep --quiet``)."""

    def __init__(self, total_s: float):
        self.enabled = not output.plain(sys.stderr) and not output.is_quiet()
        self.t0 = time.perf_counter()
        self.total_s = total_s

    def __call__(self, frac: float):
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        eta = el / frac * (1 - frac) if frac > 0 else float("nan")
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\r[{bar:<30}] {100 * frac:5.1f}% of {self.total_s:g} s simulated, "
                         f"elapsed {el:5.1f} s, remaining {eta:5.1f} s")
        if frac >= 1:
            sys.stderr.write("\n")
        sys.stderr.flush()


# The options of one job, shared by every command that runs one configuration (simulate,
# budget): declared once here, used as annotations.
# The job parameters' options and help come from caosweep.params.PARAMS.
Stages = Annotated[int, typer.Option(PARAMS["stages"].option, help=PARAMS["stages"].help)]
R0 = Annotated[float, typer.Option(PARAMS["r0"].option, help=PARAMS["r0"].help)]
Mag = Annotated[float, typer.Option(PARAMS["mag"].option, help=PARAMS["mag"].help)]
Split = Annotated[float, typer.Option(PARAMS["split"].option, help=PARAMS["split"].help)]
Dichroic = Annotated[bool, typer.Option(PARAMS["beam"].option, help="J to stage 1, I to "
                                        "stage 2 (default: grey).")]
Gain1 = Annotated[float, typer.Option(PARAMS["gain1"].option, help=PARAMS["gain1"].help)]
Gain2 = Annotated[float, typer.Option(PARAMS["gain2"].option, help=PARAMS["gain2"].help)]
Duration = Annotated[float, typer.Option("--duration", help="Simulated time [s].")]
BurnIn = Annotated[float, typer.Option("--burn-in", help="Burn-in excluded [s].")]
Seed = Annotated[int, typer.Option("--seed", help="Random seed of the job.")]
Noise = Annotated[bool, typer.Option("--noise/--no-noise", help="WFS photon+read noise.")]
Sets = Annotated[list[str], typer.Option("--set", help="Override KEY=VALUE (repeatable).")]
JsonOut = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]
Fidelity = Annotated[str, typer.Option("--fidelity", help="physical, fast or analytic "
                                       "(docs/ANALYTIC.md); default: run.fidelity.")]


def register(app: typer.Typer) -> None:
    @app.command("simulate")
    def simulate_cmd(
        stages: Stages = None, r0: R0 = None, mag: Mag = None, split: Split = None,
        dichroic: Dichroic = False, gain1: Gain1 = None, gain2: Gain2 = None,
        duration: Duration = None, burn_in: BurnIn = None, seed: Seed = None,
        noise: Noise = None, sets: Sets = None, json_out: JsonOut = False,
        out: str = typer.Option(None, "--out", help="Also write the result to FILE.h5."),
        fidelity: Fidelity = None,
    ):
        """Run one closed-loop simulation of the CAO system.

        Example: cao-sweep simulate --stages 2 --r0 0.157 --mag 5 --split 0.8 --duration 0.5
        """
        from caosweep.engine.loop import simulate

        cfg = job_config(sets, stages=stages, r0=r0, mag=mag, split=split, dichroic=dichroic,
                         gain1=gain1, gain2=gain2, duration=duration, burn_in=burn_in,
                         seed=seed, noise=noise)
        if fidelity is not None:
            cfg = apply_overrides(cfg, {"run.fidelity": fidelity})
        if out:
            from pathlib import Path

            from caosweep.cli.files import check_writable_file

            check_writable_file(Path(out), "--out")     # before the simulation, not after
        prog = _Progress(cfg.run.duration_s) if (not json_out and cfg.run.duration_s > 0.2) \
            else None
        if cfg.run.fidelity == "analytic":           # the analytic tier (issue 18)
            from caosweep.analytic import simulate as analytic

            res = analytic(cfg)
        else:
            res = simulate(cfg, progress=prog)
        if out:
            from caosweep.store.single import write_single_result

            write_single_result(out, cfg, res)
        doc = res.summary()
        if json_out:
            typer.echo(json.dumps(doc))
            return
        typer.echo(f"status: {res.status}" + (f" ({res.message})" if res.message else ""))
        typer.echo(f"stages: {res.stages}   beam: {cfg.beam.mode}"
                   + (f" {cfg.beam.split:g}/{1 - cfg.beam.split:g}"
                      if cfg.beam.mode == "grey" else "")
                   + f"   r0: {cfg.atmosphere.r0_m:g} m   I mag: {cfg.star.mag_I:g}")
        typer.echo(f"photons/subap/frame: stage 1 {res.stage1_photons_per_subap_frame:.1f}, "
                   f"stage 2 {res.stage2_photons_per_subap_frame:.1f}")
        typer.echo(f"WFE [nm RMS]: turbulence {res.wfe_turbulence_nm:.1f}, after stage 1 "
                   f"{res.wfe_stage1_nm:.1f}"
                   + (f", after stage 2 {res.wfe_stage2_nm:.1f}" if res.stages == 2 else ""))
        if res.contrast is not None:
            typer.echo(f"raw contrast at {cfg.science.contrast_separation_mas:g} mas: "
                       f"{res.contrast_40mas:.3g}   Strehl at "
                       f"{cfg.science.wavelength_m * 1e9:.0f} nm: {res.strehl:.3f}")
        typer.echo(f"stage-1 frames: {res.stage1_frames}   loop {res.loop_wall_s:.1f} s, "
                   f"calibration {res.calibration_wall_s:.1f} s, total {res.wall_s:.1f} s")
