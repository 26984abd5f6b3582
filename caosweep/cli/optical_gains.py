"""``cao-sweep optical-gains``: modal optical gains of the stage-2 pyramid (paper Sec. 3.1,
Fig. "OpticalGain"; method of Deo et al. 2018, ``docs/physics/optical_gains.md``).

Runs stage 1 alone at the requested operating point, records stage-1 residual screens after
the burn-in and prints the optical gain of every stage-2 KL mode around them; ``--plot FILE``
draws the gain against the mode index.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from caosweep.cli.simulate import job_config
from caosweep.config import ConfigError


def write_plot(path: Path, og, title: str) -> None:
    """Optical gain against the KL mode number (with the standard error over screens)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    modes = np.arange(1, og.n_modes + 1)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(modes, og.gains, "b.-", label=f"mean over modes {og.mean:.3f}")
    se = og.standard_error
    if np.all(np.isfinite(se)):
        ax.fill_between(modes, og.gains - se, og.gains + se, color="b", alpha=0.2,
                        label=f"standard error ({og.n_screens} screens)")
    ax.set_xlabel("stage-2 KL mode")
    ax.set_ylabel("optical gain")
    ax.set_ylim(0, 1.05)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
    ):
        """Optical gain of each stage-2 KL mode around stage-1 residual screens.

        Example: cao-sweep optical-gains --r0 0.10 --mag 7.41 --json
        """
        from caosweep.engine.optical_gains import estimate_optical_gains

        if not spacing > 0:
            raise ConfigError(f"--spacing: must be > 0, got {spacing:g}")
        if plot:
            from caosweep.cli.run import check_writable_file
            check_writable_file(Path(plot), "--plot")         # before any work
        cfg = job_config(sets, stages=None, r0=r0, mag=mag, split=split, dichroic=dichroic,
                         gain1=gain1, gain2=None, duration=None, burn_in=burn_in, seed=seed,
                         noise=None)
        og = estimate_optical_gains(cfg, n_screens=screens, spacing_s=spacing)
        doc = og.summary()
        doc.update(beam=cfg.beam.mode, split=cfg.beam.split if cfg.beam.mode == "grey"
                   else None, gain1=cfg.stage1.gain, seed=cfg.run.seed,
                   method="Deo et al. 2018 modal: projection of the push-pull response "
                          "around stage-1 residual screens onto the flat interaction "
                          "matrix column")
        title = (f"stage-2 pyramid optical gains, r0 = {cfg.atmosphere.r0_m:g} m, "
                 f"I = {cfg.star.mag_I:g}")
        if plot:
            write_plot(Path(plot), og, title)
        if json_out:
            typer.echo(json.dumps(doc))
            return
        typer.echo(f"r0: {cfg.atmosphere.r0_m:g} m   I mag: {cfg.star.mag_I:g}   beam: "
                   f"{cfg.beam.mode}" + (f" {cfg.beam.split:g}/{1 - cfg.beam.split:g}"
                                         if cfg.beam.mode == "grey" else ""))
        typer.echo(f"stage-1 residual: {doc['residual_rms_nm']:.1f} nm RMS "
                   f"({doc['residual_rms_rad_at_wfs']:.2f} rad at "
                   f"{og.wavelength_m * 1e9:.0f} nm), {og.n_screens} screens "
                   f"{spacing:g} s apart")
        typer.echo(f"mean optical gain over {og.n_modes} modes: {og.mean:.3f}")
        typer.echo("optical gain per mode (mode number: gain):")
        for a in range(0, og.n_modes, 10):
            typer.echo("  " + "  ".join(f"{i + 1:3d}:{og.gains[i]:.3f}"
                                        for i in range(a, min(a + 10, og.n_modes))))
        if plot:
            typer.echo(f"plot: {plot}")
