"""``report``, ``export`` and ``compare``: what a finished run says, the calibrated model written out, and
an experiment's variants against a baseline over the same repetitions."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bodyschema.commands.common import (
    CliError,
    csv_list,
)


def _load_run(path: Path) -> object:
    from common import runfile

    try:
        return runfile.load(path)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def with_up_truth(rec: Any, path: Path) -> Any:
    """An estimator checkpoint of a ``bodyschema up`` run knows neither the wear nor the change (the
    simulator's alone); up's own summary beside the state folder (``<data>/up-<run>.json``) records both,
    and the report, a metrics tool, may take them from there."""
    import dataclasses
    import json

    run_id = str(rec.settings.get("run_id", ""))
    if not run_id or "wear" in rec.settings or path.parent.name != "state":
        return rec
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in run_id)
    summary = path.parent.parent / f"up-{name}.json"
    try:
        data = json.loads(summary.read_text())
    except (OSError, ValueError):
        return rec
    if not isinstance(data, dict) or "wear" not in data:
        return rec  # an older summary: it did not record the wear
    extra = {"wear": data["wear"], "change": data.get("change")}
    if data["wear"] is not None:
        extra["setting"] = "graphical"  # only the rendered arm is worn
    return dataclasses.replace(rec, settings={**rec.settings, **extra})


def with_dataset_truth(rec: Any, path: Path) -> Any:
    """A dataset's run measured against the simulator's truth that ``dataset-from-run`` wrote beside it (the
    metrics' business: the calibration never read it)."""
    import dataclasses
    import json

    try:
        data = json.loads(path.read_text())
        extra = {key: data[key] for key in ("setting", "wear", "change", "seed", "rep")}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CliError(f"{path}: not a dataset's truth.json ({exc})") from None
    if str(data.get("robot")) != str(rec.settings.get("robot")):
        raise CliError(f"{path}: the truth of robot {data.get('robot')!r}, the run is of {rec.settings.get('robot')!r}")
    return dataclasses.replace(rec, settings={**rec.settings, **extra})


def cmd_report(args: argparse.Namespace) -> int:
    from bodyschema.report import write_report
    from common.runfile import RunRecord

    rec = _load_run(args.run)
    assert isinstance(rec, RunRecord)
    rec = with_up_truth(rec, args.run)
    if args.truth is not None:
        rec = with_dataset_truth(rec, args.truth)
    out = args.out or (args.run if args.run.is_dir() else args.run.parent)
    text, _ = write_report(rec, out)
    print(text)
    print(f"report written to {out / 'report.md'} and {out / 'report.png'}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    import numpy as np

    from bodyschema.export import export_all
    from bodyschema.report import analyse
    from common.runfile import RunRecord

    rec = _load_run(args.run)
    assert isinstance(rec, RunRecord)
    out = args.out or ((args.run if args.run.is_dir() else args.run.parent) / "export")
    if args.online:
        x, cov = rec.x, rec.P
    else:
        refined = analyse(rec).refined
        x, cov = refined.x_refined, refined.covariance
    pose = rec.settings.get("camera_pose")  # a dataset's camera, where its error was estimated
    try:
        camera_pose = None if pose is None else np.asarray(pose, dtype=float).reshape(4, 4)
    except (TypeError, ValueError):
        raise CliError(f"the run's camera_pose is not a 4x4 matrix: {str(pose)[:60]!r}") from None
    done = export_all(rec.model, x, cov, out, str(rec.settings.get("robot", "thesis")), camera_pose)
    for f in done["files"]:
        print(f"wrote {f}")
    check = done["urdf_check"]
    print(
        f"URDF check (Pinocchio vs the calibrated DH model, 1000 random configurations): max position "
        f"{check['max_pos_m']:.2e} m, max rotation {check['max_rot_rad']:.2e} rad"
    )
    return 0 if check["max_pos_m"] <= 1e-6 and check["max_rot_rad"] <= 1e-6 else 1


def register(sub: Any) -> None:
    rpt = sub.add_parser("report", help="summary of a run: errors, residuals, parameters, identifiability")
    rpt.add_argument("run", type=Path, help="run folder or run.json (calibrate --out), or an estimator checkpoint")
    rpt.add_argument("--out", type=Path, default=None, help="where report.md and report.png go (default: beside)")
    rpt.add_argument(
        "--truth", type=Path, default=None, help="a simulated dataset's truth.json: measure the errors against it"
    )

    exp_ = sub.add_parser("export", help="write the calibrated model: DH table, iKin block, URDF (checked)")
    exp_.add_argument("run", type=Path)
    exp_.add_argument("--out", type=Path, default=None, help="default: <run folder>/export")
    exp_.add_argument("--online", action="store_true", help="export the online estimate instead of the refined")
    rpt.set_defaults(handler=cmd_report)
    exp_.set_defaults(handler=cmd_export)

    cmp_ = sub.add_parser("compare", help="an experiment's variants against a baseline, paired by repetition")
    cmp_.add_argument("results", type=Path, help="an experiment's --out folder (or its results.csv)")
    cmp_.add_argument("--baseline", default="random", help="the variant label to compare against (default random)")
    cmp_.add_argument(
        "--against", type=Path, default=None, help="a second results folder: each of its variants against the same here"
    )
    cmp_.add_argument("--at", type=lambda s: csv_list(int, s), default=[20, 50], help="iterations (default 20,50)")
    cmp_.set_defaults(handler=cmd_compare)


def cmd_compare(args: argparse.Namespace) -> int:
    from bodyschema import compare

    try:
        print(compare.run(args.results, args.baseline, args.at, args.against), end="")
    except (OSError, ValueError, KeyError) as exc:
        raise CliError(str(exc)) from None
    return 0
