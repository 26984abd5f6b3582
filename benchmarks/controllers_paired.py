"""Issue 22: standard errors and paired ratios of one case of ``controllers_table.py``.

Usage: python benchmarks/controllers_paired.py PREFIX [REF_JOB]

Reads PREFIX.jsonl (its ``segments`` entries, :func:`controllers_table.segment_doc`) and
prints JSON: per job the raw contrast in A1-A3 and the final WFE with their standard
errors, and against the reference job (REF_JOB, default the integrator of least A1) the
ratios ``A_ref / A_job`` ("x deeper") and the WFE difference ``WFE_job - WFE_ref`` [nm]
with their standard errors.

Errors: the delete-one-segment jackknife (Efron & Stein 1981; ``engine.stats``) over the
engine's own segments (``engine.stats.segment_steps``: at most 20 contiguous segments of at
least 0.1 s after the burn-in; 0.48 s in a 10-s run with a 0.4-s burn-in).  A contrast is
``sum_s coro_A,s / sum_s psf_peak,s`` (the engine's annulus mean of the mean coronagraphic
image over the peak of the mean PSF); a WFE is ``sqrt`` of the frame-weighted mean of the
segments' mean square WFE.  The jobs of one batch see the same turbulence step for step,
so a ratio's replicate drops the same segment from both jobs (paired): the common
turbulence cancels in its error.  Segments much longer than the residual's correlation time
make the segment means nearly independent; the speckles at 2 lambda/D live about 0.4 s
(engine.stats docstring), comparable to a 0.48-s segment, so the single-job errors at A1
are lower bounds.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from caosweep.engine.stats import jackknife_stderr

ANNULI = ("A1", "A2", "A3")


def sums_of(job: dict) -> tuple[np.ndarray, np.ndarray]:
    """(B, 5) per-segment sums [psf_peak, coro_A1, coro_A2, coro_A3, count * ms_wfe] and the
    (B,) science-frame counts of one job."""
    s = job["segments"]
    count = np.asarray(s["count"], float)
    cols = [s["psf_peak"]] + [s["coro_" + a] for a in ANNULI]
    cols.append(count * np.asarray(s["wfe_ms_nm2"], float))
    return np.array(cols, float).T, count


def stat_one(mean: np.ndarray) -> np.ndarray:
    """(A1, A2, A3, WFE [nm]) of the mean per-segment sums of one job."""
    return np.concatenate([mean[1:4] / mean[0], [np.sqrt(mean[4])]])


def main() -> None:
    prefix = sys.argv[1]
    jobs = [json.loads(x) for x in open(prefix + ".jsonl")]
    ok = [j for j in jobs if j.get("segments") and "error" not in j["segments"]]
    ints = [j for j in ok if j["controller"] == "integrator"]
    if len(sys.argv) > 2:
        ref = next(j for j in ok if j["job"] == int(sys.argv[2]))
    else:
        ref = min(ints, key=lambda j: j["contrast_A1"])
    s_ref, c_ref = sums_of(ref)
    out = {"prefix": prefix, "reference_job": ref["job"],
           "reference": f"{ref['controller']} {ref['stage1.gain']}/{ref['stage2.gain']}",
           "n_segments": int(c_ref.size), "segment_s": ref["segments"]["segment_s"],
           "jobs": []}
    for j in ok:
        s, c = sums_of(j)
        if not np.array_equal(c, c_ref):
            raise ValueError(f"job {j['job']}: segments differ from the reference's")
        value = stat_one(s.sum(axis=0) / c.sum())
        se = jackknife_stderr(s, c, stat_one)
        both = np.hstack([s_ref, s])

        def paired(mean):
            a, b = stat_one(mean[:5]), stat_one(mean[5:])
            return np.concatenate([a[:3] / b[:3], [b[3] - a[3]]])

        pv = paired(both.sum(axis=0) / c.sum())
        pse = jackknife_stderr(both, c, paired)
        doc = {"job": j["job"], "controller": j["controller"],
               "g1": j["stage1.gain"], "g2": j["stage2.gain"],
               "wfe_stage1_nm": j["wfe_stage1_nm"]}
        for k, a in enumerate(ANNULI):
            doc[a] = float(value[k])
            doc[a + "_se"] = float(se[k])
            doc["ratio_" + a] = float(pv[k])
            doc["ratio_" + a + "_se"] = float(pse[k])
        doc.update(wfe_nm=float(value[3]), wfe_nm_se=float(se[3]),
                   dwfe_nm=float(pv[3]), dwfe_nm_se=float(pse[3]))
        out["jobs"].append(doc)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
