"""``bodyschema report RUN``: a run's summary in Markdown and PNG.

Errors before and after (online and refined) against the truth where it is known (a simulated run),
residuals per sample, the samples by status, the changes the estimator detected, the parameter table with
standard deviations, identifiability of the chosen poses, movement and wall time.

The truth is the arm as it is at the run's last sample: the robot model of the run, worn where the
settings carry a wear seed of the graphical setting, changed where they carry a change
(:func:`common.changes.changed_model`); the error of the initial estimate is against the arm at sample 0.
The report says which truth it measured against, and what it had to assume where the run file does not
say (an estimator checkpoint knows neither the wear nor the change: the simulator applies them; for a
checkpoint of `bodyschema up`, the report takes both from up's summary beside the state folder).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common import metrics, robots
from common.changes import Change, change_from_description, changed_model
from common.observation import Status
from common.runfile import RunRecord
from common.runtime import write_text_atomic
from common.truth import Wear, draw_truth
from components.estimator import detector
from components.estimator.core import EKF, EKFConfig
from components.estimator.refine import HeldOut, RefineResult, held_out, identifiability, refine

# The statuses a sample can end with, in the order the report counts them, and how it names them.
STATUS_NAMES: dict[Status, str] = {
    Status.ACCEPTED: "accepted",
    Status.GATED: "gated",
    Status.REFUSED: "refused after re-anchoring or a change",
    Status.INVALID: "invalid",
    Status.MISS: "miss",
}
RECOVERY_FACTOR = 2.0  # "recovered": the position error back under this times its value before the change
HELD_OUT_FOLDS = 5  # the held-out check: every fifth sample left out in turn
HELD_OUT_MIN = 10  # fewer accepted samples than this: no held-out check


@dataclass
class Truth:
    """What the errors are measured against: the arm at sample 0 and at the last sample, and in words."""

    start: robots.RobotModel
    end: robots.RobotModel
    label: str
    change: Change | None = None
    n_samples: int = 0
    notes: list[str] = field(default_factory=list)  # what the run file did not say, and what was assumed
    known: bool = True  # False for recorded data (calibrate --dataset): no errors against a truth


@dataclass
class Detection:
    """A change the estimator detected; samples 1-based (as on the wire), ``None`` where not recorded."""

    detected: int  # the sample that made the detector fire
    onset: int | None  # the first sample the change is thought to explain
    group: str  # the re-opened group's name as the estimator gives it (links numbered from 1)
    params: tuple[int, ...] | None  # the re-opened parameters (indices into the DH state)
    drift: bool | None
    source: str = "estimator"  # "estimator" (its recorded changes) or "rows" (the per-iteration rows' events)

    def delay(self, change: Change | None) -> int | None:
        """Samples from the change's first sample to the one that detected it (negative: before it)."""
        return None if change is None else self.detected - change.at

    def includes_moved(self, change: Change | None) -> bool | None:
        """Whether the re-opened parameters include the one the change moved (None: drift, or not known)."""
        if change is None or change.parameter is None or self.params is None:
            return None
        return change.parameter in self.params


@dataclass
class Recovery:
    """The position error around the run's change, from the per-iteration rows (samples 1-based)."""

    before: float  # after sample ``at - 1``: the last estimate of the arm before the change
    peak: float
    peak_sample: int
    back_sample: int | None  # the first sample from the peak on with the error under RECOVERY_FACTOR x before
    relapse_sample: int | None  # a later sample with the error over it again
    at: int

    @property
    def samples(self) -> int | None:
        """Samples taken with the changed arm until the error was back under (sample ``at`` counts as 1)."""
        return None if self.back_sample is None else self.back_sample - self.at + 1

    @property
    def exceeded(self) -> bool:
        return self.peak >= RECOVERY_FACTOR * self.before


@dataclass
class Analysis:
    refined: RefineResult
    errors: dict[str, tuple[float, float]]
    residuals: list[tuple[int, float, float, float, bool, str]]  # seq, pos mm, rot deg, nis, accepted, reason
    identifiability: Any
    movement_deg: float
    truth: Truth | None = None
    detections: list[Detection] = field(default_factory=list)
    status_counts: dict[Status, int] = field(default_factory=dict)
    recovery: Recovery | None = None
    refine_from: int = 0  # 0-based index of the first sample of the refinement's last stage (see refine_staged)
    held_out: HeldOut | None = None  # k-fold: what a user without the truth can read


