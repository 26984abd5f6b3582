"""``cao-sweep photometry``: photons per subaperture per frame on both wavefront sensors."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from caosweep.cli.system import resolve_config
from caosweep.config import ConfigError, apply_overrides
from caosweep.optics.photometry import photon_budget
from caosweep.params import config_overrides


def register(app: typer.Typer) -> None:
    @app.command("photometry")
    def photometry(
        mag: Annotated[float | None, typer.Option(
            "--mag", help="Guide-star I magnitude (default: star.mag_I, 7.41).")] = None,
        split: Annotated[float | None, typer.Option(
            "--split", help="Grey beam splitter: fraction of the I light sent to stage 1 "
                            "(0..1).")] = None,
        dichroic: Annotated[bool, typer.Option(
            "--dichroic", help="Dichroic: all J light to stage 1, all I light to "
                               "stage 2.")] = False,
        sets: Annotated[list[str] | None, typer.Option(
            "--set", help="Override KEY=VALUE, e.g. star.color_I_minus_J=2.06 "
                          "(repeatable).")] = None,
        json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    ):
        """Photon budget: detected photons per subaperture per frame on stages 1 and 2.

        Example: cao-sweep photometry --mag 3 --split 0.8
        """
        if split is not None and dichroic:
            raise ConfigError("--split and --dichroic are exclusive: a grey split sends "
                              "I light to both stages, a dichroic splits I and J")
        cfg = resolve_config(sets)
        given = {"mag": mag, "split": split,
                 "beam": "dichroic" if dichroic else "grey" if split is not None else None}
        over = config_overrides({k: v for k, v in given.items() if v is not None})
        cfg = apply_overrides(cfg, over)
        budget = photon_budget(cfg)
        if json_out:
            typer.echo(json.dumps(budget, indent=2, sort_keys=True))
            return
        mode = budget["beam_mode"]
        split_txt = f" (split {budget['split']:g} to stage 1)" if mode == "grey" else ""
        typer.echo(f"beam: {mode}{split_txt}; star I = {budget['mag_I']:.2f}, "
                   f"J = {budget['mag_J']:.2f}")
        s1, s2 = budget["stage1"], budget["stage2"]
        zp = budget["zero_points_photons_s_m2"]
        rows = [
            ("", "stage 1", "stage 2"),
            ("WFS", s1["wfs"], s2["wfs"]),
            ("band", s1["band"], s2["band"]),
            ("magnitude", f"{s1['magnitude']:.2f}", f"{s2['magnitude']:.2f}"),
            ("light fraction", f"{s1['light_fraction']:.3g}", f"{s2['light_fraction']:.3g}"),
            ("zero point [ph/s/m2]", f"{zp[s1['band']]:.3e}", f"{zp[s2['band']]:.3e}"),
            ("flux [ph/s/m2]", f"{s1['photon_flux_s_m2']:.3e}",
             f"{s2['photon_flux_s_m2']:.3e}"),
            ("rate [Hz]", f"{s1['rate_hz']:g}", f"{s2['rate_hz']:g}"),
            ("subaperture [m]", f"{s1['subaperture_m']:.4f}", f"{s2['subaperture_m']:.4f}"),
            ("transmission x QE", f"{s1['transmission'] * s1['qe']:g}",
             f"{s2['transmission'] * s2['qe']:g}"),
            ("photons/subap/frame", f"{s1['photons_per_subap_frame']:.1f}",
             f"{s2['photons_per_subap_frame']:.1f}"),
        ]
        widths = [max(len(r[k]) for r in rows) for k in range(3)]
        for r in rows:
            typer.echo(f"  {r[0]:<{widths[0]}}  {r[1]:>{widths[1]}}  {r[2]:>{widths[2]}}")
