"""``cao-sweep optical-gains``: modal optical gains of the stage-2 pyramid (paper Sec. 3.1,
Fig. "OpticalGain"; method of Deo et al. 2018, ``docs/physics/optical_gains.md``).

At the pyramid's real operating point (default ``--operating-point cao``): runs the CAO,
records the CAO residual screens the pyramid measures after the burn-in, computes the gain
of every stage-2 KL mode around them and iterates with optical-gain compensation until the
mean changes by less than 2 %; the value around the stage-1 residual (stage 1 alone) is
printed beside it.  ``--operating-point stage1`` computes only the latter.  ``--plot FILE``
draws the gain against the mode index.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from caosweep.cli.simulate import job_config
from caosweep.config import ConfigError


def register(app: typer.Typer) -> None:
    @app.command("optical-gains")
    def optical_gains_cmd(
        r0: float = typer.Option(None, "--r0", help="Fried parameter at 550 nm [m]."),
        mag: float = typer.Option(None, "--mag", help="Guide-star I magnitude."),
        split: float = typer.Option(None, "--split", help="Grey split: fraction to stage 1."),
        dichroic: bool = typer.Option(False, "--dichroic", help="J to stage 1, I to stage 2."),
        gain1: float = typer.Option(None, "--gain1", help="Stage-1 integrator gain."),
        burn_in: float = typer.Option(None, "--burn-in", help="Stage-1 burn-in [s]."),
        seed: int = typer.Option(None, "--seed", help="Random seed of the stage-1 run."),
        screens: int = typer.Option(10, "--screens", min=1,
                                    help="Stage-1 residual screens averaged."),
        spacing: float = typer.Option(0.01, "--spacing",
                                      help="Time between residual screens [s]."),
        sets: list[str] = typer.Option(None, "--set", help="Override KEY=VALUE (repeatable)."),
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
        plot: str = typer.Option(None, "--plot", help="Write the gain curve to FILE.png."),
        operating_point: str = typer.Option(
            "cao", "--operating-point",
            help="Residual the gains are computed around: 'cao' (closed-loop CAO "
                 "residual, iterated with compensation) or 'stage1' (stage-1 residual)."),
    ):
        """Optical gain of each stage-2 KL mode around the residual the pyramid sees.

        Example: cao-sweep optical-gains --r0 0.10 --mag 7.41 --json
        """
        from caosweep.engine.optical_gains import OPERATING_POINTS, estimate_optical_gains

        if not spacing > 0:
            raise ConfigError(f"--spacing: must be > 0, got {spacing:g}")
        if plot:
            from caosweep.cli.files import check_writable_file
            check_writable_file(Path(plot), "--plot")         # before any work
        if operating_point not in OPERATING_POINTS:
            raise ConfigError(f"--operating-point: must be one of "
                              f"{', '.join(OPERATING_POINTS)}, got {operating_point!r}")
        cfg = job_config(sets, stages=None, r0=r0, mag=mag, split=split, dichroic=dichroic,
                         gain1=gain1, gain2=None, duration=None, burn_in=burn_in, seed=seed,
                         noise=None)
        from caosweep.engine.calibration import calibrate

        cal = calibrate(cfg)
        og = estimate_optical_gains(cfg, n_screens=screens, spacing_s=spacing,
                                    calibration=cal, operating_point=operating_point)
        s1 = og if operating_point == "stage1" else estimate_optical_gains(
            cfg, n_screens=screens, spacing_s=spacing, calibration=cal,
            operating_point="stage1")
        doc = og.summary()
        where = "closed-loop CAO residual screens (iterated with compensation)" \
            if operating_point == "cao" else "stage-1 residual screens"
        doc.update(beam=cfg.beam.mode, split=cfg.beam.split if cfg.beam.mode == "grey"
                   else None, gain1=cfg.stage1.gain, gain2=cfg.stage2.gain,
                   seed=cfg.run.seed, stage1_mean=s1.mean,
                   stage1_residual_rms_nm=s1.summary()["residual_rms_nm"],
                   method="Deo et al. 2018 modal: projection of the push-pull response "
                          f"around {where} onto the flat interaction matrix column")
        title = (f"stage-2 pyramid optical gains, r0 = {cfg.atmosphere.r0_m:g} m, "
                 f"I = {cfg.star.mag_I:g}")
        if plot:
            from caosweep.report.figures.optical_gains import plot_optical_gains

            plot_optical_gains(Path(plot), og, title)
        if json_out:
            typer.echo(json.dumps(doc))
            return
        typer.echo(f"r0: {cfg.atmosphere.r0_m:g} m   I mag: {cfg.star.mag_I:g}   beam: "
                   f"{cfg.beam.mode}" + (f" {cfg.beam.split:g}/{1 - cfg.beam.split:g}"
                                         if cfg.beam.mode == "grey" else ""))
        name = "CAO residual" if operating_point == "cao" else "stage-1 residual"
        typer.echo(f"{name}: {doc['residual_rms_nm']:.1f} nm RMS "
                   f"({doc['residual_rms_rad_at_wfs']:.2f} rad at "
                   f"{og.wavelength_m * 1e9:.0f} nm), {og.n_screens} screens "
                   f"{spacing:g} s apart")
        if operating_point == "cao":
            typer.echo("mean after each CAO run (the first uncompensated): " +
                       ", ".join(f"{v:.3f}" for v in og.iteration_means))
        typer.echo(f"mean optical gain over {og.n_modes} modes: {og.mean:.3f}")
        if operating_point == "cao":
            typer.echo(f"around the stage-1 residual instead "
                       f"({doc['stage1_residual_rms_nm']:.1f} nm RMS): {s1.mean:.3f}")
        typer.echo("optical gain per mode (mode number: gain):")
        for a in range(0, og.n_modes, 10):
            typer.echo("  " + "  ".join(f"{i + 1:3d}:{og.gains[i]:.3f}"
                                        for i in range(a, min(a + 10, og.n_modes))))
        if plot:
            typer.echo(f"plot: {plot}")
