"""The CAO gap against the peer, set beside the run-to-run scatter (issue 16, docs/VALIDATION.md).

Reads the ``--json`` files of ``compare.py`` runs (CAO, both codes, one file per seed; files
of ``--only ours`` runs add seeds to our side only) and prints, per separation 1..15
lambda/D: the geometric mean over seeds of our contrast and of the peer's, their ratio, and
the standard deviation of ln(contrast) between seeds (the scatter of one run) in each code,
with the same numbers for the 1-4, 5-8 and 9-15 lambda/D band means of ln(contrast) and for
the WFEs.  ``halo`` is the part of ln(ours / peer) the small-phase law expects from the two
CAO WFEs alone (halo level ~ residual variance: 2 ln(WFE_ours / WFE_peer)); the columns
``ln ratio - halo`` and its ratio to the SD are what is left beyond it.

    python benchmarks/peer/gap_table.py results/peer/B-*.json results/peer/C-*.json

The SD of the difference of the two means is s sqrt(1/n_ours + 1/n_peer), with s the pooled
SD of one run (both codes' seeds, each about its own code's mean; the two codes' scatters are
assumed equal, which the two SD columns let one check).  A ratio is resolved when
|ln(ours / peer)| exceeds twice that.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

BANDS = ((1, 4), (5, 8), (9, 15))
WFE_KEYS = (("wfe_turbulence_nm", "turbulence WFE [nm]"), ("wfe_stage1_nm", "stage-1 WFE [nm]"),
            ("wfe_stage2_nm", "CAO WFE [nm]"))


def load(paths):
    """Our runs and the peer's, each a list of the ``compare.py`` dicts of its CAO runs."""
    ours, theirs = [], []
    for p in paths:
        try:
            run = json.loads(Path(p).read_text())["runs"].get("2")
        except (OSError, ValueError, KeyError) as e:
            raise SystemExit(f"gap_table: {p}: not a compare.py --json file ({e})") from None
        if run is None:
            continue
        if run["ours"]:
            ours.append(run["ours"])
        if run["theirs"]:
            theirs.append(run["theirs"])
    return ours, theirs


def ln_contrast(runs) -> np.ndarray:
    """(n_runs, 15) natural log of the contrast at 1..15 lambda/D."""
    return np.log(np.array([r["contrast"] for r in runs], dtype=float))


def sd(x: np.ndarray) -> float:
    return float(np.std(x, ddof=1)) if len(x) > 1 else float("nan")


def table(ours, theirs) -> str:
    lo, lt = ln_contrast(ours), ln_contrast(theirs)
    n_o, n_t = len(ours), len(theirs)
    halo = 2.0 * math.log(np.mean([r["wfe_stage2_nm"] for r in ours])
                          / np.mean([r["wfe_stage2_nm"] for r in theirs]))
    rows = [f"runs: ours {n_o}, peer {n_t}", "",
            "| separation | ours | peer | ours / peer | ln ratio | SD ln one run: ours / peer "
            "| SD of the difference | ln ratio / SD | ln ratio - halo | (ln ratio - halo) / SD |",
            "|---|---|---|---|---|---|---|---|---|---|"]

    def row(name, x_o, x_t):
        d = x_o.mean() - x_t.mean()
        dof = n_o + n_t - 2
        ss = ((x_o - x_o.mean()) ** 2).sum() + ((x_t - x_t.mean()) ** 2).sum()
        sdd = math.sqrt(ss / dof * (1.0 / n_o + 1.0 / n_t)) if dof > 0 else float("nan")
        return (f"| {name} | {math.exp(x_o.mean()):.2e} | {math.exp(x_t.mean()):.2e} "
                f"| {math.exp(d):.2f} | {d:+.2f} | {sd(x_o):.2f} / {sd(x_t):.2f} "
                f"| {sdd:.2f} | {d / sdd:+.1f} | {d - halo:+.2f} | {(d - halo) / sdd:+.1f} |")

    for i in range(lo.shape[1]):
        rows.append(row(f"{i + 1} lambda/D", lo[:, i], lt[:, i]))
    for a, b in BANDS:
        rows.append(row(f"{a}-{b} lambda/D (band mean of ln)", lo[:, a - 1:b].mean(axis=1),
                        lt[:, a - 1:b].mean(axis=1)))
    rows += ["", "| quantity | ours (mean, SD) | peer (mean, SD) | ours / peer |",
             "|---|---|---|---|"]
    for key, name in WFE_KEYS:
        a = np.array([r[key] for r in ours])
        b = np.array([r[key] for r in theirs])
        rows.append(f"| {name} | {a.mean():.1f} ({sd(a):.1f}) | {b.mean():.1f} ({sd(b):.1f}) "
                    f"| {a.mean() / b.mean():.3f} |")
    w_o = np.mean([r["wfe_stage2_nm"] for r in ours])
    w_t = np.mean([r["wfe_stage2_nm"] for r in theirs])
    rows.append(f"\nhalo = ln of the halo level (CAO WFE ratio)^2 = ({w_o:.1f} / {w_t:.1f})^2 "
                f"= {(w_o / w_t) ** 2:.3f}: {halo:+.3f}")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("json", nargs="+", type=Path, help="compare.py --json files (CAO runs)")
    args = p.parse_args(argv)
    ours, theirs = load(args.json)
    if not ours or not theirs:
        raise SystemExit("gap_table: need CAO runs of both codes (compare.py --stages 2 --json)")
    print(table(ours, theirs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
