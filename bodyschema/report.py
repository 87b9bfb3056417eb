"""``bodyschema report RUN``: a run's summary in Markdown and PNG.

Errors before and after (online and refined) against the truth where it is known (a simulated run),
residuals per sample, rejected samples, the parameter table with standard deviations, identifiability of
the chosen poses, movement and wall time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common import dh, metrics, robots, run_start
from common.runfile import RunRecord
from common.runtime import write_text_atomic
from components.estimator.core import EKF, EKFConfig
from components.estimator.refine import RefineResult, identifiability, refine


@dataclass
class Analysis:
    refined: RefineResult
    errors: dict[str, tuple[float, float]]
    residuals: list[tuple[int, float, float, float, bool, str]]  # seq, pos mm, rot deg, nis, accepted, reason
    identifiability: Any
    movement_deg: float


def analyse(rec: RunRecord) -> Analysis:
    """Refine the run, and measure what the report shows."""
    model = rec.model
    settings = rec.settings
    config = EKFConfig(
        residual=settings.get("residual", "so3"),
        gate_probability=settings.get("gate_probability"),
    )
    ekf = EKF(model, rec.x, rec.P, config)
    result = refine(ekf, rec.x0, rec.p0, rec.accepted_samples(), config.gate_threshold)
    start = run_start.draw_start(model.name, int(settings.get("seed", 0)), int(settings.get("rep", 0)))
    truth = model  # a simulated run: the robot model is the truth
    errors = {
        name: metrics.pose_errors(truth, truth.x, x, start.q_test)
        for name, x in (("initial", rec.x0), ("online", result.x_online), ("refined", result.x_refined))
    }
    residuals = []
    for k, (s, ok, why) in enumerate(zip(rec.samples, rec.accepted, rec.reasons, strict=True), start=1):
        r, _h, cov = ekf.residual_and_jacobian(result.x_refined, s.q, s.obs)
        nis = float(r @ np.linalg.solve(cov, r))
        residuals.append(
            (k, float(np.linalg.norm(r[:3]) * 1e3), float(np.degrees(np.linalg.norm(r[3:6]))), nis, ok, why)
        )
    ident = identifiability(ekf, result.x_refined, rec.accepted_samples(), np.sqrt(np.diag(rec.p0)))
    traj = np.vstack([rec.q0, *[s.q for s in rec.samples]]) if rec.samples else rec.q0[None]
    movement = float(metrics.accumulated_movement_deg(traj)[-1])
    return Analysis(result, errors, residuals, ident, movement)


def markdown(rec: RunRecord, a: Analysis) -> str:
    s = rec.settings
    lines = [
        f"# bodyschema run {s.get('run_id', '?')}",
        "",
        f"robot `{rec.model.name}`, method `{s.get('method', '?')}`, seed {s.get('seed', '?')}, "
        f"{len(rec.samples)} samples ({sum(rec.accepted)} accepted), movement {a.movement_deg:.0f} deg, "
        f"wall {rec.wall_s:.1f} s",
        "",
        "## Error against the truth (mean over the test configurations)",
        "",
        "| estimate | position [mm] | orientation [deg] |",
        "|---|---|---|",
    ]
    for name, (p, o) in a.errors.items():
        lines.append(f"| {name} | {p:.3f} | {o:.3f} |")
    r = a.refined
    lines += [
        "",
        f"MAP cost on the run's residuals: online {r.cost_online:.1f}, refined {r.cost_refined:.1f} "
        f"({r.used} samples used{', gated ' + str(r.gated) if r.gated else ''}"
        f"{'' if r.improved else '; refinement did not improve, online estimate kept'}).",
        "",
        "## Identifiability of the chosen poses (parameters scaled by their prior std)",
        "",
        f"rank {a.identifiability.rank} of {rec.x.size}, condition number {a.identifiability.condition:.3g}, "
        f"O1 {a.identifiability.o1:.4g}, O3 {a.identifiability.o3:.4g}",
        "",
        "## Parameters (mm, deg; std from the refined covariance)",
        "",
        "| parameter | nominal | online | refined | std | truth |",
        "|---|---|---|---|---|---|",
    ]
    labels = dh.param_labels(rec.model.n_joints)
    tables = [robots.state_to_table(v).ravel() for v in (rec.x0, r.x_online, r.x_refined, rec.model.x)]
    std = robots.state_to_table(np.sqrt(np.maximum(np.diag(r.covariance), 0))).ravel()
    for i, name in enumerate(labels):
        lines.append(
            f"| {name} | {tables[0][i]:.3f} | {tables[1][i]:.3f} | {tables[2][i]:.3f} | {std[i]:.3f} | "
            f"{tables[3][i]:.3f} |"
        )
    lines += ["", "## Samples (residuals at the refined estimate)", "", "| # | pos [mm] | rot [deg] | NIS | status |"]
    lines.append("|---|---|---|---|---|")
    for k, p, o, nis, ok, why in a.residuals:
        lines.append(f"| {k} | {p:.2f} | {o:.2f} | {nis:.1f} | {'accepted' if ok else 'rejected: ' + why} |")
    rejected = [(k, why) for k, _, _, _, ok, why in a.residuals if not ok]
    lines += [
        "",
        f"Rejected samples: {len(rejected)}"
        + (": " + ", ".join(f"#{k} ({w})" for k, w in rejected) if rejected else ""),
    ]
    return "\n".join(lines) + "\n"


def plot(rec: RunRecord, a: Analysis, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    if rec.rows:
        it = [row["iteration"] for row in rec.rows]
        axes[0].plot(it, [row["pos_err_mm"] for row in rec.rows], label="position [mm]")
        axes[0].plot(it, [row["ori_err_deg"] for row in rec.rows], label="orientation [deg]")
        axes[0].axhline(a.errors["refined"][0], ls="--", color="C0", label="refined position")
        axes[0].axhline(a.errors["refined"][1], ls="--", color="C1", label="refined orientation")
        axes[0].set_yscale("log")
        axes[0].set_xlabel("Iteration")
        axes[0].legend()
        axes[0].set_title("Error against the truth")
    ks = [k for k, *_ in a.residuals]
    axes[1].bar(
        ks, [nis for _, _, _, nis, _, _ in a.residuals], color=["C0" if ok else "C3" for *_, ok, _ in a.residuals]
    )
    axes[1].set_xlabel("Sample")
    axes[1].set_ylabel("NIS at the refined estimate")
    axes[1].set_title("Residuals per sample (red: rejected)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(rec: RunRecord, out_dir: Path) -> tuple[str, Analysis]:
    a = analyse(rec)
    text = markdown(rec, a)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_dir / "report.md", text)
    plot(rec, a, out_dir / "report.png")
    return text, a
