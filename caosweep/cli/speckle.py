"""``cao-sweep speckle``: speckle lifetime after stage 1 alone and after the CAO (paper
Sec. 3.3, Fig. "CORRCOEFF"; method after Milli et al. 2016, ``docs/physics/speckle.md``).

Runs the paper's speckle-lifetime case (r0 = 0.157 m, wind x 1.5, 2.5 s of coronagraphic
short exposures at every stage-2 step) once with stage 1 alone and once with both stages
(same seed: same turbulence and stage-1 noise), streams the pixel time series of the
annuli A1, A2, A3 into temporal autocorrelations and prints the 1/e decorrelation times.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from caosweep.cli.simulate import _Progress, job_config
from caosweep.config import ConfigError

#: Run labels in the output, by number of stages.
LABELS = {1: "stage1", 2: "cao"}


def register(app: typer.Typer) -> None:
    @app.command("speckle")
    def speckle_cmd(
        duration: float = typer.Option(2.5, "--duration",
                                       help="Analysed time after the burn-in [s]."),
        r0: float = typer.Option(0.157, "--r0", help="Fried parameter at 550 nm [m]."),
        wind_scale: float = typer.Option(1.5, "--wind-scale",
                                         help="Factor on every layer's wind speed."),
        mag: float = typer.Option(None, "--mag", help="Guide-star I magnitude."),
        split: float = typer.Option(None, "--split", help="Grey split: fraction to stage 1."),
        dichroic: bool = typer.Option(False, "--dichroic", help="J to stage 1, I to stage 2."),
        gain1: float = typer.Option(None, "--gain1", help="Stage-1 integrator gain."),
        gain2: float = typer.Option(None, "--gain2", help="Stage-2 integrator gain."),
        seed: int = typer.Option(None, "--seed", help="Random seed (both runs)."),
        every: int = typer.Option(1, "--every", min=1,
                                  help="Science frame every N stage-2 steps (1 = 4 kHz)."),
        max_lag: float = typer.Option(0.5, "--max-lag", help="Largest lag [s]."),
        stages: str = typer.Option("1,2", "--stages",
                                   help="Runs: '1,2' (stage 1 alone and CAO), '1' or '2'."),
        sets: list[str] = typer.Option(None, "--set", help="Override KEY=VALUE (repeatable)."),
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
        plot: str = typer.Option(None, "--plot", help="Write CORRCOEFF.png into DIR."),
    ):
        """Speckle decorrelation times in A1, A2, A3 for stage 1 alone and the CAO.

        Example: cao-sweep speckle --duration 2.5 --json --plot figures/
        """
        from caosweep.engine.calibration import calibrate
        from caosweep.engine.speckle import run_speckle, speckle_run_config

        try:
            runs = sorted({int(s) for s in stages.split(",") if s.strip()})
        except ValueError:
            raise ConfigError(f"--stages: must be '1,2', '1' or '2', got {stages!r}") from None
        if not runs or any(s not in LABELS for s in runs):
            raise ConfigError(f"--stages: must be '1,2', '1' or '2', got {stages!r}")
        if not duration > 0:
            raise ConfigError(f"--duration: must be > 0, got {duration:g}")
        if not max_lag > 0:
            raise ConfigError(f"--max-lag: must be > 0, got {max_lag:g}")
        if plot:
            from caosweep.cli.files import check_writable_dir
            check_writable_dir(Path(plot), "--plot")          # before any work
        base = job_config(sets, stages=None, r0=None, mag=mag, split=split,
                          dichroic=dichroic, gain1=gain1, gain2=gain2, duration=None,
                          burn_in=None, seed=seed, noise=None)
        cal = None
        curves, results, cfgs = {}, {}, {}
        for st in runs:
            cfg = speckle_run_config(base, st, duration, every, r0, wind_scale)
            if cal is None:
                cal = calibrate(cfg)
            prog = None if json_out else _Progress(cfg.run.duration_s)
            if not json_out:
                typer.echo(f"running {LABELS[st]}: {cfg.run.duration_s:g} s simulated "
                           f"(burn-in {cfg.run.burn_in_s:g} s), science frame every "
                           f"{every} step(s) = {1 / (every * cfg.step_s):g} Hz", err=True)
            curves[LABELS[st]], results[LABELS[st]] = run_speckle(cfg, max_lag, cal,
                                                                  progress=prog)
            cfgs[LABELS[st]] = cfg
        first = next(iter(curves.values()))
        doc = {
            "decorrelation_time_s": {k: c.summary()["decorrelation_time_s"]
                                     for k, c in curves.items()},
            "decorrelation_time_pooled_s": {k: c.summary()["decorrelation_time_pooled_s"]
                                            for k, c in curves.items()},
            "lag_s": [float(v) for v in first.lag_s],
            "correlation": {k: c.summary()["correlation"] for k, c in curves.items()},
            "correlation_pooled": {k: c.summary()["correlation_pooled"]
                                   for k, c in curves.items()},
            "n_pixels": first.n_pixels, "n_frames": first.n_frames,
            "frame_interval_s": first.frame_interval_s,
            "annuli_lambda_d": {k: list(v) for k, v in first.annuli_lambda_d.items()},
            "two_component": {k: {n: fit.summary() for n, fit in c.two_component().items()}
                              for k, c in curves.items()},
            "wfe_nm": {k: r.wfe_nm for k, r in results.items()},
            "r0_m": r0, "wind_scale": wind_scale, "duration_s": duration,
            "mag_I": next(iter(cfgs.values())).star.mag_I,
            "definition": "first lag where the pixel-averaged mean-removed temporal "
                          "autocorrelation falls to 1/e (linear interpolation); 'pooled': "
                          "the same for the variance-weighted average; 'two_component': "
                          "least-squares fit F exp(-tau/t_fast) + (1-F) exp(-tau/t_slow) "
                          "of the pixel-averaged curve (fast_fraction F, slow_time_s)",
        }
        if plot:
            zoom = min(max_lag, 0.02)
            from caosweep.report.figures.speckle import plot_speckle

            path = plot_speckle(Path(plot), curves, zoom)
        if json_out:
            typer.echo(json.dumps(doc))
            return
        typer.echo(f"r0 {r0:g} m, wind x {wind_scale:g}, {first.n_frames} frames at "
                   f"{1 / first.frame_interval_s:g} Hz, lags up to {max_lag:g} s")
        for k, r in results.items():
            typer.echo(f"  {k}: WFE {r.wfe_nm:.1f} nm RMS")
        typer.echo("decorrelation time (1/e) [ms]:")
        names = list(first.correlation)
        typer.echo("  " + " " * 16 + "".join(f"{n:>10}" for n in names))
        for attr, suffix in (("decorrelation_time_s", ""),
                             ("decorrelation_time_pooled_s", " (pooled)")):
            for k, c in curves.items():
                vals = [getattr(c, attr)[n] for n in names]
                typer.echo(f"  {k + suffix:<16}" + "".join(
                    f"{v * 1e3:10.2f}" if math.isfinite(v) else f"{'> max lag':>10}"
                    for v in vals))
        typer.echo("two components (fast fraction / slow time [ms]):")
        for k, c in curves.items():
            fits = c.two_component()
            typer.echo(f"  {k:<16}" + "".join(
                f"{fits[n].fast_fraction:5.2f}/{fits[n].slow_time_s * 1e3:<7.1f}"
                if math.isfinite(fits[n].slow_time_s) else f"{'n/a':>13}" for n in names))
        if plot:
            typer.echo(f"plot: {path}")