def run_truth(rec: RunRecord) -> Truth:
    """The arm the run's errors are measured against (see the module's docstring)."""
    settings = rec.settings
    model = rec.model
    n = len(rec.samples)
    notes: list[str] = []
    truth = model
    label = f"nominal `{model.name}` model"
    setting = settings.get("setting")
    if setting == "dataset":
        where = settings.get("dataset", "?")
        return Truth(model, model, f"not known (recorded data, `{where}`)", None, n, [], known=False)
    # Run files record the wear as {"seed", "mm", "deg"} (or null: unworn); older ones a bare wear seed.
    wear_data = settings.get("wear")
    if wear_data is None and settings.get("wear_seed") is not None:
        wear_data = {"seed": settings["wear_seed"]}
    try:
        wear = Wear.from_description(wear_data)
    except ValueError as exc:
        raise ValueError(f"the run file's wear: {exc}") from None
    if wear is not None and setting in (None, "graphical"):
        from components.simulator.arm_scene import rendered_truth

        robot = str(settings.get("robot", "urdf"))
        # The iCub's models (and run files older than the described arms) render the iCub's URDF arm.
        truth = rendered_truth("urdf" if robot in robots.MODELS else robot, wear)
        label = f"worn `{model.name}` arm (wear seed {wear.seed}, {wear.mm:g} mm / {wear.deg:g} deg)"
        if truth.camera:  # an arm with a camera beside it: the errors are of the hand as that camera shows it
            label += f", its camera up to {wear.camera_mm:g} mm / {wear.camera_deg:g} deg off its description"
        if setting is None:
            notes.append("the run file does not record its setting; the wear is taken as the graphical one")
    elif wear is not None:
        notes.append(f"wear seed {wear.seed} ignored: the {setting} setting does not render a worn arm")
    elif (
        "wear" not in settings
        and "wear_seed" not in settings
        and model.name == "urdf"
        and setting in (None, "graphical")
    ):
        notes.append(
            "the run file does not record its wear: if the arm was rendered worn, these errors are against the "
            "unworn model, not the arm that was observed"
        )
    elif model.name == "urdf" and setting == "graphical":
        label += " (unworn: nominal = truth)"
    if "change" in settings:
        change = change_from_description(settings["change"])
    else:
        change = None
        notes.append(
            "the run file does not record whether the arm changed (an estimator checkpoint does not know of the "
            "simulator's change): the errors are against the unchanged arm"
        )
    if change is not None:
        d = change.describe()
        what = f"{d['parameter']} {d['magnitude']:+g} {d['unit']}"
        label += f", changed: {change.kind} ({what}) at sample {change.at}"
        if change.at > n:
            label += f", not reached by the run's {n} samples"
    return Truth(changed_model(truth, change, 0), changed_model(truth, change, n), label, change, n, notes)


def detections(rec: RunRecord) -> list[Detection]:
    """The estimator's detected changes; from the rows' events where the run file has no recorded changes."""
    if rec.changes:
        return [
            Detection(
                int(c["detected_at"]) + 1,
                int(c["onset"]) + 1,
                str(c["group"]),
                tuple(int(p) for p in c["params"]),
                bool(c.get("drift", False)),
            )
            for c in rec.changes
        ]
    groups = dict(detector.parameter_groups(rec.model.n_joints, rec.model.kinds, rec.model.camera))
    out = []
    for row in rec.rows:
        if row.get("event") != "change":
            continue
        group = str(row.get("reopened", ""))
        names = group.split(" + ")
        params: tuple[int, ...] | None = None
        if group == "drift":
            params = tuple(range(rec.x.size))
        elif all(name in groups for name in names):
            params = tuple(sorted({p for name in names for p in groups[name]}))
        out.append(Detection(int(row["iteration"]), None, group, params, True if group == "drift" else None, "rows"))
    return out


