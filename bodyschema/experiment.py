"""The experiment protocol of Table 5.2: methods x parameter values x repetitions, in parallel.

A *variant* is one method with one parameter value (``ucsal`` with ``gamma=3e-05``, say). Every variant
runs the same repetitions (same seeds), so they are compared on the same robots and starts. Results go
to one CSV row per (variant, repetition, iteration), a JSON summary and the PNG plots of Figs. 5.1-5.6.
With a change of the arm (``--change``), repetition ``r`` uses change seed ``--change-seed + r`` (every
variant the same one); the summary records what each repetition's seed picked.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from bodyschema import visibility
from bodyschema.calibration import RunConfig, describe, run_change
from common.runtime import write_text_atomic
from components.planner.core import PlannerConfig

CSV_COLUMNS = (
    "method",
    "param",
    "rep",
    "iteration",
    "movement_deg",
    "pos_err_mm",
    "ori_err_deg",
    "discarded",
    "misses",
    "trace",
    "plan_ms",
    "update_ms",
    "iteration_ms",
    "evaluations",
    "nis",
    "rejected",
    "pos_refined_mm",
    "ori_refined_deg",
    "rank",
    "condition",
    "o1",
    "o3",
    "render_ms",
    "detect_ms",
    "p_seen",
    "miss_cause",
)
TEXT_COLUMNS = ("method", "param", "miss_cause")
# How long things took: the only columns that differ between two runs of the same experiment.
TIMING_COLUMNS = ("plan_ms", "update_ms", "iteration_ms", "render_ms", "detect_ms")


@dataclass(frozen=True)
class Variant:
    """One method with one parameter value; ``param`` labels it in the CSV (``gamma=1e-05``, ...)."""

    method: str
    param: str
    planner: PlannerConfig
    noise_use: str = "full"  # graphical setting, Table 5.3: full | naive-ekf | naive-al

    @property
    def label(self) -> str:
        return self.method if not self.param else f"{self.method} {self.param}"


def make_variants(
    methods: Sequence[str],
    base: PlannerConfig,
    gammas: Sequence[float] = (),
    deltas: Sequence[float] = (),
    evals: Sequence[int] = (),
    noise_ablation: bool = False,
) -> list[Variant]:
    """The variants of a run: each method at its default, plus the requested gamma / delta / budget sweeps.

    ``noise_ablation`` adds Table 5.3's Naive EKF and Naive AL (AL with the noise model left out of the
    filter and the planner, or out of the planner only).
    """
    out: list[Variant] = []
    for method in methods:
        cfg = replace(base, method=method)  # type: ignore[arg-type]
        if method == "ucsal":
            out.append(Variant(method, f"gamma={cfg.gamma:g}", cfg))
        elif method == "ccsal":
            out.append(Variant(method, f"delta={cfg.delta:g}", cfg))
        else:
            out.append(Variant(method, "", cfg))
    for g in gammas:
        out.append(Variant("ucsal", f"gamma={g:g}", replace(base, method="ucsal", gamma=g)))
    for d in deltas:
        out.append(Variant("ccsal", f"delta={d:g}", replace(base, method="ccsal", delta=d)))
    for e in evals:
        out.append(Variant("al", f"evals={e}", replace(base, method="al", max_evals=e)))
    if noise_ablation:
        for use in ("naive-ekf", "naive-al"):
            out.append(Variant("al", use, replace(base, method="al"), noise_use=use))
    unique: dict[str, Variant] = {}
    for v in out:
        unique.setdefault(v.label, v)
    return list(unique.values())


class Progress:
    """A one-line progress bar on stderr (silent when stderr is not a terminal, except at the end)."""

    def __init__(self, total: int, enabled: bool = True) -> None:
        self.total, self.done, self.start = total, 0, time.monotonic()
        self.enabled = enabled
        self.tty = sys.stderr.isatty()

    def step(self) -> None:
        self.done += 1
        if not self.enabled:
            return
        if self.tty or self.done == self.total or self.done % max(1, self.total // 10) == 0:
            elapsed = time.monotonic() - self.start
            eta = elapsed / self.done * (self.total - self.done)
            bar = "#" * int(30 * self.done / self.total)
            end = "\n" if (self.done == self.total or not self.tty) else "\r"
            print(
                f"  [{bar:<30}] {self.done}/{self.total} runs, {elapsed:.0f}s elapsed, ~{eta:.0f}s left",
                end=end,
                file=sys.stderr,
                flush=True,
            )


def run_experiment(
    config: RunConfig,
    variants: Sequence[Variant],
    repetitions: int,
    workers: int | None = None,
    progress: bool = True,
    refine: bool = False,
    executor: str = "local",
    address: str | None = None,
) -> list[dict[str, Any]]:
    """Run every variant for ``repetitions`` repetitions on ``executor`` (bodyschema.executors); returns the
    CSV rows, sorted (so the same whichever executor ran them and in whichever order they completed)."""
    from bodyschema import executors

    tasks = executors.longest_first([(config, v, rep, refine) for rep in range(repetitions) for v in variants])
    bar = Progress(len(tasks), progress)
    rows: list[dict[str, Any]] = []
    for variant, rep, run_rows in executors.results(executor, tasks, workers, address):
        for r in run_rows:
            rows.append({"method": variant.method, "param": variant.param, "rep": rep, **r})
        bar.step()
    rows.sort(key=lambda r: (r["method"], r["param"], r["rep"], r["iteration"]))
    return rows


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Write the rows with :data:`CSV_COLUMNS` (atomically: temp file, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)


def read_csv(path: Path) -> list[dict[str, Any]]:
    """Read a results CSV back with numbers as numbers."""
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = set(CSV_COLUMNS[:8]) - set(reader.fieldnames or [])
        if missing:
            raise ValueError(f"{path}: not a bodyschema results file (missing columns {sorted(missing)})")
        out = []
        for row in reader:
            conv: dict[str, Any] = dict(row)
            for key in CSV_COLUMNS[2:]:
                if key in row and row[key] != "" and key not in TEXT_COLUMNS:
                    conv[key] = float(row[key]) if key not in ("rep", "iteration") else int(row[key])
            out.append(conv)
    return out


def _label(r: dict[str, Any]) -> str:
    return str(r["method"]) if not r["param"] else f"{r['method']} {r['param']}"


def curves(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, np.ndarray]]:
    """Per variant label: arrays ``(reps, iterations+1)`` of movement, position and orientation error."""
    grouped: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for r in rows:
        label = _label(r)
        grouped.setdefault(label, {}).setdefault(int(r["rep"]), []).append(r)
    out: dict[str, dict[str, np.ndarray]] = {}
    for label, reps in grouped.items():
        length = min(len(v) for v in reps.values())
        ordered = [sorted(v, key=lambda r: r["iteration"])[:length] for _, v in sorted(reps.items())]
        out[label] = {
            key: np.array([[float(r[key]) for r in run] for run in ordered])
            for key in ("movement_deg", "pos_err_mm", "ori_err_deg", "discarded", "misses")
            if key in ordered[0][0] and ordered[0][0][key] not in (None, "")
        }
    return out


def _first_reach(err: np.ndarray, target: float) -> int | None:
    hits = np.flatnonzero(err <= target)
    return int(hits[0]) if hits.size else None


def _interp_movement(mov: np.ndarray, err: np.ndarray, target: float) -> float | None:
    """Accumulated movement at which the mean error curve first reaches ``target`` (linear interpolation)."""
    k = _first_reach(err, target)
    if k is None:
        return None
    if k == 0:
        return float(mov[0])
    frac = (err[k - 1] - target) / (err[k - 1] - err[k])
    return float(mov[k - 1] + frac * (mov[k] - mov[k - 1]))


def summarise(rows: Sequence[dict[str, Any]], checkpoints: Sequence[int] = (10, 20, 50)) -> dict[str, Any]:
    """Median and spread at the checkpoints per variant, plus the sample and movement comparisons of issue 2."""
    data = curves(rows)
    table: dict[str, Any] = {}
    for label, c in data.items():
        n_iter = c["pos_err_mm"].shape[1] - 1
        entry: dict[str, Any] = {"repetitions": int(c["pos_err_mm"].shape[0]), "iterations": n_iter}
        for k in [*checkpoints, n_iter]:
            if k > n_iter:
                continue
            pos, ori, mov = c["pos_err_mm"][:, k], c["ori_err_deg"][:, k], c["movement_deg"][:, k]
            entry[f"it{k}"] = {
                "pos_median_mm": float(np.median(pos)),
                "pos_iqr_mm": [float(np.percentile(pos, 25)), float(np.percentile(pos, 75))],
                "pos_mean_mm": float(pos.mean()),
                "pos_std_mm": float(pos.std()),
                "ori_median_deg": float(np.median(ori)),
                "ori_iqr_deg": [float(np.percentile(ori, 25)), float(np.percentile(ori, 75))],
                "ori_mean_deg": float(ori.mean()),
                "ori_std_deg": float(ori.std()),
                "movement_median_deg": float(np.median(mov)),
                "movement_mean_deg": float(mov.mean()),
            }
        finals = [r for r in rows if _label(r) == label and r.get("pos_refined_mm") not in (None, "")]
        if finals:
            entry["refined_final"] = {
                "runs": len(finals),
                "pos_online_median_mm": float(np.median([r["pos_err_mm"] for r in finals])),
                "pos_refined_median_mm": float(np.median([r["pos_refined_mm"] for r in finals])),
                "ori_online_median_deg": float(np.median([r["ori_err_deg"] for r in finals])),
                "ori_refined_median_deg": float(np.median([r["ori_refined_deg"] for r in finals])),
                "rank_min": int(min(r["rank"] for r in finals)),
                "condition_median": float(np.median([r["condition"] for r in finals])),
                "o1_median": float(np.median([r["o1"] for r in finals])),
                "o3_median": float(np.median([r["o3"] for r in finals])),
            }
        table[label] = entry
    comparisons: dict[str, Any] = {}
    ref_k = 50
    if "random" in data and "al" in data and data["random"]["pos_err_mm"].shape[1] > ref_k:
        r_pos = float(data["random"]["pos_err_mm"][:, ref_k].mean())
        r_ori = float(data["random"]["ori_err_deg"][:, ref_k].mean())
        al = data["al"]
        comparisons["al_samples_to_reach_random_50"] = {
            "random_50_pos_mm": r_pos,
            "random_50_ori_deg": r_ori,
            "al_samples_pos": _first_reach(al["pos_err_mm"].mean(0), r_pos),
            "al_samples_ori": _first_reach(al["ori_err_deg"].mean(0), r_ori),
        }
    if "al" in data and data["al"]["pos_err_mm"].shape[1] > ref_k:
        al = data["al"]
        a_pos, a_ori = float(al["pos_err_mm"][:, ref_k].mean()), float(al["ori_err_deg"][:, ref_k].mean())
        a_mov = float(al["movement_deg"][:, ref_k].mean())
        for label, c in data.items():
            if not label.startswith(("ucsal", "ccsal")):
                continue
            mov = c["movement_deg"].mean(0)
            mp_pos = _interp_movement(mov, c["pos_err_mm"].mean(0), a_pos)
            mp_ori = _interp_movement(mov, c["ori_err_deg"].mean(0), a_ori)
            both = None if mp_pos is None or mp_ori is None else max(mp_pos, mp_ori)
            comparisons[f"{label}_movement_to_reach_al_50"] = {
                "al_50_pos_mm": a_pos,
                "al_50_ori_deg": a_ori,
                "al_50_movement_deg": a_mov,
                "movement_pos_deg": mp_pos,
                "movement_ori_deg": mp_ori,
                "ratio_to_al": None if both is None else both / a_mov,
            }
    return {"variants": table, "comparisons": comparisons}


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as a Markdown table (median [IQR]) plus the comparisons."""
    lines = [
        "| variant | it | pos mm median [IQR] | ori deg median [IQR] | movement deg (median) |",
        "|---|---|---|---|---|",
    ]
    for label, entry in summary["variants"].items():
        for key, v in entry.items():
            if not key.startswith("it") or key == "iterations":
                continue
            lines.append(
                f"| {label} | {key[2:]} | {v['pos_median_mm']:.2f} [{v['pos_iqr_mm'][0]:.2f}, {v['pos_iqr_mm'][1]:.2f}]"
                f" | {v['ori_median_deg']:.2f} [{v['ori_iqr_deg'][0]:.2f}, {v['ori_iqr_deg'][1]:.2f}]"
                f" | {v['movement_median_deg']:.0f} |"
            )
    for label, entry in summary["variants"].items():
        if "refined_final" in entry:
            f = entry["refined_final"]
            lines.append(
                f"- {label}, final iteration, median of {f['runs']} runs: online {f['pos_online_median_mm']:.2f} mm / "
                f"{f['ori_online_median_deg']:.2f} deg, refined {f['pos_refined_median_mm']:.2f} mm / "
                f"{f['ori_refined_median_deg']:.2f} deg; poses: rank >= {f['rank_min']}, condition "
                f"{f['condition_median']:.3g}, O1 {f['o1_median']:.3g}, O3 {f['o3_median']:.3g}"
            )
    for name, c in summary["comparisons"].items():
        lines.append(f"- {name}: " + ", ".join(f"{k}={_fmt(v)}" for k, v in c.items()))
    return "\n".join(lines)


