"""Issues 11 and 12: ``bodyschema report`` of a run whose true arm changed (or was worn)."""

from __future__ import annotations

import json
import re
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bodyschema import cli, report
from bodyschema.calibration import RunConfig, calibrate
from common import metrics, robots, runfile
from common.changes import Change, changed_model
from common.observation import Status
from common.truth import draw_truth
from components.estimator.core import EKF, EKFConfig
from components.estimator.refine import refine
from components.planner.core import PlannerConfig

CHANGE = Change("tool", 20)


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 40-sample geometric run whose tool moves at sample 20, written by ``calibrate --out``."""
    out = tmp_path_factory.mktemp("changed")
    argv = ["calibrate", "--method", "al", "--samples", "40", "--evals", "300", "--change", "tool"]
    assert cli.main([*argv, "--change-at", "20", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def estimator_record() -> runfile.RunRecord:
    """The same kind of run with the estimator's statuses and detected changes in the record."""
    config = RunConfig(samples=40, seed=1, change=CHANGE)
    run = calibrate(config, PlannerConfig(method="al", max_evals=300), 0)
    assert run.estimator is not None
    settings = {"run_id": "t", "robot": "thesis", "seed": 1, "rep": 0, "method": "al", "change": CHANGE.describe()}
    return runfile.RunRecord(
        settings,
        run.start.x0,
        run.p0,
        run.start.q0,
        run.samples,
        run.accepted,
        run.reasons,
        run.ekf.x,
        run.ekf.P,
        run.rows,
        run.wall_s,
        statuses=list(run.estimator.statuses),
        changes=[c.to_json() for c in run.estimator.changes],
    )


def _table_error(text: str, name: str) -> tuple[float, float]:
    m = re.search(rf"^\| {name} \| ([0-9.]+) \| ([0-9.]+) \| the arm at sample (\d+) \|$", text, re.M)
    assert m, f"no {name} row in the error table"
    return float(m.group(1)), float(m.group(2))


def test_report_measures_against_the_changed_arm(cli_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["report", str(cli_run)]) == 0
    text = capsys.readouterr().out
    assert "| refined |" in text and "Identifiability" in text
    assert "Truth: the arm at sample 40: nominal `thesis` model, changed: tool (a6 +20 mm) at sample 20" in text
    rec = runfile.load(cli_run)
    start = draw_truth("thesis", 0, 0)
    thesis = robots.get_model("thesis")
    end = changed_model(thesis, CHANGE, 40)
    online = metrics.pose_errors(end, end.x, rec.x, start.q_test)
    assert _table_error(text, "online") == pytest.approx(online, abs=1e-3)
    assert online[0] == pytest.approx(rec.rows[-1]["pos_err_mm"])  # what the harness measured at the end
    unchanged = metrics.pose_errors(thesis, thesis.x, rec.x, start.q_test)
    assert unchanged[0] > online[0] + 10.0  # the old report's number: 20 mm off for the tool it followed
    initial = metrics.pose_errors(thesis, thesis.x, rec.x0, start.q_test)
    assert _table_error(text, "initial") == pytest.approx(initial, abs=1e-3)
    assert "| a6 | " in text and "| 82.500 | 62.500 |" in text  # truth at the end and at sample 0


def test_report_lists_the_detection_and_the_recovery(cli_run: Path) -> None:
    rec = runfile.load(cli_run)
    a = report.analyse(rec)
    text = report.markdown(rec, a)
    assert "## Changes" in text and "The true arm changed: tool, a6 +20 mm from sample 20" in text
    events = [int(r["iteration"]) for r in rec.rows if r.get("event") == "change"]
    assert events and [d.detected for d in a.detections] == events
    first = next(k for k in events if k >= CHANGE.at)
    assert f"The change at sample 20 was detected at sample {first}, {first - 20} samples later" in text
    assert a.detections[0].includes_moved(CHANGE) is True  # the tool change is a6; the filter re-opens it
    # Recovery from the rows.
    err = {int(r["iteration"]): float(r["pos_err_mm"]) for r in rec.rows}
    rv = a.recovery
    assert rv is not None and rv.before == pytest.approx(err[19])
    assert rv.peak == pytest.approx(max(err[k] for k in range(20, 41))) and rv.peak > 10.0
    assert rv.back_sample is not None and err[rv.back_sample] < 2 * err[19]
    assert all(err[k] >= 2 * err[19] for k in range(rv.peak_sample, rv.back_sample))
    assert f"Position error just before the change (after sample 19): {err[19]:.3f} mm" in text
    assert f"{rv.samples} samples with the changed arm" in text
    # The refinement is staged at the detection: the samples before it no longer pull the refined estimate.
    # calibrate --out records the estimator's changes: the last stage starts at the last onset
    assert (
        rec.changes
        and a.refine_from == rec.changes[-1]["onset"]
        and "refined in stages at the detected changes" in text
    )
    assert a.errors["refined"][0] < 1.5 * a.errors["online"][0] + 0.5
    ekf = EKF(rec.model, rec.x, rec.P, EKFConfig())
    one_batch = refine(ekf, rec.x0, rec.p0, rec.accepted_samples(), EKFConfig().gate_threshold).x_refined
    end = changed_model(rec.model, CHANGE, 40)
    q_test = draw_truth("thesis", 0, 0).q_test
    assert metrics.pose_errors(end, end.x, one_batch, q_test)[0] > 3 * a.errors["refined"][0]  # what it avoids


