"""Modal optical gains of the stage-2 unmodulated pyramid around the stage-1 residual.

Method (Deo et al. 2018, "A modal approach to optical gain compensation for the pyramid
wavefront sensor", Proc. SPIE 10703, 1070320; paper Sec. 3.1): the pyramid is a
non-linear sensor whose response to a small mode shrinks when residual phase is present.
Its *optical gain* for mode ``i`` is the ratio of the mode's interaction-matrix column
measured around the residual phase to the one measured on a flat wavefront.  The residual
is the one the pyramid sees (``operating_point``):

* ``"cao"`` (default): in closed loop the pyramid sits after DM2 and measures the CAO
  residual ``r2 = r1 + DM2``.  Screens ``phi_k`` of ``r2`` are recorded during a CAO run
  (``run.stages = 2``) of the same configuration after the burn-in, and the gains are
  iterated with compensation on (gains -> compensated loop -> new residual -> gains,
  :func:`estimate_optical_gains`) until the mean changes by less than
  ``DEFAULT_TOLERANCE``: the first run is the uncompensated loop, every later one divides
  the stage-2 modal estimates by the previous gains.
* ``"stage1"``: stage-1 residual screens from a stage-1 run (``run.stages = 1``), the
  residual stage 2 would start from (an upper bound of the residual, a lower bound of the
  gains).

For every mode ``i`` (DM surface ``m_i`` of the KL command ``M[:, i]``) and screen ``k``
the noise-free push-pull response around ``phi_k`` is

    d_i(phi_k) = [S(phi_k + a m_i) - S(phi_k - a m_i)] / (2 a),

with the calibration's push-pull amplitude ``a`` (``PUSH_PULL_RAD`` at the WFS wavelength)
and ``S`` the pyramid signal (flat reference subtracted, global flux normalisation).  The
optical gain is its projection onto the flat-wavefront column ``d_i(0)`` (the column of
``calibration.stage2.interaction`` the reconstructor inverts), averaged over the screens:

    g_i(phi_k) = d_i(0) . d_i(phi_k) / |d_i(0)|^2,        OG_i = < g_i(phi_k) >_k.

So ``OG_i = 1`` for a flat wavefront, and ``OG_i`` is the factor by which the least-squares
estimate of mode ``i`` from the response ``d_i(phi)`` is scaled (the part of ``d_i(phi)``
orthogonal to ``d_i(0)`` is cross-talk, not gain).  Theory check (tested): for a Gaussian
residual phase uncorrelated from pixel to pixel, ``<E*(x) E(x')> = exp(-sigma^2)`` for
``x != x'``, and the pyramid's linear response is a sum of such interference terms, so
``OG = exp(-sigma^2) F_flat / F_phi`` (the Strehl ratio, corrected by the change of the
normalising flux ``F``; ``docs/physics/optical_gains.md``).

Compensation (optional, off by default as in the paper): the modal estimate of mode ``i``
is divided by ``OG_i``, i.e. the reconstructor becomes ``diag(1 / OG) R``
(:func:`compensated_reconstructor`, in :mod:`caosweep.engine.calibration` beside the
reconstructor, re-exported here).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

import numpy as np

from caosweep.config import ConfigWarning, SystemConfig, apply_overrides
from caosweep.engine.calibration import (  # noqa: F401  (compensation: re-exported)
    COMPENSATION_FLOOR,
    PUSH_PULL_RAD,
    Calibration,
    calibrate,
    compensated_reconstructor,
)
from caosweep.engine.lockstep import run_lockstep

#: Default number of stage-1 residual screens averaged (open choice; the scatter of the
#: mean gain over 10 screens is < 1 % at full size, docs/physics/optical_gains.md).
DEFAULT_N_SCREENS = 10
#: Default time between two recorded screens [s] (open choice: 10 ms, a quarter of the
#: crossing time of a stage-1 subaperture by the 15 m/s ground layer is 0.2/15 = 13 ms,
#: so consecutive screens are mostly decorrelated at the scales that matter).
DEFAULT_SPACING_S = 0.01
#: The CAO iteration stops when the mean gain changes by less than this fraction (issue 16).
DEFAULT_TOLERANCE = 0.02
#: At most this many CAO runs (the first without compensation); measured: 2-3 suffice.
DEFAULT_MAX_ITERATIONS = 6
#: The iteration stops as not converged when a compensated run's residual RMS exceeds this
#: multiple of the uncompensated run's (measured at r0 = 0.10 m, I = 7.41: 149 -> 618 nm
#: in six runs while the mean gain fell 0.34 -> 0.10; noise off it converges in two).
RUNAWAY_FACTOR = 1.5
#: Where the residual screens come from (module docstring).
OPERATING_POINTS = ("cao", "stage1")


@dataclass(frozen=True)
class OpticalGains:
    """Optical gains of the stage-2 modes around residual screens.

    Attributes
    ----------
    gains : (n_modes,) ``OG_i``, mean over the screens.
    per_screen : (n_screens, n_modes) ``g_i(phi_k)``.
    residual_rms_nm : (n_screens,) piston-removed RMS of each residual screen [nm].
    wavelength_m : pyramid wavelength [m].
    r0_m : Fried parameter of the run at 550 nm [m] (NaN if not from a run).
    mag_I : guide-star I magnitude of the run (NaN if not from a run).
    spacing_s : time between screens [s] (NaN if not from a run).
    operating_point : "cao" (CAO residual screens), "stage1" (stage-1 residual screens) or
        "" (screens given directly).
    iteration_means : mean gain after each CAO run of the iteration; one entry for the
        stage-1 operating point.
    converged : False when the CAO iteration with compensation did not converge (it can
        run away when noise dominates: compensation divides noisy estimates by ever
        smaller gains); the gains are then those of the first, uncompensated CAO run.
    """

    gains: np.ndarray
    per_screen: np.ndarray
    residual_rms_nm: np.ndarray
    wavelength_m: float
    r0_m: float = math.nan
    mag_I: float = math.nan
    spacing_s: float = math.nan
    operating_point: str = ""
    iteration_means: tuple[float, ...] = ()
    converged: bool = True

    @property
    def iterations(self) -> int:
        """Runs of the loop the gains took (CAO: compensated iterations + 1)."""
        return len(self.iteration_means)

    @property
    def n_modes(self) -> int:
        return int(self.gains.size)

    @property
    def n_screens(self) -> int:
        return int(self.per_screen.shape[0])

    @property
    def mean(self) -> float:
        """Mean optical gain over the modes."""
        return float(np.mean(self.gains))

    @property
    def standard_error(self) -> np.ndarray:
        """(n_modes,) standard error of ``gains`` from the scatter over the screens."""
        if self.n_screens < 2:
            return np.full(self.n_modes, np.nan)
        return self.per_screen.std(axis=0, ddof=1) / math.sqrt(self.n_screens)

    def summary(self) -> dict:
        """JSON-ready dict: ``optical_gains`` (one per mode), their ``mean`` and context."""
        def f(x):
            return None if not math.isfinite(x) else float(x)

        rad = 2 * np.pi * self.residual_rms_nm * 1e-9 / self.wavelength_m
        return {
            "optical_gains": [float(v) for v in self.gains],
            "mean": self.mean,
            "standard_error": [f(v) for v in self.standard_error],
            "n_modes": self.n_modes, "n_screens": self.n_screens,
            "residual_rms_nm": float(np.sqrt(np.mean(self.residual_rms_nm ** 2))),
            "residual_rms_rad_at_wfs": float(np.sqrt(np.mean(rad ** 2))),
            "wavelength_m": self.wavelength_m, "r0_m": f(self.r0_m), "mag_I": f(self.mag_I),
            "spacing_s": f(self.spacing_s),
            "operating_point": self.operating_point or None,
            "iterations": self.iterations,
            "iteration_means": [float(v) for v in self.iteration_means],
            "converged": self.converged,
        }


def modal_optical_gains(wfs, dm, commands: np.ndarray, interaction: np.ndarray, pupil,
                        wavelength_m: float, residual_screens_m: np.ndarray,
                        amplitude_rad: float = PUSH_PULL_RAD) -> np.ndarray:
    """Per-screen modal optical gains ``g_i(phi_k)`` (Deo et al. 2018, modal approach).

    ``g_i(phi_k) = d_i(0) . d_i(phi_k) / |d_i(0)|^2`` where ``d_i(phi)`` is the noise-free
    push-pull response of the WFS to mode ``i`` around the residual ``phi`` (module
    docstring) and ``d_i(0) = interaction[:, i]`` the flat-wavefront column.

    Parameters
    ----------
    wfs : the wavefront sensor (:class:`caosweep.optics.wfs.WavefrontSensor`), e.g. the
        stage-2 Pyramid.
    dm : its deformable mirror (``surface_m(commands)`` over the pupil pixels).
    commands : (n_act, n_modes) modal commands (``basis.commands``), one mode per column.
    interaction : (n_meas, n_modes) flat-wavefront interaction matrix of those commands,
        measured with the same ``amplitude_rad`` (signal per metre of command).
    pupil : the telescope pupil (``mask``).
    wavelength_m : WFS wavelength [m]; the push-pull amplitude is
        ``amplitude_rad * wavelength_m / (2 pi)`` metres of command.
    residual_screens_m : (n_screens, n_valid) residual OPD over the pupil pixels [m].
    amplitude_rad : push-pull amplitude [rad RMS at the WFS wavelength].

    Returns
    -------
    (n_screens, n_modes) float64 gains.
    """
    screens = np.atleast_2d(np.asarray(residual_screens_m, dtype=np.float64))
    commands = np.asarray(commands, dtype=np.float64)
    interaction = np.asarray(interaction, dtype=np.float64)
    n_modes = commands.shape[1]
    if interaction.shape[1] != n_modes:
        raise ValueError(f"interaction has {interaction.shape[1]} columns, commands "
                         f"{n_modes}")
    if screens.shape[1] != pupil.n_valid:
        raise ValueError(f"residual screens must have {pupil.n_valid} values (pupil pixels),"
                         f" got {screens.shape[1]}")
    if not amplitude_rad > 0:
        raise ValueError(f"amplitude_rad must be > 0, got {amplitude_rad}")
    amp_m = amplitude_rad * wavelength_m / (2 * np.pi)
    norm2 = np.einsum("ij,ij->j", interaction, interaction)
    if np.any(norm2 <= 0):
        raise ValueError("interaction matrix has an all-zero column (unsensed mode)")
    out = np.empty((screens.shape[0], n_modes))
    for i in range(n_modes):
        push = amp_m * dm.surface_m(commands[:, i])
        d0 = interaction[:, i]
        for k, phi in enumerate(screens):
            plus = wfs.measure(phi + push, 1.0)
            minus = wfs.measure(phi - push, 1.0)
            out[k, i] = d0 @ ((plus - minus) / (2 * amp_m)) / norm2[i]
    return out


class ResidualScreenCollector:
    """Loop observer keeping a copy of the residual of ``stage`` (1: the stage-1 residual
    ``r1``, 2: the CAO residual ``r2`` the pyramid measures) every ``every_steps`` steps
    after the burn-in, at most ``max_screens`` of them.  It answers the loop's
    ``stage1_residual`` or ``stage2_residual`` hook (:func:`caosweep.engine.loop.simulate`),
    never both."""

    def __init__(self, every_steps: int, max_screens: int, stage: int = 1):
        if every_steps < 1 or max_screens < 1:
            raise ValueError("every_steps and max_screens must be >= 1")
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage}")
        self.every_steps = int(every_steps)
        self.max_screens = int(max_screens)
        self.stage = stage
        self._first: int | None = None
        self.screens: list[np.ndarray] = []
        # the loop looks the hook up by name: only the one of this stage exists
        setattr(self, f"stage{stage}_residual", self._record)

    def _record(self, step: int, opd_m: np.ndarray) -> None:
        if self._first is None:
            self._first = step
        if len(self.screens) < self.max_screens and (step - self._first) % self.every_steps \
                == 0:
            self.screens.append(np.array(opd_m, dtype=np.float64))

    def array(self) -> np.ndarray:
        """(n_screens, n_valid) screens recorded so far [m]."""
        if not self.screens:
            return np.zeros((0, 0))
        return np.vstack(self.screens)


def residual_config(cfg: SystemConfig, n_screens: int, spacing_s: float,
                    operating_point: str = "cao", compensate: bool = False) -> SystemConfig:
    """The run that records ``n_screens`` residual screens ``spacing_s`` apart after the
    burn-in: ``run.duration_s = burn-in + n_screens x spacing`` (whole stage-1 frames), no
    science images (``science.psf_every_steps`` beyond the run); ``run.stages = 1`` for the
    ``"stage1"`` operating point, 2 for ``"cao"``, on the physical path (the screens feed the
    full-sampling pyramid) with optical-gain compensation if ``compensate``."""
    if n_screens < 1:
        raise ValueError(f"n_screens must be >= 1, got {n_screens}")
    if operating_point not in OPERATING_POINTS:
        raise ValueError(f"operating_point must be one of {OPERATING_POINTS}, got "
                         f"{operating_point!r}")
    every = max(1, int(round(spacing_s / cfg.step_s)))
    n_steps = every * n_screens
    n_steps += (-n_steps) % cfg.rate_ratio           # whole stage-1 frames
    burn = cfg.run.burn_in_s
    duration = burn + (n_steps + cfg.rate_ratio) * cfg.step_s
    cao = operating_point == "cao"
    out = apply_overrides(cfg, {"run.stages": 2 if cao else 1, "run.duration_s": duration,
                                "science.psf_every_steps": 100000,
                                "run.fidelity": "physical"})
    return replace(out, stage2=replace(out.stage2,
                                       optical_gain_compensation=cao and compensate))


def stage1_residual_config(cfg: SystemConfig, n_screens: int, spacing_s: float
                           ) -> SystemConfig:
    """:func:`residual_config` at the stage-1 operating point (stage 1 alone, no
    compensation)."""
    return residual_config(cfg, n_screens, spacing_s, "stage1")


def collect_residuals(cfg: SystemConfig, n_screens: int = DEFAULT_N_SCREENS,
                      spacing_s: float = DEFAULT_SPACING_S,
                      calibration: Calibration | None = None, cache_dir=None,
                      operating_point: str = "cao",
                      optical_gains: np.ndarray | None = None) -> np.ndarray:
    """Residual screens (n_screens, n_valid) [m] the pyramid works around, from a run of
    ``cfg`` (same turbulence, star, beam split, gains and seed; :func:`residual_config`):
    the CAO residual ``r2`` of a CAO run compensated by ``optical_gains`` (uncompensated if
    None), or the stage-1 residual of a stage-1 run.  Raises RuntimeError if the loop
    diverges."""
    cao = operating_point == "cao"
    run_cfg = residual_config(cfg, n_screens, spacing_s, operating_point,
                              compensate=optical_gains is not None)
    every = max(1, int(round(spacing_s / cfg.step_s)))
    obs = ResidualScreenCollector(every, n_screens, stage=2 if cao else 1)
    # the loop itself (engine.lockstep): this run is compensated only by the gains given
    res = run_lockstep([run_cfg], calibrations=[calibration], cache_dir=cache_dir,
                       observers=[obs], optical_gains=[optical_gains if cao else None])[0]
    if res.status != "ok":
        raise RuntimeError(f"{'CAO' if cao else 'stage-1'} run for the residual screens: "
                           f"{res.status} ({res.message})")
    screens = obs.array()
    if screens.shape[0] < n_screens:
        raise RuntimeError(f"the run recorded {screens.shape[0]} screens, wanted "
                           f"{n_screens}")
    return screens


def collect_stage1_residuals(cfg: SystemConfig, n_screens: int = DEFAULT_N_SCREENS,
                             spacing_s: float = DEFAULT_SPACING_S,
                             calibration: Calibration | None = None, cache_dir=None
                             ) -> np.ndarray:
    """Stage-1 residual screens (n_screens, n_valid) [m] (:func:`collect_residuals` at the
    ``"stage1"`` operating point)."""
    return collect_residuals(cfg, n_screens, spacing_s, calibration, cache_dir, "stage1")


def optical_gains_for_screens(calibration: Calibration, residual_screens_m: np.ndarray,
                              amplitude_rad: float = PUSH_PULL_RAD, **context
                              ) -> OpticalGains:
    """:class:`OpticalGains` of the stage-2 modes of ``calibration`` around the given
    residual screens (n_screens, n_valid) [m]; ``context`` fills ``r0_m``, ``mag_I``,
    ``spacing_s``."""
    s2 = calibration.stage2
    screens = np.atleast_2d(np.asarray(residual_screens_m, dtype=np.float64))
    per = modal_optical_gains(s2.wfs, s2.dm, s2.basis.commands, s2.interaction,
                              calibration.pupil, s2.wavelength_m, screens, amplitude_rad)
    rms = screens.std(axis=1) * 1e9
    return OpticalGains(gains=per.mean(axis=0), per_screen=per, residual_rms_nm=rms,
                        wavelength_m=s2.wavelength_m, **context)


def estimate_optical_gains(cfg: SystemConfig, n_screens: int = DEFAULT_N_SCREENS,
                           spacing_s: float = DEFAULT_SPACING_S,
                           calibration: Calibration | None = None, cache_dir=None,
                           operating_point: str = "cao",
                           tolerance: float = DEFAULT_TOLERANCE,
                           max_iterations: int = DEFAULT_MAX_ITERATIONS) -> OpticalGains:
    """Optical gains of the stage-2 pyramid at the operating point of ``cfg``.

    ``operating_point = "cao"`` (default): the residual the pyramid measures in closed loop.
    A CAO run of ``cfg`` without compensation records ``n_screens`` CAO residual screens
    ``spacing_s`` apart after the burn-in and gives gains ``OG_1``
    (:func:`modal_optical_gains`; Deo et al. 2018); run ``j`` compensates the stage-2
    reconstructor by ``OG_(j-1)`` (``diag(1 / OG) R``) and gives ``OG_j``; the iteration
    stops when ``|mean OG_j - mean OG_(j-1)| < tolerance x mean OG_(j-1)`` or after
    ``max_iterations`` runs.  Every run has the same seed, so the screens differ only by the
    loop's correction.

    ``operating_point = "stage1"``: one stage-1 run of ``cfg`` and the gains around its
    residual (:func:`collect_stage1_residuals`).
    """
    if operating_point not in OPERATING_POINTS:
        raise ValueError(f"operating_point must be one of {OPERATING_POINTS}, got "
                         f"{operating_point!r}")
    if max_iterations < 1 or not tolerance > 0:
        raise ValueError("max_iterations must be >= 1 and tolerance > 0")
    cal = calibration if calibration is not None else calibrate(cfg, cache_dir=cache_dir)
    context = dict(r0_m=cfg.atmosphere.r0_m, mag_I=cfg.star.mag_I, spacing_s=spacing_s,
                   operating_point=operating_point)
    gains, means, first = None, [], None
    n_runs = 1 if operating_point == "stage1" else max_iterations
    converged = n_runs == 1
    for _ in range(n_runs):
        screens = collect_residuals(cfg, n_screens, spacing_s, cal, cache_dir,
                                    operating_point, optical_gains=gains)
        og = optical_gains_for_screens(cal, screens, **context)
        first = og if first is None else first
        means.append(og.mean)
        gains = og.gains
        if len(means) > 1 and abs(means[-1] - means[-2]) < tolerance * means[-2]:
            converged = True
            break
        if (np.sqrt(np.mean(og.residual_rms_nm ** 2))
                > RUNAWAY_FACTOR * np.sqrt(np.mean(first.residual_rms_nm ** 2))):
            break                     # the compensated loop is running away: stop early
    if not converged:
        warnings.warn(f"optical gains at the CAO operating point: the iteration with "
                      f"compensation did not converge (means "
                      f"{', '.join(f'{m:.3f}' for m in means)}); the gains of the first, "
                      f"uncompensated CAO run are used", ConfigWarning, stacklevel=2)
        og = first
    return replace(og, iteration_means=tuple(means), converged=converged)


def optical_gain_arrays(og: OpticalGains) -> dict[str, np.ndarray]:
    """Plain arrays for a results file: ``optical_gains`` (n_modes,),
    ``optical_gains_standard_error`` (n_modes,), ``optical_gain_mean`` (scalar),
    ``optical_gain_residual_rms_nm`` (scalar, RMS over the screens)."""
    return {"optical_gains": np.asarray(og.gains, dtype=np.float64),
            "optical_gains_standard_error": np.asarray(og.standard_error, dtype=np.float64),
            "optical_gain_mean": np.float64(og.mean),
            "optical_gain_residual_rms_nm":
                np.float64(np.sqrt(np.mean(og.residual_rms_nm ** 2)))}
