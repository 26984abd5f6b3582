"""Sweep specifications (TOML): parsing and complete validation before any job runs.

Every problem raises :class:`SpecError` with one line naming the file, the key and what is
allowed (``sweeps/x.toml: axes.mag: must be a non-empty list of numbers, got []``).  The
keys are documented in docs/SWEEPS.md; summary:

    [sweep]   name (str, [A-Za-z0-9_.-]), seed (int >= 0), duration_s (> 0), burn_in_s (>= 0,
              < duration_s), description (str), gain_search1 / gain_search2 (lists of gains
              for the individual optimum, used with gain factors), outputs (list of extra
              per-job outputs: "speckle", "optical_gains"; and "budget", the error budget
              once per flux point, docs/SWEEPS.md), fidelity (one of
              caosweep.config.FIDELITIES, docs/FASTPATH.md; ``run --fidelity`` overrides
              it), search_duration_s (> 0: the gain-search jobs run this long, at most
              duration_s; default: DEFAULT_SEARCH_DURATION_S of the fidelity, else
              duration_s),
              gain_optimizer ("grid": the gain_search lists; "bounded": golden-section
              search on [0, gain_max1/2] to gain_xtol, sweep.optimize; "analytic": see
              below; default DEFAULT_GAIN_OPTIMIZER = "analytic", or "grid" when the spec
              gives gain_search1 or gain_search2: default_gain_optimizer),
              gain_max1 / gain_max2 (> 0, <= 2; default 1.0), gain_xtol
              (default 0.05), rate_search2 (stage-2 frame rates [Hz] searched per flux
              point, e.g. [4000, 2000, 1000]; default: the configured rate only),
              joint_gains (bool: also the joint optimum, coordinate descent; default false),
              gain_optimizer "analytic" (the analytic tier proposes each optimum, the
              physical golden section refines it on +-gain_bracket, (0, 1], default 0.1;
              sweep.gainsearch), target_rel_stderr ((0, 1]: each grid job runs at
              duration_s / 4, / 2, ... until wfe_nm_stderr / wfe_nm is at most this, up
              to duration_s; sweep.executor.run_adaptive_batch; default: off)
    [system]  configuration overrides: dotted keys or nested tables (stage2.rate_hz = 1000)
    [axes]    the axes of caosweep.params.AXES: mag, r0, split (grey fraction to stage 1),
              beam ("dichroic" or grey fractions), gain1, gain2, gain1_factor, gain2_factor,
              stages (1 or 2), controller2
              (stage-2 controllers, config.STAGE2_CONTROLLERS; docs/CONTROLLERS.md)

Keys of earlier versions in [system] are read with a one-line ConfigWarning naming the file,
the key and its new place: ``run.fidelity`` and ``fast.search_duration_s`` (now in [sweep]),
the flat stage keys ``stageN.sh_nyquist`` ... (now ``stageN.sh.nyquist`` ...,
caosweep.config.MOVED_STAGE_KEYS).
"""

from __future__ import annotations

import math
import re
import tomllib
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from caosweep.config import (
    FIDELITIES,
    STAGE2_CONTROLLERS,
    ConfigError,
    ConfigWarning,
    SystemConfig,
    apply_overrides,
    moved_key,
)
from caosweep.params import AXES, PARAMS

#: The axes, in spec order (caosweep.params.AXES).
AXES_ORDER = AXES
SWEEP_KEYS = {"name", "seed", "duration_s", "burn_in_s", "description", "gain_search1",
              "gain_search2", "outputs", "fidelity", "search_duration_s",
              "gain_optimizer", "gain_max1", "gain_max2", "gain_xtol", "rate_search2",
              "joint_gains", "gain_bracket", "target_rel_stderr"}
#: Gain-search duration [s] of a fidelity without sweep.search_duration_s (others: the full
#: duration_s): the fast path's shorter searches (docs/FASTPATH.md).
DEFAULT_SEARCH_DURATION_S = {"fast": 2.0}
#: Keys of [system] that moved to [sweep] (read from [system] with a ConfigWarning).
MOVED_TO_SWEEP = {"run.fidelity": "fidelity", "fast.search_duration_s": "search_duration_s"}
GAIN_OPTIMIZERS = ("grid", "bounded", "analytic")
#: The gain optimiser of a spec that names none and gives no gain_search1/2 list (issue 19:
#: the analytic tier proposes each optimum, a physical golden section refines it).
DEFAULT_GAIN_OPTIMIZER = "analytic"
OUTPUTS = {"speckle", "optical_gains", "budget"}
DEFAULT_GAIN_SEARCH1 = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
DEFAULT_GAIN_SEARCH2 = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)