def test_report_of_the_estimators_changes(estimator_record: runfile.RunRecord, tmp_path: Path) -> None:
    path = tmp_path / "run.json"
    path.write_text(json.dumps(runfile.to_json(estimator_record)))
    rec = runfile.load(path)
    assert rec.changes == estimator_record.changes and rec.changes
    text, a = report.write_report(rec, tmp_path)
    c = rec.changes[0]
    det = a.detections[0]
    assert (det.detected, det.onset, det.group) == (c["detected_at"] + 1, c["onset"] + 1, c["group"])
    assert det.source == "estimator" and det.drift is False
    line = next(x for x in text.splitlines() if x.startswith(f"| {det.detected} | {det.onset} | {c['group']} |"))
    assert f"| no | {det.detected - 20} |" in line
    assert line.endswith("| yes (a6) |") == (CHANGE.parameter in c["params"])
    assert a.refine_from == rec.changes[-1]["onset"]
    assert a.errors["refined"][0] < 1.5 * a.errors["online"][0] + 0.5
    # The errors: against the changed arm, as the harness measured them.
    assert a.errors["online"][0] == pytest.approx(rec.rows[-1]["pos_err_mm"])
    assert a.errors["initial"][0] == pytest.approx(rec.rows[0]["pos_err_mm"])


def test_status_counts_come_from_the_statuses(estimator_record: runfile.RunRecord) -> None:
    statuses = list(estimator_record.statuses)
    accepted = list(estimator_record.accepted)
    reasons = list(estimator_record.reasons)
    # A verdict whose reason says "gated" but whose status is refused (a batch re-solve), and a miss.
    for i, st in ((3, Status.REFUSED), (5, Status.MISS), (7, Status.GATED)):
        statuses[i], accepted[i], reasons[i] = st, False, "gated: NIS 99.0 > chi2 22.5"
    rec = replace(estimator_record, statuses=statuses, accepted=accepted, reasons=reasons, rows=[], changes=[])
    a = report.analyse(rec)
    expected = Counter(statuses)
    assert a.status_counts == {st: expected.get(st, 0) for st in report.STATUS_NAMES}
    text = report.markdown(rec, a)
    assert f"| refused after re-anchoring or a change | {expected[Status.REFUSED]} |" in text
    assert f"| miss | {expected[Status.MISS]} |" in text
    assert "| 6 | " in text and "miss: gated: NIS 99.0" in text
    assert "The change at sample 20 was **not detected**." in text  # no changes recorded, none in the rows


def test_truth_where_the_run_file_does_not_say(estimator_record: runfile.RunRecord) -> None:
    no_change = {k: v for k, v in estimator_record.settings.items() if k != "change"}  # an estimator checkpoint
    truth = report.run_truth(replace(estimator_record, settings=no_change))
    assert truth.change is None and truth.label == "nominal `thesis` model"
    assert any("does not record whether the arm changed" in n for n in truth.notes)
    assert np.array_equal(truth.end.x, robots.get_model("thesis").x)


def test_truth_of_a_worn_arm() -> None:
    from common.truth import Wear
    from components.simulator.graphical import truth_model

    run = calibrate(RunConfig(robot="urdf", samples=4, n_test=20), PlannerConfig(method="random"), 0)
    base = {"robot": "urdf", "seed": 0, "rep": 0, "change": Change("offset", 2).describe(), "n_test": 20}
    args = (run.start.x0, run.p0, run.start.q0, run.samples, run.accepted, run.reasons, run.ekf.x, run.ekf.P)
    worn = runfile.RunRecord({**base, "setting": "graphical", "wear_seed": 1}, *args)
    truth = report.run_truth(worn)
    expected = changed_model(truth_model(Wear(1)), Change("offset", 2), 4)
    assert np.array_equal(truth.end.x, expected.x) and not truth.notes
    assert truth.label.startswith("worn `urdf` arm (wear seed 1, 2 mm / 1 deg), changed: offset (")
    assert truth.label.endswith("+2 deg) at sample 2")
    a = report.analyse(worn)
    q_test = draw_truth("urdf", 0, 0, n_test=20).q_test
    assert a.errors["online"] == pytest.approx(metrics.pose_errors(expected, expected.x, run.ekf.x, q_test))
    unworn = report.run_truth(runfile.RunRecord(base, *args))  # no wear seed recorded: said so
    assert "nominal `urdf` model" in unworn.label and any("record its wear" in n for n in unworn.notes)
    # A run file of today records its wear as a description; null is an unworn arm, said so.
    described = report.run_truth(runfile.RunRecord({**base, "setting": "graphical", "wear": Wear(1).describe()}, *args))
    assert np.array_equal(described.end.x, expected.x)
    nominal = report.run_truth(runfile.RunRecord({**base, "setting": "graphical", "wear": None}, *args))
    assert "nominal = truth" in nominal.label and not nominal.notes
    with pytest.raises(ValueError, match="wear"):
        report.run_truth(runfile.RunRecord({**base, "setting": "graphical", "wear": {"seed": "x"}}, *args))
