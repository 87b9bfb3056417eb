"""Plots in the style of Figs. 5.1-5.14: mean error with an inter-quartile band, against iterations and
against accumulated joint movement, for the method comparison, the gamma and delta sweeps, the noise-model
ablation, and the discarded samples per method."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; no display on these machines
import matplotlib.pyplot as plt
import numpy as np

from bodyschema.experiment import curves

_ERRORS = (("pos_err_mm", "Mean position error [mm]"), ("ori_err_deg", "Mean orientation error [deg]"))


def plot_group(
    data: dict[str, dict[str, np.ndarray]], labels: Sequence[str], x_axis: str, title: str, path: Path
) -> None:
    """One figure, two panels (position, orientation): mean curve and +-1 std band for each label."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, (key, ylabel) in zip(axes, _ERRORS, strict=True):
        for label in labels:
            c = data[label]
            mean = c[key].mean(0)
            # The band is the inter-quartile range: +-1 std falls below zero on the log axis for skewed errors.
            low, high = np.percentile(c[key], 25, axis=0), np.percentile(c[key], 75, axis=0)
            x = np.arange(mean.size) if x_axis == "iteration" else c["movement_deg"].mean(0)
            (line,) = ax.plot(x, mean, label=label)
            ax.fill_between(x, low, high, color=line.get_color(), alpha=0.15)
        ax.set_yscale("log")
        ax.set_xlabel("Iteration" if x_axis == "iteration" else "Accumulated joint movement [deg]")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(f"{title}; mean, band: 25-75 %")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_all(
    rows: Sequence[dict[str, Any]], out_dir: Path, setting: str = "geometric", eyes: str = "right"
) -> list[Path]:
    """The comparison (Figs. 5.1-5.2) and sweep (5.3-5.6) figures that the rows allow (``setting``, ``eyes``:
    whose default gamma is UCSAL's in the methods figure)."""
    from components.planner.core import PlannerConfig, default_gamma

    data = curves(rows)
    labels = list(data)
    main = [lab for lab in labels if lab in ("random", "al")]
    defaults = {
        "ucsal": f"ucsal gamma={default_gamma(setting, eyes):g}",
        "ccsal": f"ccsal delta={PlannerConfig().delta:g}",
    }
    for prefix, default in defaults.items():
        first = default if default in labels else next((lab for lab in labels if lab.startswith(prefix)), None)
        if first:
            main.append(first)
    groups: dict[str, tuple[list[str], str]] = {
        "methods": (main, "Joint selection methods"),
        "gamma": ([lab for lab in labels if lab.startswith("ucsal")], "UCSAL: influence of gamma"),
        "delta": ([lab for lab in labels if lab.startswith("ccsal")], "CCSAL: influence of delta"),
        "evals": (
            [lab for lab in labels if lab == "al" or lab.startswith("al evals=")],
            "AL: evaluations per decision",
        ),
        "noise": (
            [lab for lab in ("al naive-ekf", "al naive-al", "al") if lab in labels],
            "Noise model (Table 5.3): Naive EKF, Naive AL, AL",
        ),
    }
    written: list[Path] = []
    for name, (group, title) in groups.items():
        if not group or (name != "methods" and len(group) < 2):
            continue
        for x_axis in ("iteration", "movement"):
            path = out_dir / f"{name}_vs_{x_axis}.png"
            plot_group(data, group, x_axis, f"{title} (vs {x_axis})", path)
            written.append(path)
    if any(float(np.max(c.get("misses", np.zeros(1)))) > 0 for c in data.values()):
        path = out_dir / "discarded.png"
        plot_discarded(data, [lab for lab in labels if "misses" in data[lab]], path)
        written.append(path)
    return written


def plot_discarded(data: dict[str, dict[str, np.ndarray]], labels: Sequence[str], path: Path) -> None:
    """Fig. 5.14: mean (+-1 std) samples discarded per run, split into misses and refused updates."""
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(labels)), 4))
    misses = np.array([data[lab]["misses"][:, -1].mean() for lab in labels])
    total = np.array([data[lab]["discarded"][:, -1].mean() for lab in labels])
    std = np.array([data[lab]["discarded"][:, -1].std() for lab in labels])
    x = np.arange(len(labels))
    ax.bar(x, misses, label="misses (no marker found)")
    ax.bar(x, total - misses, bottom=misses, label="refused by the gate")
    ax.errorbar(x, total, yerr=std, fmt="none", ecolor="k", capsize=3)
    ax.set_xticks(x, labels, rotation=30, ha="right")
    ax.set_ylabel("Discarded samples per run")
    ax.legend()
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_visibility(cal: dict[str, list[dict[str, float]]], path: Path, min_attempts: int = 30) -> None:
    """The planner's visibility calibration: predicted against found, per variant and bin of the prediction
    (bins with at least ``min_attempts`` attempts filled, the others hollow), the diagonal and +-0.1 around it."""
    fig, ax = plt.subplots(figsize=(5.5, 5))
    grid = np.linspace(0.0, 1.0, 2)
    ax.fill_between(grid, grid - 0.1, grid + 0.1, color="0.9", label="within 0.1")
    ax.plot(grid, grid, color="0.5", lw=0.8)
    for j, (label, bins) in enumerate(sorted(cal.items())):
        color = f"C{j % 10}"
        p = np.array([b["predicted"] for b in bins])
        o = np.array([b["observed"] for b in bins])
        n = np.array([b["n"] for b in bins])
        many = n >= min_attempts
        ax.plot(p, o, color=color, lw=0.8, alpha=0.6)
        ax.scatter(p[many], o[many], s=np.minimum(12 + 0.1 * n[many], 120), color=color, label=label)
        ax.scatter(p[~many], o[~many], s=12, facecolors="none", edgecolors=color)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("Predicted probability that a marker is found")
    ax.set_ylabel("Observed rate")
    ax.set_title(f"Visibility of the chosen poses (filled: >= {min_attempts} attempts)")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