def recovery(rows: list[dict[str, Any]], change: Change | None) -> Recovery | None:
    """The position error just before the change, its peak after, and when it was back under 2x its value."""
    if change is None or not rows:
        return None
    err = {int(r["iteration"]): float(r["pos_err_mm"]) for r in rows if "pos_err_mm" in r}
    after = sorted(k for k in err if k >= change.at)
    if change.at - 1 not in err or not after:
        return None
    before = err[change.at - 1]
    peak_sample = max(after, key=lambda k: err[k])
    limit = RECOVERY_FACTOR * before
    back = next((k for k in after if k >= peak_sample and err[k] < limit), None)
    relapse = None if back is None else next((k for k in after if k > back and err[k] >= limit), None)
    return Recovery(before, err[peak_sample], peak_sample, back, relapse, change.at)


def refine_staged(ekf: EKF, rec: RunRecord, found: list[Detection], gate: float | None) -> tuple[RefineResult, int]:
    """The batch refinement of a run, in stages at the detected changes; and where its last stage begins.

    Samples before a change's onset are of an arm that no longer is: one batch solution over all of them
    would fit neither arm (a tool moved 20 mm leaves it ~10 mm off both). As the estimator does, each stage
    refines its samples against the prior the earlier stages leave, with the re-opened parameters back at
    their initial prior (all of them where the run file does not say which); a change whose onset is not
    recorded (found in the rows) begins at the sample that detected it. The last stage's result is the
    run's refined estimate, measured against the arm at the end. Without detections it is one stage.
    """
    cuts: list[tuple[int, set[int]]] = []
    for det in found:
        cut = (det.onset if det.onset is not None else det.detected) - 1
        params = set(det.params) if det.params is not None else set(range(rec.x.size))
        if cuts and cut <= cuts[-1][0]:
            cuts[-1][1].update(params)
        elif cut > 0:
            cuts.append((cut, params))
    edges = [0, *(cut for cut, _ in cuts), len(rec.samples)]
    prior_x, prior_p = rec.x0, rec.p0
    result: RefineResult | None = None
    for i in range(len(edges) - 1):
        lo, hi = edges[i], edges[i + 1]
        stage = [s for j, (s, ok) in enumerate(zip(rec.samples, rec.accepted, strict=True)) if ok and lo <= j < hi]
        result = refine(ekf, prior_x, prior_p, stage, gate)
        if i < len(cuts):
            reopened = sorted(cuts[i][1])
            prior_x, prior_p = result.x_refined, result.covariance.copy()
            prior_p[reopened, :] = 0.0
            prior_p[:, reopened] = 0.0
            prior_p[np.ix_(reopened, reopened)] = rec.p0[np.ix_(reopened, reopened)]
    assert result is not None
    return result, edges[-2]


def analyse(rec: RunRecord) -> Analysis:
    """Refine the run, and measure what the report shows."""
    model = rec.model
    settings = rec.settings
    config = EKFConfig(
        residual=settings.get("residual", "so3"),
        gate_probability=settings.get("gate_probability"),
    )
    ekf = EKF(model, rec.x, rec.P, config)
    found = detections(rec)
    result, refine_from = refine_staged(ekf, rec, found, config.gate_threshold)
    q_test = draw_truth(
        model.name, int(settings.get("seed", 0)), int(settings.get("rep", 0)), n_test=int(settings.get("n_test", 300))
    ).q_test
    truth = run_truth(rec)
    errors = {
        name: metrics.pose_errors(arm, arm.x, x, q_test)
        for name, arm, x in (
            ("initial", truth.start, rec.x0),
            ("online", truth.end, result.x_online),
            ("refined", truth.end, result.x_refined),
        )
        if truth.known
    }
    residuals = []
    for k, (s, ok, why) in enumerate(zip(rec.samples, rec.accepted, rec.reasons, strict=True), start=1):
        r, _h, cov = ekf.residual_and_jacobian(result.x_refined, s.q, s.obs)
        nis = float(r @ np.linalg.solve(cov, r))
        residuals.append(
            (k, float(np.linalg.norm(r[:3]) * 1e3), float(np.degrees(np.linalg.norm(r[3:6]))), nis, ok, why)
        )
    used = rec.accepted_samples()
    ident = identifiability(ekf, result.x_refined, used, np.sqrt(np.diag(rec.p0)))
    held = None
    # Across a detected change no one batch fits both arms; the 7-D thesis residual is no pose error in
    # mm and deg. Each fold's Levenberg-Marquardt starts from the run's online estimate and converges to the
    # fold's own optimum (the start picks the basin, not the answer).
    if refine_from == 0 and len(used) >= HELD_OUT_MIN and config.residual == "so3":
        held = held_out(ekf, rec.x0, rec.p0, used, HELD_OUT_FOLDS, config.gate_threshold)
    traj = np.vstack([rec.q0, *[s.q for s in rec.samples]]) if rec.samples else rec.q0[None]
    movement = float(metrics.accumulated_movement_deg(traj)[-1])
    counted = Counter(rec.statuses)
    counts = {status: counted.get(status, 0) for status in STATUS_NAMES}
    return Analysis(
        result,
        errors,
        residuals,
        ident,
        movement,
        truth,
        found,
        counts,
        recovery(rec.rows, truth.change),
        refine_from,
        held,
    )


