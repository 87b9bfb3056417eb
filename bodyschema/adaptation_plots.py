"""Plots of ``bodyschema adaptation``: online vs batch on a stationary arm, and the error around changes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt
import numpy as np

from bodyschema.adaptation import CHECKPOINTS


def _runs(results: list[dict[str, Any]], **match: str) -> list[dict[str, Any]]:
    return [r for r in results if all(r["task"][k] == v for k, v in match.items())]


def _band(ax: Any, runs: list[dict[str, Any]], key: str, label: str) -> Any:
    a = np.array([r[key] for r in runs], dtype=float)
    x = np.arange(a.shape[1])
    (line,) = ax.plot(x, np.median(a, 0), label=label)
    ax.fill_between(x, np.percentile(a, 25, 0), np.percentile(a, 75, 0), color=line.get_color(), alpha=0.15)
    return line


def plot_stationary(results: list[dict[str, Any]], estimators: list[str], method: str, path: Path) -> None:
    """Median online error (IQR band) of each estimator, and the batch MAP's at the checkpoints."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, key, unit, col in zip(axes, ("pos", "ori"), ("mm", "deg"), (0, 1), strict=True):
        for est in estimators:
            runs = _runs(results, part="stationary", estimator=est, method=method)
            if not runs:
                continue
            line = _band(ax, runs, key, f"{est} online")
            ks = [k for k in CHECKPOINTS if str(k) in runs[0]["batch"]]
            ax.plot(
                ks,
                [np.median([r["batch"][str(k)][col] for r in runs]) for k in ks],
                "o--",
                color=line.get_color(),
                label=f"{est} batch MAP",
            )
        ax.set_yscale("log")
        ax.set_xlabel("Iteration")
        ax.set_ylabel(f"Median {'position' if key == 'pos' else 'orientation'} error [{unit}]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Stationary arm, {method.upper()}: online estimate vs the batch MAP over the same samples")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_changes(results: list[dict[str, Any]], kinds: list[str], estimators: list[str], at: int, path: Path) -> None:
    """Median position error around each change, with every detection of the first estimator marked."""
    fig, axes = plt.subplots(1, len(kinds), figsize=(5 * len(kinds), 4.2), squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=True):
        part = "drift" if kind == "drift" else "change"
        for i, est in enumerate(estimators):
            runs = _runs(results, part=part, estimator=est, kind=kind)
            if not runs:
                continue
            line = _band(ax, runs, "pos", est)
            if i == 0:
                detected = [c["detected_at"] + 1 for r in runs for c in r["changes"]]
                ax.plot(
                    detected,
                    np.full(len(detected), 0.12),
                    "|",
                    color=line.get_color(),
                    markersize=12,
                    label=f"{est}: detections",
                )
        ax.axvline(at, color="k", linestyle=":", label="change")
        ax.set_yscale("log")
        ax.set_ylim(0.1, None)
        ax.set_xlabel("Iteration")
        ax.set_ylabel("Median position error [mm]")
        ax.set_title(kind)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_all(results: list[dict[str, Any]], summary: dict[str, Any], out: Path) -> list[Path]:
    """Every plot the results allow; returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    s = summary["settings"]
    written = []
    estimators = sorted({r["task"]["estimator"] for r in results}, key=lambda e: (e != "smoother", e))
    methods = sorted({r["task"]["method"] for r in results if r["task"]["part"] == "stationary"})
    for method in methods:
        path = out / f"stationary_{method}.png"
        plot_stationary(results, estimators, method, path)
        written.append(path)
    kinds = [k for k in ("offset", "length", "tool") if _runs(results, part="change", kind=k)]
    if kinds:
        path = out / "changes.png"
        plot_changes(results, kinds, estimators, int(s["change_at"]), path)
        written.append(path)
    if _runs(results, part="drift"):
        path = out / "drift.png"
        plot_changes(results, ["drift"], estimators, int(s["drift_at"]), path)
        written.append(path)
    return written
