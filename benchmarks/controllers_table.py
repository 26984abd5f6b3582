"""Issue 22: one case (r0, I, dichroic) of the controllers table: the integrator over a
small grid of (g1, g2) and the predictive and lqg controllers at the first pair's g1, in
one batch (same turbulence step for step), with the stage-2 modal data kept.

Usage: python benchmarks/controllers_table.py OUT_PREFIX DURATION_S BURN_IN_S R0_M MAG_I
       G1:G2,G1:G2,... [CONTROLLERS [SEED]]
SEED: run.seed (default 1). CONTROLLERS (default "predictive,lqg"; "none": the integrators
only) run at the first pair's g1 (and its g2 before their switch); they train on [0.02 s,
burn-in - 0.02 s). Writes OUT_PREFIX.jsonl (one line per job: WFE, raw contrast in A1-A3 and
at 40 mas, and the per- segment sums of the engine's jackknife segments,
:func:`segment_doc`, for standard errors and paired ratios) and OUT_PREFIX.npz: per job j
the stage-2 measurements ``meas_j`` and pseudo-open-loop data ``pol_j`` (measurement -
applied command, float32, modes x frames after the burn-in) and, for an lqg job, its
identified models (``lqg_ar_j``, ``lqg_noise_j``, ``lqg_innov_j``). The data are taken by
wrapping the stage-2 controller the engine builds
(``caosweep.engine.stage.make_controller``): the loop itself is not changed.
``benchmarks/controllers_bound.py`` computes the bound from them.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

import caosweep.engine.lockstep as lockstep_mod
import caosweep.engine.stage as stage_mod
from caosweep.config import SystemConfig, apply_overrides
from caosweep.control import make_controller
from caosweep.engine.loop import simulate_batch
from caosweep.engine.stats import SegmentedExposure, jackknife_stderr
from caosweep.optics.science import ANNULI_LAMBDA_D, annulus_mask

EXPOSURES: list = []


class RecordingExposure(SegmentedExposure):
    """The engine's per-segment long exposures (engine.stats), kept with the job's camera
    so that the annulus contrasts can be cut per segment after the run (read only)."""

    @classmethod
    def for_job(cls, cfg, cam, burn_steps, n_steps):
        acc = super().for_job(cfg, cam, burn_steps, n_steps)
        EXPOSURES.append((acc, cam))
        return acc


def segment_doc(acc, cam, result, burn_s: float, rate1_hz: float) -> dict:
    """Per segment of the engine's jackknife (``acc``): the frame count, the sum of the
    PSF at the peak pixel of the long exposure, the sums of the coronagraphic image's mean
    over each annulus A1-A3, and the mean square final WFE [nm^2] of the segment's stage-1
    frames (``result.wfe_series_nm``, last column).  A job's annulus contrast is
    ``sum(coro_A) / sum(psf_peak)`` (the engine's: mean over the annulus of the mean
    coronagraphic image divided by the peak of the mean PSF), so these sums give its
    delete-one-segment jackknife error and that of paired ratios
    (``benchmarks/controllers_paired.py``)."""
    full = [i for i in range(acc.n_segments) if acc.count[i] > 0]
    if not full or result.status != "ok":
        return {}
    psf_long = sum(acc.psf[i] for i in full)
    peak = np.unravel_index(int(np.argmax(psf_long)), psf_long.shape)
    masks = {n: annulus_mask(cam.radius_lambda_d, a, b) for n, (a, b) in ANNULI_LAMBDA_D.items()}
    doc = {"segment_s": acc.segment_s, "count": [float(acc.count[i]) for i in full],
           "psf_peak": [float(acc.psf[i][peak]) for i in full]}
    for n, m in masks.items():
        doc["coro_" + n] = [float(acc.coro[i][m].mean()) for i in full]
    w = result.wfe_series_nm
    if w is not None:
        burn_frames = int(round(burn_s * rate1_hz))
        seg_frames = int(round(acc.segment_s * rate1_hz))
        v = w[burn_frames:, -1] ** 2
        edges = [i * seg_frames for i in range(len(full))] + [len(v)]
        doc["wfe_ms_nm2"] = [float(v[p:q].mean()) for p, q in zip(edges[:-1], edges[1:])]
    sums = np.array([doc["psf_peak"]] + [doc["coro_" + n] for n in masks]).T
    se = jackknife_stderr(sums * 1.0, np.array(doc["count"]), lambda x: x[1:] / x[0])
    for n, e in zip(masks, se):
        doc["stderr_" + n] = float(e)
    return doc


class Recorder:
    """Delegates to a stage-2 controller; keeps m_k and m_k - u_k after ``start`` frames."""

    def __init__(self, inner, start: int, n_frames: int):
        self.inner, self.start, self.k = inner, start, 0
        self.n_modes, self.delay_frames = inner.n_modes, inner.delay_frames
        self.meas = np.zeros((inner.n_modes, max(n_frames - start, 0)), np.float32)
        self.pol = np.zeros_like(self.meas)

    @property
    def applied(self):
        return self.inner.applied

    def step(self, m):
        i = self.k - self.start
        if 0 <= i < self.meas.shape[1]:
            self.meas[:, i] = m
            self.pol[:, i] = m - self.inner.applied
        self.k += 1
        return self.inner.step(m)


def safe_segment_doc(j: int, result, burn_s: float, rate1_hz: float) -> dict:
    """:func:`segment_doc` of job j; an error there is recorded, not raised (the run's
    other outputs are kept)."""
    try:
        return segment_doc(*EXPOSURES[j], result, burn_s, rate1_hz)
    except Exception as exc:  # noqa: BLE001 (post-processing only)
        return {"error": repr(exc)}


def main() -> None:
    out, duration, burn = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    r0, mag = float(sys.argv[4]), float(sys.argv[5])
    pairs = [tuple(float(x) for x in p.split(":")) for p in sys.argv[6].split(",")]
    others = sys.argv[7].split(",") if len(sys.argv) > 7 and sys.argv[7] else \
        ["predictive", "lqg"]
    others = [] if others == ["none"] else others
    seed = int(sys.argv[8]) if len(sys.argv) > 8 else 1
    base = {"beam.mode": "dichroic", "star.mag_I": mag, "atmosphere.r0_m": r0,
            "run.duration_s": duration, "run.burn_in_s": burn, "run.seed": seed,
            "stage2.predictor_train_start_s": 0.02, "stage2.predictor_train_s": burn - 0.04}
    variants = [("integrator", {"stage1.gain": g1, "stage2.gain": g2}) for g1, g2 in pairs]
    variants += [(n, {"stage1.gain": pairs[0][0], "stage2.gain": pairs[0][1]})
                 for n in others]
    cfgs = [apply_overrides(SystemConfig(), dict(base, **{"stage2.controller": n}, **o))
            for n, o in variants]
    recorders = []

    def wrapped(cfg, stage, n_modes):
        ctl = make_controller(cfg, stage, n_modes)
        if stage != 2:
            return ctl
        rate = cfg.stage2.rate_hz
        rec = Recorder(ctl, int(round(burn * rate)), int(round(duration * rate)))
        recorders.append(rec)
        return rec

    stage_mod.make_controller = wrapped
    lockstep_mod.SegmentedExposure = RecordingExposure
    t0 = time.perf_counter()
    results = simulate_batch(cfgs)
    wall = time.perf_counter() - t0
    arrays = {}
    with open(out + ".jsonl", "w") as fh:
        for j, ((name, o), r, rec) in enumerate(zip(variants, results, recorders)):
            doc = {"job": j, "controller": name, **o, "r0_m": r0, "mag_I": mag,
                   "duration_s": duration, "burn_in_s": burn, "status": r.status,
                   "message": r.message, "wfe_nm": r.wfe_nm,
                   "wfe_stage1_nm": r.wfe_stage1_nm,
                   "contrast_A1": r.annulus_mean_contrast.get("A1"),
                   "contrast_A2": r.annulus_mean_contrast.get("A2"),
                   "contrast_A3": r.annulus_mean_contrast.get("A3"),
                   "contrast_40mas": r.contrast_40mas, "n_psf": r.n_psf,
                   "batch_wall_s": wall, "seed": r.seed,
                   "wfe_nm_stderr": r.wfe_nm_stderr, "n_segments": r.n_segments,
                   "segments": safe_segment_doc(j, r, burn, cfgs[j].stage1.rate_hz)}
            arrays[f"meas_{j}"], arrays[f"pol_{j}"] = rec.meas, rec.pol
            designs = getattr(rec.inner, "designs", None)
            if designs:
                arrays[f"lqg_ar_{j}"] = np.array([list(d.model.ar) for d in designs])
                arrays[f"lqg_noise_{j}"] = np.array([d.model.noise_var for d in designs])
                arrays[f"lqg_innov_{j}"] = np.array([d.model.innovation_var
                                                     for d in designs])
                arrays[f"lqg_riccati_{j}"] = np.array([d.residual_var for d in designs])
            line = json.dumps(doc)
            fh.write(line + "\n")
            print(line, flush=True)
    np.savez_compressed(out + ".npz", **arrays)


if __name__ == "__main__":
    main()
