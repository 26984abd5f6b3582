"""Issue 22: the residual of the best causal linear stage-2 controller (Wiener/LQG bound)
per mode, from the stage-2 data of one case of ``benchmarks/controllers_table.py``,
against the integrators of that batch.

Usage: python benchmarks/controllers_bound.py PREFIX [KAPPA_PAIR]
(PREFIX.jsonl and PREFIX.npz of controllers_table.py; KAPPA_PAIR "j0:j1", default the first
two integrator jobs with the same g1: the jobs whose difference measures the optical gain.)

Per mode, with the pyramid's optical gain kappa the measurement is
``m = kappa (psi + u) + w``: psi the stage-2 input (the stage-1 residual, the same step for
step in every job of one g1: stage 2 does not feed stage 1), u the command, w white noise.

1. kappa: two jobs a, b with the same g1 see the same psi, so
   ``m_a - m_b = kappa (u_a - u_b) + (w_a - w_b)`` with w_k independent of u_k (the command
   applied during frame k depends on earlier frames only): least squares per mode.
2. The disturbance as a unit-gain WFS would see it: ``q = m - kappa u = kappa psi + w``.
3. Best causal linear d-step prediction from the past of q (Kolmogorov-Szego,
   ``caosweep.control.lqg.kolmogorov_prediction_error``): with the
   spectral factorisation ``S_q = sigma^2 |C(e^{iw})|^2`` (C monic, minimum phase; from the
   cepstrum of log S_q), the error of the d-step prediction of q is
   ``sigma^2 sum_{j<d} c_j^2`` and that of kappa psi (w_{k+d} unpredictable) is that
   minus sigma_w^2.  No linear time-invariant controller using the stage-2 measurements
   (integrator, FIR predictor, LQG of any order) leaves less: ``v_best``.
4. The residual a job leaves, in the same units: ``v = Var(m) - sigma_w^2``.
5. sigma_w^2: not known to the loop; two values: ``s_hf``, the mean of S_q over 0.30-0.45
   cycles/frame (1.2-1.8 kHz, where the noise dominates: an upper estimate of the white
   floor, which makes the ratio v / v_best larger, i.e. favours the 2x), and the noise
   variance the lqg job identified (if present).

S_q: Welch, Hann window of 256 frames, 50 % overlap; the mean of log of an average of K
periodograms is biased by ``psi(K) - ln K`` (digamma), corrected with K = the number of
segments.  Mode groups: all 200 KL modes, and the modes 12-79 (the KL modes are ordered by
turbulence variance, i.e. about by spatial frequency; n modes reach about sqrt(n / pi)
cycles per pupil, so 12-79 is about 2-5 cycles per pupil, the A1 annulus; a hypothesis of
this script, checked against the measured A1 ratios of the same batch).

A1 of the bound (:func:`a1_of_bound`): A1 = floor + alpha M, fitted on the jobs of one g1.
Output: JSON on stdout.
"""

from __future__ import annotations

import json
import sys

import numpy as np
from scipy.signal import welch
from scipy.special import digamma

from caosweep.control.lqg import kolmogorov_prediction_error

A1_MODES = slice(12, 80)
NPERSEG = 256


def kappa_estimate(m_a, u_a, m_b, u_b) -> np.ndarray:
    dm, du = m_a - m_b, u_a - u_b
    return np.einsum("ij,ij->i", dm, du) / np.einsum("ij,ij->i", du, du)


def log_spectrum(q):
    """(nu [cycles/frame], S_q two-sided per frame, mean of log S_q bias-corrected)."""
    nu, s = welch(q, fs=1.0, window="hann", nperseg=NPERSEG, noverlap=NPERSEG // 2,
                  return_onesided=False, detrend=False, axis=-1)
    n_seg = 1 + (q.shape[-1] - NPERSEG) // (NPERSEG // 2)
    bias = digamma(n_seg) - np.log(n_seg)
    return nu, s, np.log(np.maximum(s, 1e-300)) - bias


