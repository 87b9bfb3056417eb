"""One method's visibility calibration pooled over experiments' results, and its plot.

    .venv/bin/python scripts/visibility-pooled.py --method random --out docs/graphical/stereo-map/visibility.png \
        "with the map" results/a/results.csv results/b/results.csv :: "before" results/c/results.csv ...

Each group is a label and the results CSVs (``bodyschema experiment``) pooled under it; groups are separated
by ``::``. Per file and pooled: the worst bin of >= 30 attempts, the chance that a calibrated predictor is as
far off on the same predictions (``bodyschema.visibility.calibration_check``), the log-likelihood per
attempt; then the pooled bins. An attempt is seen when it has no miss cause (as ``experiment`` counts it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bodyschema.experiment import read_csv
from bodyschema.plots import plot_visibility
from bodyschema.visibility import calibration, calibration_check


def attempts(path: Path, method: str) -> tuple[list[float], list[bool]]:
    """Every attempt of ``method``'s runs in the results CSV ``path``: its predicted chance, whether it was seen
    (no miss cause), as ``experiment``'s own summary counts them (``bodyschema.experiment.visibility_summary``)."""
    rows = [r for r in read_csv(path) if r["method"] == method and int(r["iteration"]) >= 1]
    return [float(r["p_seen"]) for r in rows], [not r.get("miss_cause") for r in rows]


def describe(name: str, p: list[float], seen: list[bool]) -> str:
    check = calibration_check(p, seen)
    q = np.clip(np.array(p), 1e-6, 1 - 1e-6)
    s = np.array(seen, dtype=float)
    ll = float(np.mean(s * np.log(q) + (1 - s) * np.log(1 - q)))
    worst = check["worst_gap"]
    return (
        f"{name}: {len(p)} attempts, worst bin {worst if worst is None else round(worst, 3)}, "
        f"p {check['p_value']}, a calibrated one beyond 0.1: {check['p_beyond']}, log-likelihood {ll:.4f}"
    )


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--method", default="random")
    parser.add_argument("--out", type=Path, required=True, help="the plot (PNG)")
    parser.add_argument("groups", nargs="+", help="LABEL CSV... [:: LABEL CSV...]")
    args = parser.parse_args(argv)
    groups: list[list[str]] = [[]]
    for item in args.groups:
        if item == "::":
            groups.append([])
        else:
            groups[-1].append(item)
    cal = {}
    for group in groups:
        if len(group) < 2:
            parser.error("each group is a label and at least one results CSV")
        label, files = group[0], [Path(f) for f in group[1:]]
        pooled_p: list[float] = []
        pooled_s: list[bool] = []
        for f in files:
            p, s = attempts(f, args.method)
            print(describe(f"  {label} | {f}", p, s))
            pooled_p += p
            pooled_s += s
        print(describe(f"{label} (pooled)", pooled_p, pooled_s))
        bins = calibration(pooled_p, pooled_s)
        for b in bins:
            gap = b["observed"] - b["predicted"]
            print(f"    {b['lo']:.1f}-{b['hi']:.1f}: {b['n']:5d} attempts, predicted {b['predicted']:.3f}, "
                  f"seen {b['observed']:.3f}, gap {gap:+.3f}")  # fmt: skip
        cal[label] = bins
    plot_visibility(cal, args.out)
    print(f"plot: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