def _param_names(params: tuple[int, ...] | None, labels: list[str]) -> str:
    if params is None:
        return "?"
    if len(params) == len(labels):
        return "every parameter"
    return ", ".join(labels[p] for p in params)


def _status_text(status: Status, reason: str) -> str:
    if status is Status.ACCEPTED:
        return "accepted"
    return reason if reason.startswith(status.value) else f"{status.value}: {reason}"


def _detection_lines(found: list[Detection], change: Change | None, labels: list[str]) -> list[str]:
    lines: list[str] = []
    header = "| detected at sample | onset sample | re-opened | parameters | drift |"
    rule = "|---|---|---|---|---|"
    if change is not None:
        header += " delay [samples] | moved parameter re-opened |"
        rule += "---|---|"
    lines += [header, rule]
    moved = None if change is None or change.parameter is None else labels[change.parameter]
    for det in found:
        drift = "?" if det.drift is None else ("yes" if det.drift else "no")
        onset = "?" if det.onset is None else str(det.onset)
        line = f"| {det.detected} | {onset} | {det.group} | {_param_names(det.params, labels)} | {drift} |"
        if change is not None:
            delay = det.delay(change)
            assert delay is not None
            inc = det.includes_moved(change)
            moved_text = (
                "n/a (drift: every offset)"
                if change.parameter is None
                else ("?" if inc is None else f"{'yes' if inc else 'no'} ({moved})")
            )
            line += f" {delay if delay >= 0 else f'{delay} (before the change)'} | {moved_text} |"
        lines.append(line)
    if found[0].source == "rows":
        lines += [
            "",
            "(From the per-iteration rows: the run file does not record the estimator's changes, so their onsets "
            "are not known; the parameters are those of the re-opened groups' names.)",
        ]
    if change is not None:
        first = next((det for det in found if det.detected >= change.at), None)
        lines.append("")
        if first is None:
            lines.append(f"No detection at or after the change's sample {change.at}.")
        else:
            inc = first.includes_moved(change)
            if change.parameter is None:
                which = "a drift moves every offset"
            elif inc is None:
                which = "which parameters were re-opened is not known"
            else:
                which = f"the re-opened parameters {'include' if inc else 'do not include'} {moved}, the one it moved"
            lines.append(
                f"The change at sample {change.at} was detected at sample {first.detected}, "
                f"{first.detected - change.at} samples later; {which}."
            )
        early = [det.detected for det in found if det.detected < change.at]
        if early:
            lines.append(f"Detections before the change (false alarms): samples {', '.join(map(str, early))}.")
    return lines


def _change_lines(rec: RunRecord, a: Analysis) -> list[str]:
    truth = a.truth
    change = None if truth is None else truth.change
    labels = rec.model.labels()  # a Hayati link's beta by its name, a camera's error after the links
    lines = ["", "## Changes", ""]
    if change is not None:
        d = change.describe()
        lines.append(
            f"The true arm changed: {change.kind}, {d['parameter']} {d['magnitude']:+g} {d['unit']} from sample "
            f"{change.at} (seed {change.seed})."
        )
        lines.append("")
    found = a.detections
    if found:
        lines += _detection_lines(found, change, labels)
    else:
        if rec.rows and not rec.changes and not any("event" in row for row in rec.rows):
            lines.append("The run file records no detected changes (its rows have no event column).")
        else:
            lines.append("The estimator detected no change.")
        if change is not None and change.at <= len(rec.samples):
            lines += ["", f"The change at sample {change.at} was **not detected**."]
    rv = a.recovery
    if rv is not None:
        lines.append("")
        text = (
            f"Position error just before the change (after sample {rv.at - 1}): {rv.before:.3f} mm; peak after it "
            f"{rv.peak:.3f} mm at sample {rv.peak_sample}; "
        )
        if not rv.exceeded:
            text += f"it never reached {RECOVERY_FACTOR:g}x its value before the change."
        elif rv.back_sample is None:
            text += f"not back under {RECOVERY_FACTOR:g}x ({RECOVERY_FACTOR * rv.before:.3f} mm) by the end of the run."
        else:
            text += (
                f"back under {RECOVERY_FACTOR:g}x ({RECOVERY_FACTOR * rv.before:.3f} mm) at sample {rv.back_sample}: "
                f"{rv.samples} samples with the changed arm (samples {rv.at} to {rv.back_sample})"
                + (f" (over it again at sample {rv.relapse_sample})" if rv.relapse_sample is not None else "")
                + "."
            )
        lines.append(text)
    return lines


