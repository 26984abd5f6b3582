"""The gain searches of a sweep (gain factor axes) as rounds of jobs: the grid lists
``gain_search1/2`` (one round per stage: the jobs of previous versions, same keys and
indices), the bounded search (``gain_optimizer = "bounded"``), the analytic-seeded search
(``gain_optimizer = "analytic"``), ``rate_search2`` and ``joint_gains``.

Per flux point (magnitude, r0, beam, split; sweep.expand.search_points):

1. stage 1 alone (``gain1_factor`` an axis): the stage-1 gain minimising ``wfe_stage1_nm``,
   golden section on ``[0, gain_max1]`` (sweep.optimize) or the list ``gain_search1``;
2. the CAO (``gain2_factor`` an axis), with that stage-1 gain, at each stage-2 rate of
   ``rate_search2`` (default: the configured rate): the stage-2 gain minimising ``wfe_nm``,
   golden section on ``[0, gain_max2]`` or ``gain_search2``.  Gain 0 is "stage 2 off": the
   DM2 stays flat and the final WFE is the stage-1 WFE of the same CAO loop, which every CAO
   job reports (``wfe_stage1_nm``: stage 1 never sees stage 2), so it is known without a
   job and competes with the searched gains (at the configured rate only, see
   :func:`_off_rate`).  The rate and gain of lowest WFE win (the first rate listed on a
   tie).

With ``gain_optimizer = "analytic"`` each stage's search is seeded by the analytic tier
(caosweep.analytic, docs/ANALYTIC.md): per flux point (and rate) a golden section on the
analytic objective over the whole range ``[0, gain_max]`` to ``min(gain_xtol,
ANALYTIC_XTOL)`` (well under a second per evaluation, run in the parent) proposes the
optimum ``g_a`` (stage 2: with the physical stage-1 optimum, gain 0 = the analytic stage-1
WFE a candidate), and the physical golden section then runs on ``[max(0, g_a - w),
min(gain_max, g_a + w)]`` (``w`` = ``gain_bracket``) to ``gain_xtol``.  Where the analytic
model has no finite value at any searched gain (status "diverged", e.g. a faint CAO whose
pyramid optical gain has no fixed point) or raises, that stage falls back to the full
bounded search; /optima says which (``analytic1_status`` / ``analytic2_status``: "ok",
"diverged: full bounded search", "failed: full bounded search") and holds the proposals
(``gain1_analytic``, ``gain2_analytic``), the analytic evaluations (``n_analytic1``,
``n_analytic2``) and the physical brackets (``refine1_lo`` ... ``refine2_hi``); the analytic
points are in /optima/evaluations with search "analytic1" / "analytic2" and key "".  Gain 0
("stage 2 off") stays a candidate of the physical stage-2 search as above.

3. optionally (``joint_gains = true``, with both factor axes), the joint optimum by one
   pass of coordinate descent from the individual optimum: the stage-1 gain minimising the
   CAO's ``wfe_nm`` (stage-2 gain and rate fixed), then the stage-2 gain with that stage-1
   gain, each by the same search (kind "joint"; with gain_optimizer "analytic" each line
   is analytic-seeded: the analytic CAO WFE along the line proposes the gain, the physical
   golden section refines it on +-gain_bracket, :func:`_joint`).  The paper's Fig.
   "OptiGainCheck" compares the two optima; the grid stays on the individual optimum (its
   factors are relative to it) and /optima gains gain1_joint, gain2_joint, wfe_joint_nm,
   n_eval_joint (physical jobs of the joint search; "analytic": also
   gain1/2_joint_analytic, joint1/2_status, joint1/2_lo/hi, n_analytic_joint).

Each round sends one job per search still running (a golden section asks one gain at a time;
a grid all its gains at once), waits for them, and tells each search its value (a diverged
or failed job: +inf).  Jobs share the sweep's seed (common random numbers), so the searches
are deterministic: a resumed sweep replays them and finds their jobs finished.  The result
goes to ``/optima`` (one row per flux point) and ``/optima/evaluations`` (one row per
evaluated point, in order, with the derived gain-0 points, key "").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from caosweep.config import apply_overrides
from caosweep.store import hdf5
from caosweep.sweep.expand import Job, make_job, search_points
from caosweep.sweep.optimize import GoldenSection, GridSearch, n_evaluations
from caosweep.sweep.spec import SweepSpec

#: Final bracket of the golden section on the analytic objective (gain_optimizer
#: "analytic"; at most gain_xtol): 12 analytic evaluations on [0, 1].
ANALYTIC_XTOL = 0.01


def uses_rounds(spec: SweepSpec) -> bool:
    """True if the spec has gain searches (gain factor axes): they all run here."""
    return spec.uses_factors


def rates(spec: SweepSpec) -> tuple:
    """The stage-2 rates searched (None: the configured rate, no job parameter)."""
    return tuple(spec.rate_search2) or (None,)


def estimate_jobs(spec: SweepSpec) -> int:
    """About how many search jobs :func:`run_gain_searches` runs (progress estimate)."""
    n_fp = len(search_points(spec))

    def per(stage: int) -> int:
        gmax = getattr(spec, f"gain_max{stage}")
        if spec.gain_optimizer == "bounded":
            return n_evaluations(0.0, gmax, spec.gain_xtol)
        if spec.gain_optimizer == "analytic":
            return n_evaluations(0.0, min(gmax, 2 * spec.gain_bracket), spec.gain_xtol)
        return len(getattr(spec, f"gain_search{stage}"))

    n = n_fp * per(1) if "gain1_factor" in spec.axes else 0
    if "gain2_factor" in spec.axes:
        n += n_fp * per(2) * len(rates(spec))
    if spec.joint_gains:
        n += n_fp * (per(1) + per(2))
    return n


@dataclass
class SearchOutcome:
    """What the searches found: per flux point the gains (and rate) and the jobs run."""

    jobs: list[Job] = field(default_factory=list)
    opt1: dict = field(default_factory=dict)
    opt2: dict = field(default_factory=dict)
    rate2: dict = field(default_factory=dict)
    wfe2: dict = field(default_factory=dict)            # CAO WFE at the optimum [nm]
    optima: dict = field(default_factory=dict)          # /optima columns
    evaluations: dict = field(default_factory=dict)     # /optima/evaluations columns


@dataclass
class Proposal:
    """The analytic tier's proposal for one stage's gain at one flux point (and rate)."""

    status: str                    # "ok" or "<diverged|failed>: full bounded search"
    gain: float                    # the analytic optimum (NaN unless ok)
    n_eval: int                    # analytic evaluations
    lo: float = math.nan           # the physical search's bracket
    hi: float = math.nan


def _optimizer(spec: SweepSpec, stage: int, proposal: Proposal | None = None):
    gmax = getattr(spec, f"gain_max{stage}")
    if proposal is not None:                 # gain_optimizer "analytic" (docstring)
        if proposal.status == "ok":
            proposal.lo = round(max(0.0, proposal.gain - spec.gain_bracket), 4)
            proposal.hi = round(min(gmax, proposal.gain + spec.gain_bracket), 4)
        else:
            proposal.lo, proposal.hi = 0.0, gmax
        return GoldenSection(proposal.lo, proposal.hi, spec.gain_xtol)
    if spec.gain_optimizer in ("bounded", "analytic"):
        return GoldenSection(0.0, gmax, spec.gain_xtol)
    return GridSearch(tuple(getattr(spec, f"gain_search{stage}")))


def analytic_proposal(spec: SweepSpec, params, stage: int, with_off: bool,
                      cache_dir=None, record=None, metric: str | None = None) -> Proposal:
    """The analytic optimum of one stage's gain (module docstring): a golden section on
    ``[0, gain_max]`` to ``min(gain_xtol, ANALYTIC_XTOL)`` of the analytic tier's
    ``wfe_stage1_nm`` (stage 1) or ``wfe_nm`` (stage 2; with ``with_off`` gain 0 is a
    candidate at the analytic stage-1 WFE).  ``params(g)``: the job parameters at gain
    ``g``; ``record(g, wfe_nm)`` is called for every point evaluated; ``metric``: the
    analytic objective instead (the joint search's stage-1 line: ``wfe_nm`` of the CAO)."""
    from caosweep.analytic import simulate

    metric = metric or ("wfe_stage1_nm" if stage == 1 else "wfe_nm")
    opt = GoldenSection(0.0, getattr(spec, f"gain_max{stage}"),
                        min(spec.gain_xtol, ANALYTIC_XTOL))
    off = math.nan
    while (g := opt.ask()) is not None:
        try:
            cfg = apply_overrides(make_job(spec, 0, "analytic", params(g), {}).config,
                                  {"run.fidelity": "analytic"})
            r = simulate(cfg, cache_dir=cache_dir)
        except Exception:                    # the physical search is the fallback
            return Proposal("failed: full bounded search", math.nan, len(opt.points) + 1)
        v = float(getattr(r, metric)) if r.status == "ok" else math.inf
        opt.tell(g, v)
        if record is not None:
            record(g, v)
        if r.status == "ok" and not math.isfinite(off):
            off = float(r.wfe_stage1_nm)
    if not any(math.isfinite(f) for _, f in opt.points):
        return Proposal("diverged: full bounded search", math.nan, len(opt.points))
    if with_off and math.isfinite(off):
        opt.tell_extra(0.0, off)
        if record is not None:
            record(0.0, off)
    return Proposal("ok", opt.best()[0], len(opt.points))


def _value(row, metric: str) -> float:
    if row is None or row["status"] != "ok":
        return math.inf
    v = float(row[metric])
    return v if math.isfinite(v) else math.inf


class _Rounds:
    """Runs the rounds of searches through a SweepRunner (its _execute / _rewrite_jobs)."""

    def __init__(self, runner, spec: SweepSpec, start: int, finished: set, prog):
        self.runner, self.spec, self.start = runner, spec, start
        self.finished, self.prog = finished, prog
        self.jobs: list[Job] = []
        self.rows: list[dict] = []             # evaluations, in order

    def run(self, searches: dict, kind: str, metric: str, stage: int) -> dict:
        """``searches``: name -> (optimizer, params of a gain, flux point, rate).  Returns
        name -> the rows of the ok jobs (for the derived gain-0 point)."""
        ok_rows: dict = {}
        while True:
            batch = []
            for name, (opt, params, _fp, _rate) in searches.items():
                for g in opt.asks():
                    j = make_job(self.spec, self.start + len(self.jobs), kind, params(g), {})
                    self.jobs.append(j)
                    batch.append((name, g, j))
            if not batch:
                return ok_rows
            self.runner._rewrite_jobs(self.jobs)
            self.runner._execute([b[2] for b in batch], self.finished, self.prog)
            table = hdf5.read_table(self.runner.out).drop_duplicates("key", keep="last")
            by_key = {k: r for k, r in zip(table["key"], table.to_dict("records"))}
            for name, g, j in batch:
                opt, _, fp, rate = searches[name]
                row = by_key.get(j.key)
                v = _value(row, metric)
                opt.tell(g, v)
                if row is not None and row["status"] == "ok":
                    ok_rows.setdefault(name, row)
                self._eval(kind, fp, stage, rate, g, v, row, j.key, metric)

    def _eval(self, kind, fp, stage, rate, gain, value, row, key, metric) -> None:
        se = float(row["wfe_nm_stderr"]) if row is not None and "wfe_nm_stderr" in row \
            and metric == "wfe_nm" else math.nan
        self.rows.append({"mag": fp[0], "r0": fp[1], "beam": fp[2], "split": fp[3],
                          "search": kind, "stage": stage,
                          "rate2_hz": math.nan if rate is None else rate,
                          "gain": gain, "wfe_nm": value if math.isfinite(value) else math.nan,
                          "wfe_nm_stderr": se, "key": key, "order": len(self.rows)})


def run_gain_searches(runner, spec: SweepSpec, start: int, finished: set,
                      prog) -> SearchOutcome:
    """Run the searches of the module docstring (jobs indexed from ``start``)."""
    rounds = _Rounds(runner, spec, start, finished, prog)
    points = search_points(spec)
    base_rate = spec.base.stage2.rate_hz
    out = SearchOutcome()
    s1: dict = {}
    analytic = spec.gain_optimizer == "analytic"
    prop1: dict = {}
    prop2: dict = {}

    def seed(name, params, stage, fp, rate, with_off, props):
        """The analytic proposal of one search (gain_optimizer "analytic"), else None."""
        if not analytic:
            return None
        props[name] = analytic_proposal(
            spec, params, stage, with_off, runner.cache_dir,
            lambda g, v: rounds._eval(f"analytic{stage}", fp, stage, rate, g, v, None, "",
                                      "analytic"))
        return props[name]

    if "gain1_factor" in spec.axes:
        for fp, p in points:
            def params1(g, p=p):
                return dict(p, gain1=g, stages=1, gain1_factor=math.nan,
                            gain2_factor=math.nan)

            s1[fp] = (_optimizer(spec, 1, seed(fp, params1, 1, fp, None, False, prop1)),
                      params1, fp, None)
        rounds.run(s1, "search1", "wfe_stage1_nm", 1)
        for fp, (opt, *_) in s1.items():
            g, _ = opt.best()
            if math.isfinite(g):
                out.opt1[fp] = g
    s2: dict = {}
    if "gain2_factor" in spec.axes:
        off_rate = _off_rate(rates(spec), base_rate)
        for fp, p in points:
            g1 = out.opt1.get(fp, p["gain1"])
            for rate in rates(spec):
                def params2(g, p=p, g1=g1, rate=rate):
                    return dict(p, gain1=g1, gain2=g, stages=2, rate2=rate,
                                gain1_factor=math.nan, gain2_factor=math.nan)

                prop = seed((fp, rate), params2, 2, fp, rate, rate == off_rate, prop2)
                s2[(fp, rate)] = (_optimizer(spec, 2, prop), params2, fp, rate)
        ok_rows = rounds.run(s2, "search2", "wfe_nm", 2)
        for name, (opt, _, fp, rate) in s2.items():
            row = ok_rows.get(name)
            if row is not None and rate == off_rate:     # gain 0 = stage 2 off (docstring)
                opt.tell_extra(0.0, float(row["wfe_stage1_nm"]))
                rounds._eval("search2", fp, 2, rate, 0.0, float(row["wfe_stage1_nm"]), None,
                             "", "wfe_stage1_nm")
        for fp, _ in points:
            cands = [(opt.best(), rate) for (f, rate), (opt, *_) in s2.items() if f == fp]
            cands = [c for c in cands if math.isfinite(c[0][1])]
            if cands:
                (g, f), rate = min(cands, key=lambda c: c[0][1])
                out.opt2[fp] = g
                out.wfe2[fp] = f
                if spec.rate_search2:            # the CAO grid jobs' rate (job parameter)
                    out.rate2[fp] = rate
    jprops: dict = {}
    joint = _joint(spec, rounds, points, out, analytic, runner.cache_dir,
                   jprops) if spec.joint_gains and out.opt2 else {}
    out.jobs = rounds.jobs
    out.optima = _optima_columns(points, s1, s2, out, base_rate)
    if analytic:
        out.optima.update(_analytic_columns(spec, points, prop1, prop2, out))
    if spec.joint_gains:
        out.optima.update(_joint_columns(points, joint, jprops if analytic else None))
    out.evaluations = {k: [r[k] for r in rounds.rows] for k in
                       ("mag", "r0", "beam", "split", "search", "stage", "rate2_hz", "gain",
                        "wfe_nm", "wfe_nm_stderr", "key", "order")} if rounds.rows else {}
    return out


def _off_rate(searched: tuple, base_rate: float):
    """The rate whose gain-0 point stands for "stage 2 off": the configured one (then the
    loop is exactly the stage-1-alone job's), else the first searched.  At the other rates
    gain 0 would differ only by the stage-1 sampling of the turbulence, not a choice."""
    for r in searched:
        if r is None or r == base_rate:
            return r
    return searched[0]


def _joint(spec: SweepSpec, rounds: _Rounds, points, out: SearchOutcome,
           analytic: bool = False, cache_dir=None, props: dict | None = None) -> dict:
    """Coordinate descent from the individual optimum (module docstring, 3): flux point
    -> (gain1, gain2, wfe_nm, physical jobs) of the joint optimum (the individual one
    unless a point of lower WFE is found).

    With ``analytic`` (gain_optimizer "analytic"; ``cache_dir``: the calibration cache
    folder, None for the default) each line search is analytic-seeded like the individual
    ones: the analytic tier's CAO ``wfe_nm`` along the line (the other gain and the rate
    fixed at the current point) proposes the gain, the physical golden section runs on the
    proposal +- gain_bracket (the full range where the analytic model diverges or
    fails).  ``props[(fp, stage)]`` receives each :class:`Proposal`; the analytic points
    go to /optima/evaluations as search "analytic_joint" (key "")."""
    result = {}
    todo = [(fp, p) for fp, p in points if fp in out.opt2]
    cur = {fp: (out.opt1.get(fp, p["gain1"]), out.opt2[fp]) for fp, p in todo}
    best_f = {fp: out.wfe2.get(fp, math.inf) for fp, _ in todo}   # accept improvements only
    n_phys = dict.fromkeys(cur, 0)
    for stage in (1, 2):
        searches = {}
        for fp, p in todo:
            g1, g2 = cur[fp]

            def params(g, p=p, g1=g1, g2=g2, fp=fp, stage=stage):
                return dict(p, gain1=g if stage == 1 else g1, gain2=g if stage == 2 else g2,
                            stages=2, rate2=out.rate2.get(fp), gain1_factor=math.nan,
                            gain2_factor=math.nan)

            prop = None
            if analytic:                     # props is given with analytic
                rate = out.rate2.get(fp)
                prop = props[(fp, stage)] = analytic_proposal(
                    spec, params, stage, False, cache_dir,
                    lambda g, v, fp=fp, stage=stage, rate=rate: rounds._eval(
                        "analytic_joint", fp, stage, rate, g, v, None, "", "analytic"),
                    metric="wfe_nm")
            searches[fp] = (_optimizer(spec, stage, prop), params, fp, out.rate2.get(fp))
        rounds.run(searches, "joint", "wfe_nm", stage)
        for fp, (opt, *_) in searches.items():
            n_phys[fp] += len(opt.points)
            g, f = opt.best()
            if math.isfinite(f) and f < best_f[fp]:
                best_f[fp] = f
                cur[fp] = (g, cur[fp][1]) if stage == 1 else (cur[fp][0], g)
    for fp, _ in todo:
        result[fp] = (*cur[fp], best_f[fp] if math.isfinite(best_f[fp]) else math.nan,
                      n_phys[fp])
    return result


def _joint_columns(points, joint: dict, props: dict | None) -> dict:
    """/optima columns of the joint search (:func:`_joint`); with ``props`` (analytic-
    seeded) also per line (1: stage-1 gain, 2: stage-2 gain) the proposal, its status and
    the physical bracket, and the analytic evaluations of both lines."""
    cols: dict = {k: np.array([joint.get(fp, (math.nan,) * 3 + (0,))[i] for fp, _ in points])
                  for i, k in enumerate(("gain1_joint", "gain2_joint", "wfe_joint_nm",
                                         "n_eval_joint"))}
    if props is None:
        return cols
    for stage in (1, 2):
        prs = [props.get((fp, stage)) or Proposal("", math.nan, 0) for fp, _ in points]
        cols[f"gain{stage}_joint_analytic"] = np.array([p.gain for p in prs])
        cols[f"joint{stage}_status"] = [p.status for p in prs]
        cols[f"joint{stage}_lo"] = np.array([p.lo for p in prs])
        cols[f"joint{stage}_hi"] = np.array([p.hi for p in prs])
    cols["n_analytic_joint"] = np.array([sum(props[k].n_eval for k in ((fp, 1), (fp, 2))
                                             if k in props) for fp, _ in points])
    return cols


def _optima_columns(points, s1: dict, s2: dict, out: SearchOutcome, base_rate: float) -> dict:
    cols: dict[str, list] = {k: [] for k in (
        "mag", "r0", "beam", "split", "gain1_opt", "gain2_opt", "rate2_opt",
        "wfe_stage1_opt_nm", "wfe_opt_nm", "stage2_off", "n_eval1", "n_eval2")}
    for fp, _ in points:
        for k, v in zip(("mag", "r0", "beam", "split"), fp):
            cols[k].append(v)
        cols["gain1_opt"].append(out.opt1.get(fp, math.nan))
        cols["gain2_opt"].append(out.opt2.get(fp, math.nan))
        cols["rate2_opt"].append(out.rate2.get(fp, base_rate) if fp in out.opt2 else math.nan)
        cols["wfe_stage1_opt_nm"].append(s1[fp][0].best()[1] if fp in s1 else math.nan)
        best2 = [opt.best()[1] for (f, _), (opt, *_) in s2.items() if f == fp]
        best2 = [b for b in best2 if math.isfinite(b)]
        cols["wfe_opt_nm"].append(min(best2) if best2 else math.nan)
        cols["stage2_off"].append(int(out.opt2.get(fp, math.nan) == 0.0))
        cols["n_eval1"].append(len(s1[fp][0].points) if fp in s1 else 0)
        cols["n_eval2"].append(sum(len(opt.points) for (f, _), (opt, *_) in s2.items()
                                   if f == fp))
    return {k: (np.asarray(v) if k != "beam" else v) for k, v in cols.items()}


def _analytic_columns(spec: SweepSpec, points, prop1: dict, prop2: dict,
                      out: SearchOutcome) -> dict:
    """The /optima columns of gain_optimizer "analytic" (module docstring); stage 2: the
    proposal at the chosen rate (the first searched where no rate was chosen)."""
    cols: dict[str, list] = {}
    for stage, props in ((1, prop1), (2, prop2)):
        for k in ("gain{}_analytic", "analytic{}_status", "n_analytic{}", "refine{}_lo",
                  "refine{}_hi"):
            cols[k.format(stage)] = []
        for fp, _ in points:
            if stage == 1:
                pr = props.get(fp)
            else:
                rate = out.rate2.get(fp, rates(spec)[0]) if spec.rate_search2 else None
                pr = props.get((fp, rate))
            pr = pr or Proposal("", math.nan, 0)
            cols[f"gain{stage}_analytic"].append(pr.gain)
            cols[f"analytic{stage}_status"].append(pr.status)
            cols[f"n_analytic{stage}"].append(sum(p.n_eval for (k, p) in props.items()
                                                  if (k if stage == 1 else k[0]) == fp))
            cols[f"refine{stage}_lo"].append(pr.lo)
            cols[f"refine{stage}_hi"].append(pr.hi)
    return {k: (v if "status" in k else np.asarray(v)) for k, v in cols.items()}