class SpecError(ValueError):
    """An invalid sweep specification (one-line message naming file and key)."""


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep specification."""

    path: str
    text: str
    name: str
    seed: int
    duration_s: float
    burn_in_s: float
    description: str
    system: dict[str, Any]            # dotted-key overrides
    axes: dict[str, list]             # in AXES_ORDER order, only the axes given
    gain_search1: tuple[float, ...] = DEFAULT_GAIN_SEARCH1
    gain_search2: tuple[float, ...] = DEFAULT_GAIN_SEARCH2
    outputs: tuple[str, ...] = ()
    fidelity: str = "physical"
    base: SystemConfig = field(default_factory=SystemConfig)
    search_duration_s: float | None = None     # as given in [sweep]; None = the default
    gain_optimizer: str = DEFAULT_GAIN_OPTIMIZER
    gain_max1: float = 1.0
    gain_max2: float = 1.0
    gain_xtol: float = 0.05
    rate_search2: tuple[float, ...] = ()       # empty: the configured stage-2 rate only
    joint_gains: bool = False
    gain_bracket: float = 0.1                  # gain_optimizer "analytic": half-width
    target_rel_stderr: float | None = None     # grid jobs extended to this wfe_nm error

    @property
    def searches_rates(self) -> bool:
        return bool(self.rate_search2)

    def search_options(self) -> dict:
        """The gain-search keys that differ from their defaults (for the fingerprint:
        specs without them keep their fingerprint).  The reference optimiser is "grid",
        the default of earlier versions, not DEFAULT_GAIN_OPTIMIZER: a grid spec keeps its
        fingerprint, and a spec that now runs another search than before gets a new one."""
        out = {}
        for k, d in (("gain_optimizer", "grid"), ("gain_max1", 1.0), ("gain_max2", 1.0),
                     ("gain_xtol", 0.05), ("rate_search2", ()), ("joint_gains", False),
                     ("gain_bracket", 0.1)):
            v = getattr(self, k)
            if v != d:
                out[k] = list(v) if isinstance(v, tuple) else v
        return out

    @property
    def uses_factors(self) -> bool:
        return "gain1_factor" in self.axes or "gain2_factor" in self.axes

    @property
    def search_duration(self) -> float | None:
        """Duration of the gain-search jobs [s] (at most duration_s; their burn-in is then
        at most half of it): sweep.search_duration_s, else the fidelity's default
        (DEFAULT_SEARCH_DURATION_S); None: the searches are like the grid jobs."""
        d = self.search_duration_s
        if d is None:
            d = DEFAULT_SEARCH_DURATION_S.get(self.fidelity)
        return None if d is None else min(self.duration_s, d)


#: Outputs a fidelity cannot give (docs/ANALYTIC.md: the analytic tier has no time series,
#: no modal optical-gain estimate and no error-budget job of the store's form), and why.
UNAVAILABLE_OUTPUTS = {"analytic": {
    "speckle": "needs the time series of the loop",
    "optical_gains": "is the physical pyramid's modal estimate (the analytic job records "
                     "its model's optical gain itself)",
    "budget": "runs the physical error budget (use cao-sweep budget)"}}


def check_outputs(where: str, outputs, fidelity: str, key: str = "sweep.outputs") -> None:
    """Refuse the outputs a fidelity cannot give (:data:`UNAVAILABLE_OUTPUTS`) with a
    one-line error naming ``where``, ``key`` and the output."""
    for o in outputs:
        why = UNAVAILABLE_OUTPUTS.get(fidelity, {}).get(o)
        if why:
            raise SpecError(f"{where}: {key}: {o!r} is not available with fidelity "
                            f"{fidelity!r} (it {why}); remove it or use "
                            f"{' or '.join(f for f in FIDELITIES if f != fidelity)}")


def with_fidelity(spec: SweepSpec, fidelity: str, option: str = "--fidelity") -> SweepSpec:
    """``spec`` with another fidelity (the command line's ``run --fidelity``), validated
    like sweep.fidelity; errors name ``option`` and the spec file."""
    if fidelity not in FIDELITIES:
        raise SpecError(f"{option}: must be one of {', '.join(FIDELITIES)}, got {fidelity!r}")
    try:
        base = apply_overrides(spec.base, {"run.fidelity": fidelity})
    except ConfigError as exc:
        raise SpecError(f"{spec.path}: {option} {fidelity}: {exc}") from None
    check_outputs(f"{spec.path}: {option} {fidelity}", spec.outputs, fidelity)
    return replace(spec, fidelity=fidelity, base=base)


def _legacy_system_keys(where: str, system: dict, sw: dict) -> tuple[dict, dict]:
    """(system, sweep) tables with the keys of earlier versions moved to their current
    place, each with a one-line ConfigWarning naming the file, the key and the new place."""
    system, sw = dict(system), dict(sw)
    for old, new in MOVED_TO_SWEEP.items():
        if old not in system:
            continue
        v = system.pop(old)
        if new in sw:
            if sw[new] != v:
                raise SpecError(f"{where}: system.{old}: set it with sweep.{new} only, got "
                                f"{v!r} beside sweep.{new} = {sw[new]!r}")
            continue
        warnings.warn(f"{where}: system.{old}: deprecated, set sweep.{new} instead (read "
                      f"as sweep.{new} = {v!r})", ConfigWarning, stacklevel=3)
        sw[new] = v
    for old in list(system):
        new = moved_key(old)
        if new is not None:
            if new in system:
                raise SpecError(f"{where}: system.{old}: give system.{new} only")
            warnings.warn(f"{where}: system.{old}: renamed system.{new} (the old name is "
                          f"read for now)", ConfigWarning, stacklevel=3)
            system[new] = system.pop(old)
    return system, sw


def _flatten(prefix: str, table: dict, out: dict) -> None:
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            _flatten(key, v, out)
        else:
            out[key] = v


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _num_list(where: str, key: str, v, lo=None, hi=None, lo_open=False, integer=False):
    if not isinstance(v, list) or not v:
        raise SpecError(f"{where}: {key}: must be a non-empty list of numbers, got {v!r}")
    for x in v:
        if not _is_num(x) or (integer and int(x) != x):
            kind = "integers" if integer else "numbers"
            raise SpecError(f"{where}: {key}: must be a list of {kind}, got {x!r} in {v!r}")
        if lo is not None and (x < lo or (lo_open and x == lo)):
            op = ">" if lo_open else ">="
            raise SpecError(f"{where}: {key}: values must be {op} {lo:g}"
                            + (f" and <= {hi:g}" if hi is not None else "") + f", got {x!r}")
        if hi is not None and x > hi:
            raise SpecError(f"{where}: {key}: values must be <= {hi:g}, got {x!r}")
    if len(set(v)) != len(v):
        raise SpecError(f"{where}: {key}: values must be distinct, got {v!r}")
    return [int(x) if integer else float(x) for x in v]


def _beam_axis(where: str, key: str, v) -> list[str]:
    """The values of axes.beam: "dichroic" or "grey:<fraction>"."""
    if not isinstance(v, list) or not v:
        raise SpecError(f"{where}: {key}: must be a non-empty list of \"dichroic\" "
                        f"and/or grey fractions in [0, 1], got {v!r}")
    vals = []
    for x in v:
        if x == "dichroic":
            vals.append("dichroic")
        elif _is_num(x) and 0 <= x <= 1:
            vals.append(f"grey:{float(x):g}")
        else:
            raise SpecError(f"{where}: {key}: values must be \"dichroic\" or a grey "
                            f"fraction in [0, 1], got {x!r}")
    if len(set(vals)) != len(vals):
        raise SpecError(f"{where}: {key}: values must be distinct, got {v!r}")
    return vals


def _controller_list(where: str, key: str, v) -> list[str]:
    """A non-empty list of distinct stage-2 controller names (axis controller2)."""
    allowed = ", ".join(f'"{c}"' for c in STAGE2_CONTROLLERS)
    if not isinstance(v, list) or not v or any(x not in STAGE2_CONTROLLERS for x in v) \
            or len(set(v)) != len(v):
        raise SpecError(f"{where}: {key}: must be a non-empty list of distinct names among "
                        f"{allowed}, got {v!r}")
    return list(v)


def parse_spec_text(text: str, where: str = "<spec>") -> SweepSpec:  # noqa: C901
    """Parse and validate the TOML ``text`` of a spec (``where`` names it in errors)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{where}: TOML syntax error: {exc}") from None
    unknown = set(doc) - {"sweep", "system", "axes"}
    if unknown:
        raise SpecError(f"{where}: {sorted(unknown)[0]}: unknown table; allowed: "
                        f"[sweep], [system], [axes]")
    sw = doc.get("sweep", {})
    if not isinstance(sw, dict):
        raise SpecError(f"{where}: sweep: must be a table")
    for k in sw:
        if k not in SWEEP_KEYS:
            raise SpecError(f"{where}: sweep.{k}: unknown key; allowed: "
                            f"{', '.join(sorted(SWEEP_KEYS))}")
    name = sw.get("name", Path(where).stem if where != "<spec>" else "sweep")
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]{1,80}", name):
        raise SpecError(f"{where}: sweep.name: must be 1-80 characters of [A-Za-z0-9_.-], "
                        f"got {name!r}")
    seed = sw.get("seed", 1)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise SpecError(f"{where}: sweep.seed: must be an integer >= 0, got {seed!r}")
    duration = sw.get("duration_s", 1.0)
    if not _is_num(duration) or not 0 < duration <= 3600:
        raise SpecError(f"{where}: sweep.duration_s: must be a number in (0, 3600], "
                        f"got {duration!r}")
    burn = sw.get("burn_in_s", min(0.1, 0.5 * duration) if _is_num(duration) else 0.1)
    if not _is_num(burn) or not 0 <= burn < duration:
        raise SpecError(f"{where}: sweep.burn_in_s: must be a number in [0, duration_s = "
                        f"{duration:g}), got {burn!r}")
    desc = sw.get("description", "")
    if not isinstance(desc, str):
        raise SpecError(f"{where}: sweep.description: must be a string, got {desc!r}")
    gs1 = tuple(_num_list(where, "sweep.gain_search1", sw["gain_search1"], 0, 2, True)) \
        if "gain_search1" in sw else DEFAULT_GAIN_SEARCH1
    gs2 = tuple(_num_list(where, "sweep.gain_search2", sw["gain_search2"], 0, 2, True)) \
        if "gain_search2" in sw else DEFAULT_GAIN_SEARCH2
    outputs = sw.get("outputs", [])
    if not isinstance(outputs, list) or any(o not in OUTPUTS for o in outputs):
        raise SpecError(f"{where}: sweep.outputs: must be a list of {sorted(OUTPUTS)}, "
                        f"got {outputs!r}")
    search = _search_keys(where, sw)

    system_tbl = doc.get("system", {})
    if not isinstance(system_tbl, dict):
        raise SpecError(f"{where}: system: must be a table of configuration overrides")
    system: dict[str, Any] = {}
    _flatten("", system_tbl, system)
    system, sw = _legacy_system_keys(where, system, sw)
    fidelity = sw.get("fidelity", "physical")
    if fidelity not in FIDELITIES:
        raise SpecError(f"{where}: sweep.fidelity: must be one of "
                        f"{', '.join(repr(f) for f in FIDELITIES)}, got {fidelity!r}")
    target = sw.get("target_rel_stderr")
    if target is not None and (not _is_num(target) or not 0 < target <= 1):
        raise SpecError(f"{where}: sweep.target_rel_stderr: must be a number in (0, 1] "
                        f"(relative standard error of wfe_nm), got {target!r}")
    check_outputs(where, outputs, fidelity)
    search_s = sw.get("search_duration_s")
    if search_s is not None and (not _is_num(search_s) or not 0 < search_s <= 3600):
        raise SpecError(f"{where}: sweep.search_duration_s: must be a number in (0, 3600], "
                        f"got {search_s!r}")
    try:
        base = apply_overrides(SystemConfig(), dict(system, **{"run.fidelity": fidelity}))
    except ConfigError as exc:
        raise SpecError(f"{where}: system.{exc}") from None

    axes_tbl = doc.get("axes", {})
    if not isinstance(axes_tbl, dict):
        raise SpecError(f"{where}: axes: must be a table of lists")
    axes: dict[str, list] = {}
    for k in axes_tbl:
        if k not in AXES_ORDER:
            raise SpecError(f"{where}: axes.{k}: unknown axis; allowed: {', '.join(AXES_ORDER)}")
    for k in AXES_ORDER:
        if k not in axes_tbl:
            continue
        v = axes_tbl[k]
        key = f"axes.{k}"
        if k == "beam":
            axes[k] = _beam_axis(where, key, v)
        elif k == "controller2":                    # issue 22: stage2.controller
            axes[k] = _controller_list(where, key, v)
        else:
            p = PARAMS[k]
            axes[k] = _num_list(where, key, v, p.lo, p.hi, lo_open=p.lo_open,
                                integer=p.integer)
    if "split" in axes and "beam" in axes:
        raise SpecError(f"{where}: axes.split: give either axes.split or axes.beam, not both")
    for g in ("1", "2"):
        if f"gain{g}" in axes and f"gain{g}_factor" in axes:
            raise SpecError(f"{where}: axes.gain{g}_factor: give either axes.gain{g} or "
                            f"axes.gain{g}_factor, not both")
    return SweepSpec(path=where, text=text, name=name, seed=seed, duration_s=float(duration),
                     burn_in_s=float(burn), description=desc, system=system, axes=axes,
                     gain_search1=gs1, gain_search2=gs2, outputs=tuple(outputs),
                     fidelity=fidelity, base=base,
                     search_duration_s=None if search_s is None else float(search_s),
                     target_rel_stderr=None if target is None else float(target),
                     **_checked_rates(where, search, base))


