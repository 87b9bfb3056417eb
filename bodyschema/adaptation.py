"""``bodyschema adaptation``: the online-adaptation figures (issue 11), measured on seeds the tests do not use.

Three parts, each a set of in-process calibrations (:func:`bodyschema.calibration.calibrate`) spread over
the cores:

- ``stationary``: every method with every estimator (the smoother, the thesis EKF with its Q = 1e-7, the
  same EKF with Q = 0) on an arm that does not change; the online error against the batch MAP over the
  same accepted samples at 20, 50, 100, 200 samples, the mean NIS over samples 20..N of every run against
  the 95 % band of the mean of that many chi-square(6) draws, and the changes detected (false alarms).
- ``changes``: ``offset``, ``length`` and ``tool`` at sample K (default 100) with AL; the samples from the
  change until the error is back under twice its value just before, and the detection delay.
- ``drift``: every offset drifting from sample K (default 50); the median error over samples 2K..N against
  the stationary error of the same repetitions at the same samples.

Results go to ``OUT/adaptation.json`` and a markdown table (``OUT/adaptation.md``); ``--plots DIR`` draws
the online-vs-batch curves and the error around each change with the detections marked.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2

from bodyschema.calibration import RunConfig, calibrate
from common import metrics
from common.changes import Change, changed_model
from common.runtime import write_text_atomic
from components.estimator.core import EKF, EKFConfig
from components.estimator.refine import refine
from components.planner.core import PlannerConfig, default_gamma

ESTIMATOR_VARIANTS: dict[str, EKFConfig] = {
    "smoother": EKFConfig(estimator="smoother"),
    "thesis EKF (Q=1e-7)": EKFConfig(estimator="ekf"),
    "EKF Q=0": EKFConfig(estimator="ekf", process_var=0.0),
}
CHECKPOINTS = (20, 50, 100, 200)
ABRUPT = ("offset", "length", "tool")


@dataclass(frozen=True)
class Task:
    part: str  # stationary | change | drift
    estimator: str
    method: str
    rep: int
    kind: str = ""  # the change's kind (change and drift parts)


@dataclass(frozen=True)
class Settings:
    reps: int = 20
    samples: int = 200
    seed: int = 5000
    change_at: int = 100
    drift_at: int = 50
    setting: str = "geometric"


def _run(args: tuple[Settings, Task]) -> dict[str, Any]:
    """One calibration and what the tables need from it."""
    s, task = args
    change = None
    if task.part == "change":
        change = Change(task.kind, s.change_at, seed=s.seed + task.rep)
    elif task.part == "drift":
        change = Change("drift", s.drift_at, seed=s.seed + task.rep)
    robot = "urdf" if s.setting == "graphical" else "thesis"
    config = RunConfig(
        robot=robot,
        setting=s.setting,  # type: ignore[arg-type]
        samples=s.samples,
        seed=s.seed,
        ekf=ESTIMATOR_VARIANTS[task.estimator],
        change=change,
    )
    planner = PlannerConfig(method=task.method, gamma=default_gamma(s.setting))  # type: ignore[arg-type]  # mono
    run = calibrate(config, planner, task.rep)
    out: dict[str, Any] = {
        "task": task.__dict__,
        "pos": [r["pos_err_mm"] for r in run.rows],
        "ori": [r["ori_err_deg"] for r in run.rows],
        "wall_s": run.wall_s,
    }
    est = run.estimator
    assert est is not None
    nis = [v for i, v in enumerate(est.nis) if i >= 19 and np.isfinite(v) and est.statuses[i].value != "miss"]
    out["mean_nis"] = float(np.mean(nis)) if nis else float("nan")
    out["n_nis"] = len(nis)
    out["changes"] = [c.to_json() for c in est.changes]
    if task.part == "stationary":
        batch = {}
        truth = run.truth.arm
        for k in CHECKPOINTS:
            if k > s.samples:
                continue
            used = [smp for smp, ok in zip(run.samples[:k], run.accepted[:k], strict=True) if ok]
            # The batch MAP over the samples the online estimator accepted up to k, solved from the final
            # online estimate (near the truth, so the solver does not stop in a local minimum).
            ekf = EKF(truth, run.ekf.x.copy(), run.p0, config.ekf)
            res = refine(ekf, run.start.x0, run.p0, used, config.ekf.gate_threshold)
            batch[str(k)] = metrics.pose_errors(truth, truth.x, res.x_refined, run.truth.q_test)
        out["batch"] = batch
    if change is not None:
        out["changed_parameter"] = change.parameter
        out["truth_changed"] = changed_model(run.truth.arm, change, s.samples).name
    return out


def tasks_for(s: Settings, parts: list[str], methods: list[str], estimators: list[str]) -> list[Task]:
    tasks = []
    for rep in range(s.reps):
        for est in estimators:
            if "stationary" in parts:
                tasks += [Task("stationary", est, m, rep) for m in methods]
            if "changes" in parts and est != "EKF Q=0":
                tasks += [Task("change", est, "al", rep, kind) for kind in ABRUPT]
            if "drift" in parts and est != "EKF Q=0":
                tasks.append(Task("drift", est, "al", rep, "drift"))
    return tasks


def run_all(s: Settings, tasks: list[Task], workers: int, progress: Any = None) -> list[dict[str, Any]]:
    work = [(s, t) for t in tasks]
    results: list[dict[str, Any]] = []
    if workers <= 1:
        for w in work:
            results.append(_run(w))
            if progress:
                progress.step()
        return results
    with mp.get_context("fork").Pool(workers) as pool:
        for r in pool.imap_unordered(_run, work, chunksize=1):
            results.append(r)
            if progress:
                progress.step()
    return results


def nis_band(n: int, dof: int = 6, p: float = 0.95) -> tuple[float, float]:
    """The central ``p`` interval of the mean of ``n`` chi-square(dof) draws (their sum is chi-square(n dof))."""
    lo, hi = chi2.ppf([(1 - p) / 2, (1 + p) / 2], n * dof)
    return float(lo / n), float(hi / n)


def _iqr(values: list[float]) -> str:
    a = np.asarray(values, dtype=float)
    return f"{np.median(a):.2f} [{np.percentile(a, 25):.2f}, {np.percentile(a, 75):.2f}]"


def recovery(pos: list[float], at: int) -> int | None:
    """Samples from the change at ``at`` until the error is back under twice its value just before."""
    before = pos[at - 1]
    for k in range(at, len(pos)):
        if pos[k] < 2 * before:
            return k - at
    return None


def summarise(s: Settings, results: list[dict[str, Any]]) -> dict[str, Any]:
    """The tables of the closing note, as plain data."""
    summary: dict[str, Any] = {"settings": s.__dict__, "stationary": {}, "changes": {}, "drift": {}}
    by: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for r in results:
        t = r["task"]
        by.setdefault((t["part"], t["estimator"], t["method"], t["kind"]), []).append(r)
    for (part, est, method, kind), runs in sorted(by.items()):
        if part == "stationary":
            row: dict[str, Any] = {}
            for k in CHECKPOINTS:
                if k > s.samples:
                    continue
                on_p = [r["pos"][k] for r in runs]
                on_o = [r["ori"][k] for r in runs]
                b_p = [r["batch"][str(k)][0] for r in runs]
                b_o = [r["batch"][str(k)][1] for r in runs]
                row[str(k)] = {
                    "online_pos": float(np.median(on_p)),
                    "online_ori": float(np.median(on_o)),
                    "batch_pos": float(np.median(b_p)),
                    "batch_ori": float(np.median(b_o)),
                    "ratio_pos": float(np.median(on_p) / np.median(b_p)),
                    "ratio_ori": float(np.median(on_o) / np.median(b_o)),
                    "online_pos_iqr": _iqr(on_p),
                    "online_ori_iqr": _iqr(on_o),
                }
            inside = []
            for r in runs:
                lo, hi = nis_band(max(1, r["n_nis"]))
                inside.append(lo <= r["mean_nis"] <= hi)
            samples = sum(len(r["pos"]) - 1 for r in runs)
            row["nis_inside_band"] = float(np.mean(inside))
            row["mean_nis_median"] = float(np.median([r["mean_nis"] for r in runs]))
            row["false_alarms_per_1000"] = 1000.0 * sum(len(r["changes"]) for r in runs) / samples
            row["reps"] = len(runs)
            summary["stationary"].setdefault(est, {})[method] = row
        elif part == "change":
            recs = [recovery(r["pos"], s.change_at) for r in runs]
            delays = []
            right = []
            for r in runs:
                after = [c for c in r["changes"] if c["detected_at"] + 1 >= s.change_at]
                if after:
                    delays.append(after[0]["detected_at"] + 1 - s.change_at)
                    right.append(r["changed_parameter"] in after[0]["params"])
            never = sum(v is None for v in recs)
            summary["changes"].setdefault(est, {})[kind] = {
                "recovery_median": float(np.median([v if v is not None else np.inf for v in recs])),
                "recovery_iqr": _iqr([v if v is not None else 10_000 for v in recs]),
                "never_recovered": never,
                "detected": len(delays),
                "delay_median": float(np.median(delays)) if delays else float("nan"),
                "right_parameter_reopened": float(np.mean(right)) if right else float("nan"),
                "reps": len(runs),
            }
        elif part == "drift":
            errs = [float(np.median(r["pos"][2 * s.drift_at :])) for r in runs]
            summary["drift"][est] = {"median_err_100_to_end": float(np.median(errs)), "iqr": _iqr(errs)}
    stat = summary["stationary"].get("smoother", {}).get("al")
    if stat is not None and summary["drift"]:
        ref = [float(np.median(r["pos"][2 * s.drift_at :])) for r in by.get(("stationary", "smoother", "al", ""), [])]
        summary["drift_reference_stationary_smoother_al"] = float(np.median(ref)) if ref else float("nan")
    return summary


def _table(columns: list[str], rows: list[list[str]]) -> list[str]:
    """A markdown table: header, separator, one line per row."""
    return ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)] + [
        "| " + " | ".join(row) + " |" for row in rows
    ]


def markdown(summary: dict[str, Any]) -> str:
    """The tables as markdown."""
    s = summary["settings"]
    lines = [
        f"# Online adaptation ({s['setting']} setting, {s['reps']} repetitions x {s['samples']} samples, "
        f"seed {s['seed']})",
        "",
    ]
    if s["setting"] == "graphical":
        lines += [
            "Each repetition renders its own worn arm (wear seed = seed + repetition, joint origins within "
            "+-2 mm / +-1 deg); the robot's nominal model is the unworn URDF.",
            "",
        ]
    stationary = summary["stationary"]
    if stationary:
        lines += ["## Stationary arm: online median error vs the batch MAP over the same accepted samples", ""]
        rows = [
            [
                est,
                method,
                str(k),
                c["online_pos_iqr"],
                f"{c['batch_pos']:.2f}",
                f"{c['ratio_pos']:.2f}",
                c["online_ori_iqr"],
                f"{c['batch_ori']:.2f}",
                f"{c['ratio_ori']:.2f}",
            ]
            for est, methods in stationary.items()
            for method, row in methods.items()
            for k in CHECKPOINTS
            if (c := row.get(str(k))) is not None
        ]
        lines += _table(
            [
                "estimator",
                "method",
                "k",
                "online pos mm [IQR]",
                "batch pos mm",
                "ratio",
                "online ori deg [IQR]",
                "batch ori deg",
                "ratio",
            ],
            rows,
        )
        rows = [
            [
                est,
                method,
                f"{row['mean_nis_median']:.2f}",
                f"{100 * row['nis_inside_band']:.0f} %",
                f"{row['false_alarms_per_1000']:.2f}",
            ]
            for est, methods in stationary.items()
            for method, row in methods.items()
        ]
        lines.append("")
        lines += _table(
            [
                "estimator",
                "method",
                "mean NIS (median of runs)",
                "runs inside the 95 % band",
                "false alarms per 1000 samples",
            ],
            rows,
        )
    if summary["changes"]:
        lines += ["", f"## Abrupt change at sample {s['change_at']} (AL)", ""]
        rows = [
            [
                est,
                kind,
                c["recovery_iqr"],
                f"{c['never_recovered']}/{c['reps']}",
                f"{c['detected']}/{c['reps']}",
                f"{c['delay_median']:.1f}",
                f"{c['right_parameter_reopened']:.2f}",
            ]
            for est, kinds in summary["changes"].items()
            for kind, c in kinds.items()
        ]
        lines += _table(
            [
                "estimator",
                "change",
                "samples to < 2x the error before [IQR]",
                "never",
                "detected",
                "delay (median)",
                "right parameter re-opened",
            ],
            rows,
        )
    if summary["drift"]:
        ref = summary.get("drift_reference_stationary_smoother_al", float("nan"))
        lines += [
            "",
            f"## Drift of every offset from sample {s['drift_at']} (AL): median error over samples "
            f"{2 * s['drift_at']}..{s['samples']}",
            "",
            f"Stationary reference (smoother, AL, same repetitions, same samples): {ref:.2f} mm",
            "",
        ]
        rows = [[est, d["iqr"], f"{d['median_err_100_to_end'] / ref:.2f}"] for est, d in summary["drift"].items()]
        lines += _table(["estimator", "median error mm [IQR]", "ratio to the stationary"], rows)
    return "\n".join(lines) + "\n"


def write(out: Path, summary: dict[str, Any], results: list[dict[str, Any]]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "adaptation.json", json.dumps({"summary": summary, "runs": results}) + "\n")
    write_text_atomic(out / "adaptation.md", markdown(summary))


def default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def settings_with(**kw: Any) -> Settings:
    return replace(Settings(), **kw)


# -- the sub-command ------------------------------------------------------------------------------------------
PARTS = ("stationary", "changes", "drift")


def add_parser(sub: Any) -> None:
    """Register ``bodyschema adaptation`` (as pip's and git's sub-commands register themselves)."""
    p = sub.add_parser("adaptation", help="online adaptation: online vs batch, changes, drift (issue 11's table)")
    p.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated, of {', '.join(PARTS)}")
    p.add_argument("--methods", default="random,al,ucsal,ccsal", help="stationary part: planner methods")
    p.add_argument("--estimators", default=",".join(ESTIMATOR_VARIANTS), help="of: " + ", ".join(ESTIMATOR_VARIANTS))
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--seed", type=int, default=5000, help="default 5000: not a seed of the tests")
    p.add_argument("--change-at", type=int, default=100)
    p.add_argument("--drift-at", type=int, default=50)
    p.add_argument("--setting", choices=("geometric", "graphical"), default="geometric")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--out", type=Path, default=Path("results/adaptation"))
    p.add_argument("--plots", type=Path, default=None, help="write the plots here (e.g. docs/adaptation)")


def _csv(text: str, allowed: tuple[str, ...] | list[str], what: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in items if t not in allowed]
    if not items or bad:
        from common.runtime import ConfigError

        raise ConfigError(f"--{what}: {', '.join(bad) or 'nothing given'} not among {', '.join(allowed)}")
    return items


def run(args: Any) -> int:
    """The sub-command: run the parts, print the tables, write the results (and the plots)."""
    import sys
    import time

    from bodyschema.experiment import Progress
    from common.runtime import ConfigError

    parts = _csv(args.parts, PARTS, "parts")
    methods = _csv(args.methods, ("random", "al", "ucsal", "ccsal"), "methods")
    estimators = _csv(args.estimators, list(ESTIMATOR_VARIANTS), "estimators")
    if args.reps < 1 or args.samples < 2:
        raise ConfigError("--reps must be >= 1 and --samples >= 2")
    if not 1 <= args.change_at <= args.samples or not 1 <= args.drift_at <= args.samples:
        raise ConfigError("--change-at and --drift-at must lie inside the run (1..--samples)")
    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers must be >= 1")
    s = Settings(args.reps, args.samples, args.seed, args.change_at, args.drift_at, args.setting)
    tasks = tasks_for(s, parts, methods, estimators)
    print(f"bodyschema adaptation: {len(tasks)} runs -> {args.out}", file=sys.stderr)
    t0 = time.perf_counter()
    results = run_all(s, tasks, args.workers or default_workers(), Progress(len(tasks)))
    summary = summarise(s, results)
    summary["wall_s"] = time.perf_counter() - t0
    write(args.out, summary, results)
    print(markdown(summary))
    if args.plots is not None:
        from bodyschema.adaptation_plots import plot_all

        plots = plot_all(results, summary, args.plots)
        for path in plots:
            print(f"plot: {path}")
        pictures = "".join(f"\n![{p.stem}]({p.name})\n" for p in plots)
        write_text_atomic(args.plots / "README.md", markdown(summary) + pictures)
    print(f"wall time {summary['wall_s']:.0f} s; results in {args.out}")
    return 0
