"""``report`` and ``export``: what a finished run says, and the calibrated model written out."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bodyschema.commands.common import (
    CliError,
)


def _load_run(path: Path) -> object:
    from common import runfile

    try:
        return runfile.load(path)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def cmd_report(args: argparse.Namespace) -> int:
    from bodyschema.report import write_report
    from common.runfile import RunRecord

    rec = _load_run(args.run)
    assert isinstance(rec, RunRecord)
    out = args.out or (args.run if args.run.is_dir() else args.run.parent)
    text, _ = write_report(rec, out)
    print(text)
    print(f"report written to {out / 'report.md'} and {out / 'report.png'}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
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
    done = export_all(rec.model, x, cov, out)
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

    exp_ = sub.add_parser("export", help="write the calibrated model: DH table, iKin block, URDF (checked)")
    exp_.add_argument("run", type=Path)
    exp_.add_argument("--out", type=Path, default=None, help="default: <run folder>/export")
    exp_.add_argument("--online", action="store_true", help="export the online estimate instead of the refined")
    rpt.set_defaults(handler=cmd_report)
    exp_.set_defaults(handler=cmd_export)