def default_gain_optimizer(sw: dict) -> str:
    """The optimiser of a [sweep] table without gain_optimizer: "grid" if it gives a
    gain_search1 or gain_search2 list (the lists are the grid it asks for; specs of earlier
    versions keep their searches and fingerprints), else DEFAULT_GAIN_OPTIMIZER."""
    return "grid" if "gain_search1" in sw or "gain_search2" in sw else DEFAULT_GAIN_OPTIMIZER


def _search_keys(where: str, sw: dict) -> dict:
    """The gain-optimiser keys of [sweep] (validated; rates checked later on the base)."""
    out: dict[str, Any] = {}
    opt = sw.get("gain_optimizer", default_gain_optimizer(sw))
    if opt not in GAIN_OPTIMIZERS:
        raise SpecError(f"{where}: sweep.gain_optimizer: must be one of "
                        f"{', '.join(repr(o) for o in GAIN_OPTIMIZERS)}, got {opt!r}")
    out["gain_optimizer"] = opt
    for k in ("gain_max1", "gain_max2"):
        v = sw.get(k, 1.0)
        if not _is_num(v) or not 0 < v <= 2:
            raise SpecError(f"{where}: sweep.{k}: must be a number in (0, 2], got {v!r}")
        out[k] = float(v)
    v = sw.get("gain_xtol", 0.05)
    if not _is_num(v) or not 0.001 <= v <= 0.5:
        raise SpecError(f"{where}: sweep.gain_xtol: must be a number in [0.001, 0.5], "
                        f"got {v!r}")
    out["gain_xtol"] = float(v)
    v = sw.get("gain_bracket", 0.1)
    if not _is_num(v) or not 0 < v <= 1:
        raise SpecError(f"{where}: sweep.gain_bracket: must be a number in (0, 1], got {v!r}")
    out["gain_bracket"] = float(v)
    out["rate_search2"] = tuple(_num_list(where, "sweep.rate_search2", sw["rate_search2"],
                                          0, 1e5, True)) if "rate_search2" in sw else ()
    joint = sw.get("joint_gains", False)
    if not isinstance(joint, bool):
        raise SpecError(f"{where}: sweep.joint_gains: must be true or false, got {joint!r}")
    out["joint_gains"] = joint
    return out


def _checked_rates(where: str, search: dict, base: SystemConfig) -> dict:
    """``search`` with each rate of rate_search2 checked as a stage-2 rate of ``base``."""
    for r in search["rate_search2"]:
        try:
            apply_overrides(base, {"stage2.rate_hz": r})
        except ConfigError as exc:
            raise SpecError(f"{where}: sweep.rate_search2: {r:g} Hz: {exc}") from None
    return search


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a spec file."""
    p = Path(path)
    if not p.exists():
        raise SpecError(f"{p}: no such spec file")
    if p.is_dir():
        raise SpecError(f"{p}: is a directory, expected a TOML spec file")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"{p}: cannot read: {exc}") from None
    return parse_spec_text(text, str(p))