def visibility_summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Misses by cause, the visibility calibration, and the samples discarded per run, per variant."""
    labelled = [{**r, "label": _label(r)} for r in rows if int(r["iteration"]) >= 1]
    cal: dict[str, list[dict[str, float]]] = {}
    checks: dict[str, dict[str, float | None]] = {}
    discarded: dict[str, dict[str, Any]] = {}
    for label in sorted({r["label"] for r in labelled}):
        mine = [r for r in labelled if r["label"] == label]
        p = [float(r.get("p_seen", float("nan")) or float("nan")) for r in mine]
        cal[label] = visibility.calibration(p, [not r.get("miss_cause") for r in mine])
        checks[label] = visibility.calibration_check(p, [not r.get("miss_cause") for r in mine])
        last = max(int(r["iteration"]) for r in mine)
        ends = [r for r in mine if int(r["iteration"]) == last]
        d = np.array([float(r["discarded"]) for r in ends])
        m = np.array([float(r["misses"]) for r in ends])
        discarded[label] = {
            "samples": last,
            "discarded_median": float(np.median(d)),
            "discarded_iqr": [float(v) for v in np.percentile(d, [25, 75])],
            "misses_median": float(np.median(m)),
        }
    return {
        "causes": visibility.cause_table(labelled),
        "calibration": cal,
        "calibration_check": checks,
        "discarded": discarded,
    }


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def save_results(
    rows: Sequence[dict[str, Any]], out_dir: Path, config: RunConfig, variants: Sequence[Variant], plots: bool = True
) -> dict[str, Any]:
    """CSV, summary (JSON + Markdown), settings and plots under ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out_dir / "results.csv")
    summary = summarise(rows)
    summary["settings"] = {v.label: describe(config, v.planner) for v in variants}
    if config.change is not None:
        reps = sorted({int(r["rep"]) for r in rows})
        summary["change"] = {
            "per_repetition": "seed = change seed + repetition",
            "repetitions": {str(rep): (run_change(config, rep) or config.change).describe() for rep in reps},
        }
    text = format_summary(summary)
    if config.setting == "graphical":
        summary["visibility"] = visibility_summary(rows)
        vis = summary["visibility"]
        text += "\n\n" + visibility.format_tables(vis["causes"], vis["calibration"], vis["calibration_check"])
        text += "\n### Samples discarded per run (misses + refused), at the last iteration\n\n"
        text += "| variant | samples | discarded median [IQR] | misses median |\n|---|---|---|---|\n"
        for label, d in vis["discarded"].items():
            lo, hi = d["discarded_iqr"]
            text += f"| {label} | {d['samples']} | {d['discarded_median']:.1f} [{lo:.1f}, {hi:.1f}] "
            text += f"| {d['misses_median']:.1f} |\n"
    write_text_atomic(out_dir / "summary.json", json.dumps(summary, indent=2, default=str) + "\n")
    write_text_atomic(out_dir / "summary.md", text + "\n")
    if plots:
        from bodyschema import plots as plotting

        plotting.plot_all(rows, out_dir, config.setting, config.eyes)
        if config.setting == "graphical":
            plotting.plot_visibility(summary["visibility"]["calibration"], out_dir / "visibility.png")
    return summary