def _held_out_lines(a: Analysis) -> list[str]:
    h = a.held_out
    if h is None:
        return []
    fit = [(p, o) for (_k, p, o, _n, ok, _w) in a.residuals if ok]
    refined = a.errors.get("refined", (float("nan"), float("nan")))
    return [
        "",
        f"## Held-out check ({h.folds}-fold: each accepted sample predicted by the MAP fitted without it)",
        "",
        "What a robot without a simulator can read: the residual of poses the fit did not use. Less the noise "
        "the observations declare, it estimates the model's own error at unseen poses (an RMS over the run's "
        "poses; the truth error is a mean over the test poses, known in simulation only).",
        "",
        "| figure | position [mm] | orientation [deg] |",
        "|---|---|---|",
        f"| held-out residual, median | {np.median(h.pos_mm):.3f} | {np.median(h.ori_deg):.3f} |",
        f"| in-fit residual, median | {np.median([p for p, _ in fit]):.3f} | {np.median([o for _, o in fit]):.3f} |",
        f"| model error at unseen poses (held-out RMS less the declared noise) | {h.pose_error_mm:.3f} | "
        f"{h.pose_error_deg:.3f} |",
        f"| ... its 95 % interval | {h.pose_error_lower_mm:.3f}-{h.pose_error_upper_mm:.3f} | "
        f"{h.pose_error_lower_deg:.3f}-{h.pose_error_upper_deg:.3f} |",
        f"| truth error of the refined estimate (simulation only) | {refined[0]:.3f} | {refined[1]:.3f} |",
        "",
        f"Held-out NIS: mean {np.mean(h.nis):.2f}, median {np.median(h.nis):.2f} (chi-square(6): 6 and 5.35 when "
        "the model and the declared noise are right).",
        *_resolution_line(h),
    ]


def _resolution_line(h: Any) -> list[str]:
    """What the interval says: where it reaches 0 the held-out residuals show no model error the noise does
    not explain, whatever the estimate reads."""
    unresolved = [name for name, ok in zip(("position", "orientation"), h.resolved, strict=True) if not ok]
    if not unresolved:
        return ["The held-out residuals show a model error beyond the declared noise in both."]
    return [
        f"In {' and '.join(unresolved)} the interval reaches 0: no model error is resolved beyond the declared "
        "noise (the estimate is then no measurement of it)."
    ]


