"""Everything the report needs from one results file, read once through ``store``.

:func:`load_sweep` is the report's only input step; figures and tables work on the
:class:`SweepData` it returns.  Bad input (no such file, not HDF5, not a results file)
raises :class:`caosweep.sweep.spec.SpecError` with one line.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from caosweep.store import heatmaps as hms
from caosweep.store.hdf5 import grid_cells, read_attrs, read_table
from caosweep.sweep.spec import SpecError, SweepSpec, parse_spec_text

#: The paper's Proxima Centauri case (I = 7.41): the magnitude of the contrast/PSF figures.
PROXIMA_MAG_I = 7.41


@dataclass
class SweepData:
    """One results file, read for reporting.

    Attributes
    ----------
    path : Path
        The results file.
    name : str
        The sweep's name (attribute ``sweep_name``, else the file stem).
    attrs : dict
        Root attributes (provenance).
    spec : SweepSpec or None
        The spec parsed from ``spec_text`` (None if absent or no longer valid).
    hm : caosweep.store.heatmaps.HeatmapSet
        The heatmaps (from ``/heatmaps``, or computed from the tables).
    table : pandas.DataFrame
        One row per job (read_table): parameters, status, scalar results.
    cell_row : numpy.ndarray
        int array over the axes: the ``table`` row of the grid job of each cell, -1 if none.
    optima : pandas.DataFrame or None
        ``/optima`` (individual gain optimum per flux point), when searched.
    inventory : dict
        What the file holds (:func:`caosweep.store.heatmaps.inventory`).
    base : dict
        The base configuration (JSON of SystemConfig) or {}.
    compare : SweepData or None
        A second results file to overlay (``cao-sweep report A.h5 --compare B.h5``: the
        same sweep at another fidelity), set by ``build_report``.
    """

    path: Path
    name: str
    attrs: dict
    spec: SweepSpec | None
    hm: hms.HeatmapSet
    table: pd.DataFrame
    cell_row: np.ndarray
    optima: pd.DataFrame | None
    inventory: dict
    base: dict = field(default_factory=dict)
    compare: SweepData | None = None

    # ---- convenience ------------------------------------------------------------------
    @property
    def axes(self) -> list[str]:
        return list(self.hm.axes)

    def values(self, axis: str) -> np.ndarray:
        return self.hm.axes[axis]

    def has_axis(self, axis: str, min_len: int = 1) -> bool:
        return axis in self.hm.axes and len(self.hm.axes[axis]) >= min_len

    def metric(self, name: str) -> np.ndarray | None:
        return self.hm.maps.get(name)

    @property
    def duration_s(self) -> float:
        if self.spec is not None:
            return self.spec.duration_s
        return float(self.base.get("run", {}).get("duration_s", math.nan))

    @property
    def burn_in_s(self) -> float:
        if self.spec is not None:
            return self.spec.burn_in_s
        return float(self.base.get("run", {}).get("burn_in_s", math.nan))

    @property
    def stage1_rate_hz(self) -> float:
        return float(self.base.get("stage1", {}).get("rate_hz", 1000.0))

    @property
    def psf_sampling(self) -> float:
        """Science-image pixels per lambda/D."""
        return float(self.base.get("science", {}).get("sampling_px_per_lambda_d", 2.0))

    @property
    def contrast_sep_mas(self) -> float:
        return float(self.base.get("science", {}).get("contrast_separation_mas", 40.0))

    def job_values(self, column: str) -> np.ndarray:
        """``table[column]`` arranged over the grid (object array; None where no job)."""
        vals = self.table[column].to_numpy(dtype=object)
        out = np.full(self.cell_row.shape, None, dtype=object)
        have = self.cell_row >= 0
        out[have] = vals[self.cell_row[have]]
        return out

    def constant(self, column: str):
        """The single value of a job parameter over the grid jobs (None if it varies)."""
        grid = self.table[self.table["kind"] == "grid"] if "kind" in self.table else self.table
        vals = grid[column].dropna().unique() if column in grid else []
        return vals[0] if len(vals) == 1 else None


def _cell_rows(table: pd.DataFrame, axes: dict) -> np.ndarray:
    """The ``table`` row of the grid job of each cell (-1 where none; the last of two)."""
    shape = tuple(len(v) for v in axes.values())
    out = np.full(shape, -1, np.int64).reshape(-1)
    cols = ["key", "kind"] + [f"i_{a}" for a in axes]
    rows, flat = grid_cells({c: table[c].to_numpy() for c in cols if c in table}, axes)
    out[flat] = rows
    return out.reshape(shape)


def load_sweep(path: str | Path) -> SweepData:
    """Read a results file for reporting.

    Raises
    ------
    SpecError
        One line, if ``path`` does not exist or is not a cao-sweep results file.
    """
    p = Path(path)
    if not p.exists():
        raise SpecError(f"{p}: no such results file")
    if p.is_dir():
        raise SpecError(f"{p}: is a directory, expected a results file (.h5)")
    try:
        inv = hms.inventory(p)
    except OSError:
        raise SpecError(f"{p}: cannot be opened as HDF5 (not a results file, or damaged: "
                        f"`cao-sweep run` rebuilds a damaged one from its parts)") from None
    except (ValueError, KeyError) as exc:
        raise SpecError(f"{p}: {exc}") from None
    try:
        attrs = read_attrs(p)
        hm = hms.read_heatmaps(p)
        table = read_table(p)
        optima = hms.read_optima(p)
        cell_row = _cell_rows(table, hm.axes)
    except (KeyError, ValueError, OSError) as exc:
        raise SpecError(f"{p}: inconsistent results file ({type(exc).__name__}: {exc})") \
            from None
    spec = None
    if attrs.get("spec_text") and attrs.get("sweep_name") != "simulate":
        try:
            spec = parse_spec_text(str(attrs["spec_text"]), str(attrs.get("spec_path", p)))
        except SpecError:
            spec = None
    try:
        base = json.loads(attrs.get("base_config_json") or attrs.get("config_json") or "{}")
    except json.JSONDecodeError:
        base = {}
    name = str(attrs.get("sweep_name") or p.stem)
    return SweepData(path=p, name=name, attrs=attrs, spec=spec, hm=hm, table=table,
                     cell_row=cell_row, optima=optima, inventory=inv,
                     base=base)
