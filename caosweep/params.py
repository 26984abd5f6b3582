"""The job parameters: one table of their names, for every layer.

A parameter of a job has one name (``r0``) used as the sweep axis (``[axes] r0``), the
column and grid dataset of a results file (``/jobs/r0``, ``/grid/r0``), the dimension or
coordinate of :func:`caosweep.store.xarray_view.open_sweep` and the option of the one-job
commands (``--r0``); :data:`PARAMS` says which configuration key it sets
(``atmosphere.r0_m``), its unit and what it is.  Expansion (caosweep.sweep.expand), the
executor, the store and the CLI read their names from here.

The spec's checks of axis values use :attr:`Param.lo` / ``hi`` / ``lo_open`` / ``integer``
(``beam`` has its own values: "dichroic" or grey fractions; ``controller2`` the names of
:data:`caosweep.config.STAGE2_CONTROLLERS`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, TypedDict


@dataclass(frozen=True)
class Param:
    """One job parameter (see the module docstring)."""

    name: str                          # axis, /jobs column, xarray name
    config_key: str | None             # the SystemConfig key it sets (None: none)
    option: str | None                 # option of the one-job commands (None: none)
    unit: str                          # units attribute ("" = dimensionless or a label)
    description: str                   # one line, without the unit
    lo: float | None = None            # allowed axis values: >= lo (> lo if lo_open) ...
    hi: float | None = None            # ... and <= hi
    lo_open: bool = False
    integer: bool = False

    @property
    def help(self) -> str:
        """Help text of the command-line option (a magnitude's unit goes without saying)."""
        return self.description + (f" [{self.unit}]." if self.unit not in ("", "mag") else ".")


#: The job parameters, in the order of the sweep axes (the last axis varies fastest).
PARAMS: dict[str, Param] = {p.name: p for p in (
    Param("mag", "star.mag_I", "--mag", "mag", "Guide-star I magnitude", -5, 25),
    Param("r0", "atmosphere.r0_m", "--r0", "m", "Fried parameter at 550 nm", 0, 10,
          lo_open=True),
    Param("split", "beam.split", "--split", "", "Grey split: fraction of the I light to "
          "stage 1", 0, 1),
    Param("beam", "beam.mode", "--dichroic", "", "Beam splitting: grey or dichroic (J to "
          "stage 1, I to stage 2)"),
    Param("gain1", "stage1.gain", "--gain1", "", "Stage-1 integrator gain", 0, 2),
    Param("gain2", "stage2.gain", "--gain2", "", "Stage-2 integrator gain", 0, 2),
    Param("gain1_factor", None, None, "", "Stage-1 gain / its individual optimum", 0, 10,
          lo_open=True),
    Param("gain2_factor", None, None, "", "Stage-2 gain / its individual optimum", 0, 10,
          lo_open=True),
    Param("stages", "run.stages", "--stages", "", "1 = stage 1 alone, 2 = CAO", 1, 2,
          integer=True),
    Param("controller2", "stage2.controller", None, "", "Stage-2 controller "
          "(config.STAGE2_CONTROLLERS; docs/CONTROLLERS.md)"),
)}

class JobParams(TypedDict):
    """The parameters of one job (``Job.params``): a plain dict with these keys, named and
    described by :data:`PARAMS`.  ``beam`` is the beam mode ("grey" or "dichroic"); the gain
    factors are NaN unless they are axes."""

    mag: float
    r0: float
    beam: str
    split: float
    gain1: float
    gain2: float
    stages: int
    gain1_factor: float
    gain2_factor: float
    controller2: str


#: Sweep axes, in spec order.
AXES = tuple(PARAMS)
#: The parameters as columns of /jobs, in the file's column order (JobParams' order).
JOB_PARAMETERS = tuple(JobParams.__annotations__)
#: The parameters that are configuration values (all but the gain factors), /jobs order.
CONFIG_PARAMETERS = tuple(n for n in JOB_PARAMETERS if PARAMS[n].config_key is not None)
#: The parameters an individual gain optimum depends on (a "flux point").
FLUX_POINT = ("mag", "r0", "beam", "split")
#: Units of the parameters and of the other /jobs columns.
UNITS = {**{p.name: p.unit for p in PARAMS.values()},
         "seed": "", "index": "", "key": "", "kind": ""}


def config_overrides(params: dict[str, Any]) -> dict[str, Any]:
    """The configuration overrides (dotted keys) of the parameters in ``params`` that set
    one (the gain factors set none: expansion turns them into gains)."""
    return {PARAMS[n].config_key: v for n, v in params.items()
            if n in PARAMS and PARAMS[n].config_key is not None}


def params_of_config(cfg) -> dict[str, Any]:
    """The parameters that a configuration (a SystemConfig) holds, by name."""
    out = {}
    for p in PARAMS.values():
        if p.config_key is not None:
            sec, name = p.config_key.split(".")
            out[p.name] = getattr(getattr(cfg, sec), name)
    return out