def markdown(rec: RunRecord, a: Analysis) -> str:
    s = rec.settings
    truth = a.truth if a.truth is not None else run_truth(rec)
    counts = a.status_counts or {st: 0 for st in STATUS_NAMES}
    n = len(rec.samples)
    lines = [
        f"# bodyschema run {s.get('run_id', '?')}",
        "",
        f"robot `{rec.model.name}`, method `{s.get('method', '?')}`, seed {s.get('seed', '?')}, "
        f"{n} samples ({counts.get(Status.ACCEPTED, 0)} accepted), movement {a.movement_deg:.0f} deg, "
        f"wall {rec.wall_s:.1f} s",
        "",
        "## Samples by status",
        "",
        "| status | samples |",
        "|---|---|",
        *[f"| {name} | {counts.get(st, 0)} |" for st, name in STATUS_NAMES.items()],
        "",
        "## Error against the truth (mean over the test configurations)",
        "",
    ]
    if not truth.known:
        lines += [f"Truth: {truth.label}. The held-out check below is this run's measure of accuracy."]
    else:
        lines += [
            f"Truth: the arm at sample {n}: {truth.label}. The initial estimate is measured against the arm at "
            "sample 0" + (", before the change." if truth.change is not None and truth.change.at <= n else "."),
            *[f"Note: {note}." for note in truth.notes],
            "",
            "| estimate | position [mm] | orientation [deg] | against |",
            "|---|---|---|---|",
        ]
    for name, (p, o) in a.errors.items():
        lines.append(f"| {name} | {p:.3f} | {o:.3f} | the arm at sample {0 if name == 'initial' else n} |")
    r = a.refined
    window = ""
    if a.refine_from > 0:
        window = (
            f"; refined in stages at the detected changes, the last from sample {a.refine_from + 1} on, against "
            "the prior the earlier samples leave with the re-opened parameters back at their initial prior"
        )
        if any(det.drift for det in a.detections):
            window += "; a drift: the arm kept changing, which no batch solution for one arm follows"
    lines += [
        "",
        f"MAP cost on the run's residuals: online {r.cost_online:.1f}, refined {r.cost_refined:.1f} "
        f"({r.used} samples used{', gated ' + str(len(r.gated)) if r.gated else ''}{window}"
        f"{'' if r.improved else '; refinement did not improve, online estimate kept'}).",
        *_change_lines(rec, a),
        *_held_out_lines(a),
        "",
        "## Identifiability of the chosen poses (parameters scaled by their prior std)",
        "",
        f"rank {a.identifiability.rank} of {rec.x.size}, condition number {a.identifiability.condition:.3g}, "
        f"O1 {a.identifiability.o1:.4g}, O3 {a.identifiability.o3:.4g}",
        "",
        "## Parameters (mm, deg; std from the refined covariance)",
        "",
    ]
    changed = not np.array_equal(truth.start.x, truth.end.x)
    head = "| parameter | nominal | online | refined | std | truth |" + (" truth at sample 0 |" if changed else "")
    lines += [head, "|---|---|---|---|---|---|" + ("---|" if changed else "")]
    labels = rec.model.labels()
    values = [rec.x0, r.x_online, r.x_refined, truth.end.x, truth.start.x]
    tables = [rec.model.display(v) for v in values]
    std = rec.model.display(np.sqrt(np.maximum(np.diag(r.covariance), 0)))
    for i, name in enumerate(labels):
        lines.append(
            f"| {name} | {tables[0][i]:.3f} | {tables[1][i]:.3f} | {tables[2][i]:.3f} | {std[i]:.3f} | "
            + (f"{tables[3][i]:.3f} |" if truth.known else "? |")
            + (f" {tables[4][i]:.3f} |" if changed else "")
        )
    lines += ["", "## Samples (residuals at the refined estimate)", "", "| # | pos [mm] | rot [deg] | NIS | status |"]
    lines.append("|---|---|---|---|---|")
    statuses = rec.statuses
    for (k, p, o, nis, _ok, why), st in zip(a.residuals, statuses, strict=True):
        before = " (before the last detected change)" if k - 1 < a.refine_from and st is Status.ACCEPTED else ""
        lines.append(f"| {k} | {p:.2f} | {o:.2f} | {nis:.1f} | {_status_text(st, why)}{before} |")
    rejected = [(k, why) for (k, _, _, _, ok, why) in a.residuals if not ok]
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
    change = None if a.truth is None else a.truth.change
    if rec.rows and a.errors:
        it = [row["iteration"] for row in rec.rows]
        axes[0].plot(it, [row["pos_err_mm"] for row in rec.rows], label="position [mm]")
        axes[0].plot(it, [row["ori_err_deg"] for row in rec.rows], label="orientation [deg]")
        axes[0].axhline(a.errors["refined"][0], ls="--", color="C0", label="refined position")
        axes[0].axhline(a.errors["refined"][1], ls="--", color="C1", label="refined orientation")
        if change is not None:
            axes[0].axvline(change.at, color="k", ls=":", label=f"{change.kind} change")
        for j, det in enumerate(a.detections):
            axes[0].axvline(det.detected, color="C3", ls="-.", lw=0.8, label="detected" if j == 0 else None)
        axes[0].set_yscale("log")
        axes[0].set_xlabel("Iteration")
        axes[0].legend()
        axes[0].set_title("Error against the truth (the arm at each sample)")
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
