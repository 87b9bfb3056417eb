"""Paired comparisons of experiment results: each variant against a baseline over the same repetitions.

The repetitions of an experiment share their seeds across variants (the same start, the same worn arm,
the same test set), so variant and baseline are compared run by run: the median of each, the median of
the paired ratios, and the Wilcoxon signed-rank test's two-sided p on the paired differences (scipy). With
a second results folder the comparison is each variant there against the same variant here (both eyes
against one, say, on the same seeds). A p above 0.05 is marked "n.s." (not significant).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import wilcoxon

from bodyschema.experiment import curves, read_csv

METRICS = (("pos_err_mm", "position mm"), ("ori_err_deg", "orientation deg"))


@dataclass(frozen=True)
class Paired:
    """One variant against its baseline at one iteration, in one metric, over ``n`` paired runs."""

    label: str
    baseline: str
    iteration: int
    metric: str
    n: int
    median: float
    baseline_median: float
    ratio: float  # median of the paired ratios
    p: float

    @property
    def verdict(self) -> str:
        if not np.isfinite(self.p) or self.p > 0.05:
            return "n.s."
        return "better" if self.median < self.baseline_median else "worse"


def _by_rep(rows: Sequence[dict[str, Any]]) -> dict[str, dict[int, dict[int, dict[str, float]]]]:
    """label -> rep -> iteration -> metrics."""
    out: dict[str, dict[int, dict[int, dict[str, float]]]] = {}
    labels = curves(rows)  # validates the columns and gives the labels the summaries use
    for r in rows:
        label = str(r["method"]) + (f" {r['param']}" if r.get("param") else "")
        if label not in labels:
            continue
        out.setdefault(label, {}).setdefault(int(r["rep"]), {})[int(r["iteration"])] = {
            m: float(r[m]) for m, _ in METRICS
        }
    return out


def pair(
    a: dict[int, dict[int, dict[str, float]]], b: dict[int, dict[int, dict[str, float]]], iteration: int, metric: str
) -> tuple[np.ndarray, np.ndarray]:
    """The values of runs present in both, at ``iteration``."""
    reps = sorted(r for r in a if r in b and iteration in a[r] and iteration in b[r])
    return np.array([a[r][iteration][metric] for r in reps]), np.array([b[r][iteration][metric] for r in reps])


def compare(
    rows: Sequence[dict[str, Any]],
    baseline: str,
    iterations: Sequence[int],
    other: Sequence[dict[str, Any]] | None = None,
) -> list[Paired]:
    """Each variant of ``rows`` against ``baseline`` (a label of ``rows``), or with ``other`` each variant of
    ``other`` against the same label of ``rows``."""
    here = _by_rep(rows)
    there = _by_rep(other) if other is not None else None
    if there is None and baseline not in here:
        raise ValueError(f"no variant {baseline!r} in the results (have: {', '.join(sorted(here))})")
    out = []
    for label in sorted(there if there is not None else here):
        if there is None and label == baseline:
            continue
        base_label = label if there is not None else baseline
        if base_label not in here:
            continue
        mine = (there if there is not None else here)[label]
        for k in iterations:
            for metric, _ in METRICS:
                x, y = pair(mine, here[base_label], k, metric)
                if len(x) == 0:
                    continue
                diff = x - y
                p = float(wilcoxon(x, y).pvalue) if len(x) >= 6 and np.any(diff != 0) else float("nan")
                ratio = float(np.median(x / np.maximum(y, 1e-12)))
                med_x, med_y = float(np.median(x)), float(np.median(y))
                out.append(Paired(label, base_label, k, metric, len(x), med_x, med_y, ratio, p))
    return out


def format_table(result: Sequence[Paired], across: bool) -> str:
    """Markdown: one line per variant and iteration, position and orientation side by side."""
    head = "| variant | k | n |"
    base = "same variant, first folder" if across else "baseline"
    for _, name in METRICS:
        head += f" {name} | {base} | paired ratio | p |"
    lines = [head, "|---" * (3 + 4 * len(METRICS)) + "|"]
    keyed = {(r.label, r.iteration, r.metric): r for r in result}
    seen: list[tuple[str, int]] = []
    for row in result:
        if (row.label, row.iteration) not in seen:
            seen.append((row.label, row.iteration))
    for label, k in seen:
        cells = [label, str(k)]
        n = ""
        parts = []
        for metric, _ in METRICS:
            r = keyed.get((label, k, metric))
            if r is None:
                parts += ["", "", "", ""]
                continue
            n = str(r.n)
            p = "n/a" if not np.isfinite(r.p) else f"{r.p:.2g}"
            mark = "" if r.verdict == "better" else f" ({r.verdict})"
            parts += [f"{r.median:.3g}", f"{r.baseline_median:.3g}", f"{r.ratio:.2f}", p + mark]
        lines.append("| " + " | ".join([*cells, n, *parts]) + " |")
    return "\n".join(lines) + "\n"


def run(results: Path, baseline: str, iterations: Sequence[int], other: Path | None = None) -> str:
    """The table for ``results`` (a folder with results.csv, or the file), optionally against ``other``."""

    def load(path: Path) -> list[dict[str, Any]]:
        path = path / "results.csv" if path.is_dir() else path
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no results.csv (an experiment's --out folder)")
        return read_csv(path)

    rows = load(results)
    found = compare(rows, baseline, iterations, load(other) if other is not None else None)
    if not found:
        raise ValueError("nothing to compare: no common variants, repetitions or iterations")
    return format_table(found, other is not None)
