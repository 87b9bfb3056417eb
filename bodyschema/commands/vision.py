"""``visibility-fit`` and ``vision-accuracy``: the vision measured on rendered frames."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from bodyschema.commands.common import CliError, check_writable, load_csv, load_rows
from common.camera import DEFAULT_RENDERER, RENDERERS
from common.robots import canonical_robot
from common.runtime import write_text_atomic


def cmd_visibility_fit(args: argparse.Namespace) -> int:
    from bodyschema.visibility import fit_detection
    from common.detection import DETECTION_FILE

    if args.robot is not None:
        return _fit_camera_table(args)
    if args.eyes == "both":
        return _fit_eye_tables(args)
    if args.fit_taper or args.body:
        raise CliError("--fit-taper and --body need --eyes both")
    if not 10 <= args.frames <= 100_000:
        raise CliError("--frames must be in 10..100000")
    model, info = fit_detection(args.frames, args.seed, args.views, args.renderer)
    out = args.out or DETECTION_FILE
    write_text_atomic(out, json.dumps({**model.to_json(), "fit": info}, indent=1) + "\n")
    print(f"bodyschema visibility-fit: {info['markers']} marker views in {args.frames} frames -> {out}")
    print(f"  {model.views} views facing the eye; not found, by cause: {info.get('unfound_facing', '(from file)')}")
    for b in info["calibration"]:
        span = f"{b['lo']:.1f}-{b['hi']:.1f}"
        print(f"  predicted {span}: {b['n']:5d} views, predicted {b['predicted']:.2f}, found {b['observed']:.2f}")
    return 0


def _fit_camera_table(args: argparse.Namespace) -> int:
    """A described arm's fixed camera: render random configurations of its nominal arm and fit its table."""
    import numpy as np

    from bodyschema.visibility_fixed import COLUMNS, fit_table, record_views
    from common.description import has_fixed_camera
    from common.detection import camera_table_path

    if args.eyes != "right" or args.fit_taper or args.body:
        raise CliError("--robot fits one fixed camera's table: --eyes, --fit-taper and --body are the iCub's")
    try:
        if not has_fixed_camera(args.robot):
            raise CliError(f"robot {args.robot!r} has no markers and camera in its description")
        out = args.out or camera_table_path(args.robot)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if not 10 <= args.frames <= 100_000:
        raise CliError("--frames must be in 10..100000")
    if args.views is not None and args.views.exists():
        views = _read_camera_views(args.views, COLUMNS)
        source: dict[str, Any] = {"views_file": str(args.views)}
    else:
        check_writable([out] + ([] if args.views is None else [args.views]))
        views = record_views(args.robot, args.frames, args.seed, args.renderer)
        source = {"robot": args.robot, "frames": args.frames, "seed": args.seed, "renderer": args.renderer}
        if args.views is not None:
            np.savetxt(args.views, views, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.6g")
    try:
        model, info = fit_table(views)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    write_text_atomic(out, json.dumps({**model.to_json(), "fit": {**source, **info}}, indent=1) + "\n")
    print(f"bodyschema visibility-fit --robot {args.robot}: {info['facing']} views facing the camera -> {out}")
    for b in info["calibration"]:
        span = f"{b['lo']:.1f}-{b['hi']:.1f}"
        print(f"  predicted {span}: {b['n']:5d} views, predicted {b['predicted']:.2f}, found {b['observed']:.2f}")
    return 0


def _read_camera_views(path: Path, columns: tuple[str, ...]) -> Any:
    """The views CSV of an earlier ``visibility-fit --robot``, checked."""
    import numpy as np

    def ok(views: Any) -> Any:
        return np.isfinite(views).all(axis=1) & np.isin(views[:, 4], (0, 1)) & (views[:, 0] > 0)

    return load_rows(path, "the views file", columns, ok)


def _fit_eye_tables(args: argparse.Namespace) -> int:
    """Both eyes: record the views of Random calibration runs (or read them) and fit a table per eye."""
    import numpy as np

    from bodyschema.visibility_runs import COLUMNS, fit_eye_tables, record_run_views
    from common.detection import EYE_BODY_DETECTION_FILE, EYE_DETECTION_FILE, EYE_TABLES

    if not 1 <= args.runs <= 1000:
        raise CliError(f"--runs must be in 1..1000, not {args.runs}")
    out = args.out or (EYE_BODY_DETECTION_FILE if args.body else EYE_DETECTION_FILE)
    if args.views is not None and args.views.exists():
        # without --body the forearm's share is not fitted: a views file without it will do
        views = _read_views(args.views, COLUMNS, hidden_optional=not args.body)
        source: dict[str, Any] = {"views_file": str(args.views)}
    else:
        # Where the results go must be writable before the runs are rendered (minutes), not after.
        check_writable([out] + ([] if args.views is None else [args.views]))
        views = record_run_views(args.runs, args.seed, renderer=args.renderer)
        source = {"runs": args.runs, "seed": args.seed, "method": "random", "renderer": args.renderer}
        if args.views is not None:
            try:
                np.savetxt(args.views, views, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.6g")
            except OSError as exc:
                raise CliError(f"cannot write {args.views}: {exc}") from None
    source["body"] = args.body
    try:
        tables, taper, info = fit_eye_tables(views, fit_taper=args.fit_taper, body=args.body)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    doc: dict[str, Any] = {name: t.to_json() for name, t in zip(EYE_TABLES, tables, strict=True)}
    doc["beyond_range_deg"] = list(taper)
    try:
        write_text_atomic(out, json.dumps({**doc, "fit": {**source, **info}}, indent=1) + "\n")
    except OSError as exc:
        raise CliError(f"cannot write {out}: {exc}") from None
    print(f"bodyschema visibility-fit --eyes both: {len(views)} eye-marker views -> {out}")
    for name in EYE_TABLES:
        print(f"  {name} eye: {info[name]['whole views']} whole views")
        for b in info[name]["calibration"]:
            span = f"{b['lo']:.1f}-{b['hi']:.1f}"
            print(f"    predicted {span}: {b['n']:5d} views, predicted {b['predicted']:.2f}, found {b['observed']:.2f}")
    past = info["past the gaze range"]
    print(f"  gaze range taper: the tables' chance to {taper[0]:.0f} deg past the range, none from {taper[1]:.0f}")
    if past["attempts"]:
        n, p, seen = past["attempts"], past["predicted"], past["seen"]
        print(f"    {n} attempts past the range: predicted {p:.2f}, seen {seen:.2f}")
    print(f"  the hand seen, {info.get('attempts', 0)} attempts:")
    for b in info.get("calibration", []):
        span = f"{b['lo']:.1f}-{b['hi']:.1f}"
        print(f"    predicted {span}: {b['n']:5d} attempts, predicted {b['predicted']:.2f}, seen {b['observed']:.2f}")
    return 0


def _read_views(path: Path, columns: tuple[str, ...], hidden_optional: bool = False) -> Any:
    """The views CSV of an earlier ``visibility-fit --eyes both``, checked column by column; with
    ``hidden_optional`` a file without the last column (the forearm's share, before session 14) reads as
    nothing hidden."""
    import numpy as np

    views = load_csv(path, "the views file")
    if views.size == 0:
        raise CliError(f"{path}: no views (only a header, or empty)")
    if hidden_optional and views.shape[1] == len(columns) - 1:
        views = np.column_stack([views, np.zeros(len(views))])
    if views.shape[1] != len(columns):
        raise CliError(f"{path}: {views.shape[1]} columns, expected {len(columns)} ({','.join(columns)})")
    from common.markers import icub_hand_layout

    n_markers = len(icub_hand_layout().markers)
    checks = {
        "attempt": (views[:, 0] >= 0) & (views[:, 0] == np.round(views[:, 0])),
        "eye": np.isin(views[:, 1], (0, 1)),
        "marker": np.isin(views[:, 2], range(n_markers)),
        "whole": np.isin(views[:, 6], (0, 1)),
        "found": np.isin(views[:, 7], (0, 1)),
        "r,phi,psi": np.isfinite(views[:, 3:6]).all(axis=1),
        "beyond": np.isfinite(views[:, 8]) & (views[:, 8] >= 0),
        "hidden": np.isfinite(views[:, 9]) & (views[:, 9] >= 0) & (views[:, 9] <= 1),
    }
    for name, ok in checks.items():
        if not ok.all():
            raise CliError(f"{path}: row {int(np.argmin(ok)) + 2}: bad {name} value(s)")
    return views


def cmd_vision_accuracy(args: argparse.Namespace) -> int:
    from bodyschema.vision_accuracy import format_summary, run

    if not 1 <= args.frames <= 1_000_000:
        raise CliError(f"--frames must be in 1..1000000, not {args.frames}")
    if args.eyes == "both":
        from bodyschema import stereo_accuracy

        print(stereo_accuracy.format_summary(stereo_accuracy.run(args.frames, args.out, args.seed, args.renderer)))
        print(f"results in {args.out}")
        return 0
    summary = run(args.frames, args.out, args.seed, args.picture, args.renderer)
    print(format_summary(summary))
    print(f"results in {args.out}")
    return 0


def register(sub: Any) -> None:
    vfit = sub.add_parser(
        "visibility-fit", help="graphical: fit the planner's marker detection table to rendered frames"
    )
    vfit.add_argument("--frames", type=int, default=1500, help="one eye: rendered frames to fit on")
    vfit.add_argument(
        "--eyes",
        choices=("right", "both"),
        default="right",
        help="both: a table per eye from the views of Random calibration runs (common/data/marker_detection_eyes.json)",
    )
    vfit.add_argument("--runs", type=int, default=20, help="both eyes: Random calibration runs (50 samples each)")
    vfit.add_argument("--renderer", choices=RENDERERS, default=DEFAULT_RENDERER, help="how the frames are drawn")
    vfit.add_argument("--seed", type=int, default=9100, help="default 9100: not a seed of the tests")
    vfit.add_argument("--out", type=Path, default=None, help="default: the model committed with the code")
    vfit.add_argument(
        "--views", type=Path, default=None, help="CSV of the rendered views: written, or read if it exists"
    )
    vfit.add_argument(
        "--robot",
        type=canonical_robot,
        default=None,
        help="a described arm's fixed camera: its own table (common/data/marker_detection_NAME.json)",
    )
    vfit.add_argument(
        "--fit-taper",
        action="store_true",
        help="both eyes: fit the gaze range's taper with the tables (measured worse for AL: visibility_runs.py)",
    )
    vfit.add_argument(
        "--body",
        action="store_true",
        help="both eyes: fit with the share of each marker the forearm hides (common/data/"
        "marker_detection_eyes_body.json, the planner's --visibility body)",
    )
    vis = sub.add_parser("vision-accuracy", help="graphical: vision error vs truth over rendered frames + noise fit")
    vis.add_argument("--frames", type=int, default=500)
    vis.add_argument("--seed", type=int, default=0)
    vis.add_argument("--out", type=Path, default=Path("results/vision"))
    vis.add_argument("--picture", type=Path, default=None, help="where the annotated example frame goes")
    vis.add_argument(
        "--eyes", choices=("right", "both"), default="right", help="both: stereo against mono on the same frames"
    )
    vis.add_argument("--renderer", choices=RENDERERS, default=DEFAULT_RENDERER, help="how the frames are drawn")
    vfit.set_defaults(handler=cmd_visibility_fit)
    vis.set_defaults(handler=cmd_vision_accuracy)
