"""Plots in the style of Figs. 5.1-5.6: mean error with a standard-deviation band, against iterations and
against accumulated joint movement, for the method comparison and the gamma and delta sweeps."""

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
            mean, std = c[key].mean(0), c[key].std(0)
            x = np.arange(mean.size) if x_axis == "iteration" else c["movement_deg"].mean(0)
            (line,) = ax.plot(x, mean, label=label)
            ax.fill_between(x, np.maximum(mean - std, 1e-3), mean + std, color=line.get_color(), alpha=0.15)
        ax.set_yscale("log")
        ax.set_xlabel("Iteration" if x_axis == "iteration" else "Accumulated joint movement [deg]")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_all(rows: Sequence[dict[str, Any]], out_dir: Path) -> list[Path]:
    """The comparison (Figs. 5.1-5.2) and sweep (5.3-5.6) figures that the rows allow."""
    data = curves(rows)
    labels = list(data)
    main = [lab for lab in labels if lab in ("random", "al")]
    for prefix in ("ucsal", "ccsal"):
        first = next((lab for lab in labels if lab.startswith(prefix)), None)
        if first:
            main.append(first)
    groups = {
        "methods": (main, "Joint selection methods"),
        "gamma": ([lab for lab in labels if lab.startswith("ucsal")], "UCSAL: influence of gamma"),
        "delta": ([lab for lab in labels if lab.startswith("ccsal")], "CCSAL: influence of delta"),
        "evals": ([lab for lab in labels if lab.startswith("al")], "AL: evaluations per decision"),
    }
    written: list[Path] = []
    for name, (group, title) in groups.items():
        if not group or (name != "methods" and len(group) < 2):
            continue
        for x_axis in ("iteration", "movement"):
            path = out_dir / f"{name}_vs_{x_axis}.png"
            plot_group(data, group, x_axis, f"{title} (vs {x_axis})", path)
            written.append(path)
    return written