def main() -> None:
    prefix = sys.argv[1]
    jobs = [json.loads(x) for x in open(prefix + ".jsonl")]
    data = np.load(prefix + ".npz")
    meas = {j["job"]: data[f"meas_{j['job']}"].astype(float) for j in jobs}
    cmd = {k: meas[k] - data[f"pol_{k}"].astype(float) for k in meas}
    ints = [j for j in jobs if j["controller"] == "integrator"]
    if len(sys.argv) > 2:
        a, b = (int(x) for x in sys.argv[2].split(":"))
    else:
        g1 = ints[0]["stage1.gain"]
        same = [j["job"] for j in ints if j["stage1.gain"] == g1]
        a, b = same[0], same[1]
    kappa = kappa_estimate(meas[a], cmd[a], meas[b], cmd[b])
    lqg_job = next((j["job"] for j in jobs if j["controller"] == "lqg"), None)
    out = {"prefix": prefix, "kappa_pair": [a, b],
           "kappa_quantiles_0_10_50_90_100": np.percentile(kappa, [0, 10, 50, 90, 100]).tolist(),
           "kappa_mean_A1_modes": float(kappa[A1_MODES].mean()), "g1": {}}
    for g1 in sorted({j["stage1.gain"] for j in jobs}):
        ref = next(j["job"] for j in jobs if j["stage1.gain"] == g1)
        q = meas[ref] - kappa[:, None] * cmd[ref]
        nu, s, logs = log_spectrum(q)
        e_q = kolmogorov_prediction_error(logs, 2)
        band = (np.abs(nu) >= 0.30) & (np.abs(nu) <= 0.45)
        noises = {"s_hf": s[:, band].mean(axis=1)}
        if lqg_job is not None:
            noises["s_lqg"] = data[f"lqg_noise_{lqg_job}"]
        doc = {}
        for label, sw in noises.items():
            v_best = np.maximum(e_q - sw, 0.0)
            rows = {"bound": v_best}
            for j in jobs:
                if j["stage1.gain"] == g1:
                    name = f"{j['controller']} {j['stage1.gain']}/{j['stage2.gain']}"
                    rows[name] = meas[j["job"]].var(axis=1) - sw
            doc[label] = {name: {"sum_all": float(v.sum()), "sum_A1": float(v[A1_MODES].sum())}
                          for name, v in rows.items()}
            best_int = min((n for n in rows if n.startswith("integrator")),
                           key=lambda n: rows[n][A1_MODES].sum(), default=None)
            if best_int is not None:
                ratio = rows[best_int][A1_MODES] / np.maximum(v_best[A1_MODES], 1e-300)
                doc[label]["best_integrator_A1"] = best_int
                doc[label]["ratio_sum_A1"] = float(rows[best_int][A1_MODES].sum()
                                                   / v_best[A1_MODES].sum())
                doc[label]["ratio_sum_all"] = float(rows[best_int].sum() / v_best.sum())
                doc[label]["ratio_per_mode_A1_quantiles_50_90_100"] = \
                    np.percentile(ratio, [50, 90, 100]).tolist()
            doc[label]["noise_sum_A1"] = float(np.sum(sw[A1_MODES]))
            # the arithmetic of the bound in the A1 modes: the POL variance Var(q), its
            # best d-step prediction error e_q, and the fraction of the disturbance
            # variance (Var(q) - sigma_w^2) that the best predictor removes
            var_q = q[A1_MODES].var(axis=1).sum()
            dist = var_q - np.sum(sw[A1_MODES])
            doc[label]["pol_var_sum_A1"] = float(var_q)
            doc[label]["pol_pred_error_sum_A1"] = float(np.sum(e_q[A1_MODES]))
            doc[label]["predictable_fraction_A1"] = float(
                (var_q - np.sum(e_q[A1_MODES])) / dist) if dist > 0 else None
        out["g1"][str(g1)] = doc
    out["A1"] = {label: a1_of_bound(jobs, out["g1"], label) for label in
                 out["g1"][next(iter(out["g1"]))]}
    print(json.dumps(out, indent=1))


def a1_of_bound(jobs, per_g1, label) -> dict:
    """The raw contrast in A1 of the bound: ``A1 = F + alpha M`` (M: sum of the sensed
    residual variances of the A1 modes) fitted by least squares on the jobs of the g1 with
    the most jobs (same turbulence, same stage 1: the floor F, what A1 holds beyond the
    sensed residual of those modes, is common to them), then at every g1
    ``A1_bound = A1_integrator - alpha (M_integrator - M_bound)`` (alpha assumed independent
    of g1, F not: a hypothesis)."""
    g1s = sorted({j["stage1.gain"] for j in jobs})
    cal = max(g1s, key=lambda g: sum(j["stage1.gain"] == g for j in jobs))
    rows = per_g1[str(cal)][label]
    pts = [(rows[f"{j['controller']} {j['stage1.gain']}/{j['stage2.gain']}"]["sum_A1"],
            j["contrast_A1"]) for j in jobs if j["stage1.gain"] == cal]
    m, a1 = np.array(pts).T
    scale = m.mean()
    (floor, alpha), *_ = np.linalg.lstsq(np.vstack([np.ones_like(m), m / scale]).T, a1,
                                         rcond=None)
    alpha /= scale
    misfit = float(np.sqrt(np.mean((floor + alpha * m - a1) ** 2)))
    best = min((j for j in jobs if j["controller"] == "integrator"),
               key=lambda j: j["contrast_A1"])
    doc = {"calibration_g1": cal, "floor": float(floor), "alpha": float(alpha),
           "rms_misfit": misfit, "n_points": int(m.size),
           "best_integrator": f"{best['stage1.gain']}/{best['stage2.gain']}",
           "best_integrator_A1": best["contrast_A1"], "bound_A1": {}, "ratio": {}}
    for g in g1s:
        r = per_g1[str(g)][label]
        ref = next(j for j in jobs if j["stage1.gain"] == g and j["controller"] == "integrator")
        name = f"integrator {ref['stage1.gain']}/{ref['stage2.gain']}"
        a1b = ref["contrast_A1"] - alpha * (r[name]["sum_A1"] - r["bound"]["sum_A1"])
        doc["bound_A1"][str(g)] = float(a1b)
        doc["ratio"][str(g)] = float(best["contrast_A1"] / a1b)
    return doc


if __name__ == "__main__":
    main()
