"""``visibility-map``: fit the map of the hand's combined chance (common.hand_map) to Random stereo runs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from bodyschema.commands.common import CliError, check_writable, csv_list, load_rows
from common.camera import DEFAULT_RENDERER, RENDERERS
from common.runtime import write_text_atomic


def _seeds(text: str) -> tuple[int, ...]:
    seeds = tuple(csv_list(int, text))
    if not seeds or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"--seeds needs distinct seeds, not {text!r}")
    return seeds


def cmd_visibility_map(args: argparse.Namespace) -> int:
    import numpy as np

    from bodyschema.visibility import calibration, calibration_check
    from bodyschema.visibility_runs import HAND_COLUMNS, record_hand_chances
    from common.detection import EYE_DETECTION_FILE
    from common.hand_map import HandMap

    if not 1 <= args.runs <= 1000:
        raise CliError(f"--runs must be in 1..1000, not {args.runs}")
    if not 2 <= args.knots <= 50:
        raise CliError(f"--knots must be in 2..50, not {args.knots}")
    out: Path = args.out or EYE_DETECTION_FILE
    try:
        doc = json.loads(out.read_text())
        if not isinstance(doc, dict) or not {"right", "left"} <= doc.keys():
            raise ValueError("not a file of per-eye tables (visibility-fit --eyes both)")
    except (OSError, ValueError) as exc:
        raise CliError(f"cannot read {out}: {exc}") from None
    if args.attempts is not None and args.attempts.exists():
        rows = _read_attempts(args.attempts, HAND_COLUMNS)
        source: dict[str, Any] = {"attempts_file": str(args.attempts)}
    else:
        if args.attempts is not None:  # writable before the runs are rendered (minutes), not after
            check_writable([args.attempts])
        try:
            rows = record_hand_chances(args.runs, args.seeds, renderer=args.renderer)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        source = {"runs": args.runs, "seeds": list(args.seeds), "method": "random", "renderer": args.renderer}
        if args.attempts is not None:
            try:
                np.savetxt(args.attempts, rows, delimiter=",", header=",".join(HAND_COLUMNS), comments="", fmt="%.10g")
            except OSError as exc:
                raise CliError(f"cannot write {args.attempts}: {exc}") from None
    p, seen = rows[:, 3], rows[:, 4] > 0.5
    try:
        fitted = HandMap.fit(p, seen, args.knots)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    mapped = fitted(p)
    before = calibration_check(p.tolist(), seen.tolist())
    after = calibration_check(mapped.tolist(), seen.tolist())
    info = {"attempts": len(rows), "before": before, "after": after}
    doc["hand_map"] = {**fitted.to_json(), "fit": {**source, **info}}
    try:
        write_text_atomic(out, json.dumps(doc, indent=1) + "\n")
    except OSError as exc:
        raise CliError(f"cannot write {out}: {exc}") from None
    print(f"bodyschema visibility-map: {len(rows)} attempts -> {out}")
    print("  map: " + ", ".join(f"{k:.2f} -> {v:.3f}" for k, v in zip(fitted.knots, fitted.values, strict=True)))
    for name, q in (("before", p), ("after (in sample)", mapped)):
        worst = (before if q is p else after)["worst_gap"]
        print(f"  {name}: worst bin (>= 30 attempts) {worst if worst is None else round(worst, 3)}")
        for b in calibration(q.tolist(), seen.tolist()):
            span = f"{b['lo']:.1f}-{b['hi']:.1f}"
            print(f"    {span}: {b['n']:5d} attempts, predicted {b['predicted']:.2f}, seen {b['observed']:.2f}")
    return 0


def _read_attempts(path: Path, columns: tuple[str, ...]) -> Any:
    """The attempts CSV of an earlier ``visibility-map --attempts``, checked."""
    import numpy as np

    def ok(rows: Any) -> Any:
        return np.isfinite(rows).all(axis=1) & (rows[:, 3] >= 0) & (rows[:, 3] <= 1) & np.isin(rows[:, 4], (0, 1))

    return load_rows(path, "the attempts file", columns, ok)


def register(sub: Any) -> None:
    vmap = sub.add_parser(
        "visibility-map",
        help="graphical, both eyes: fit the map of the planner's chance of the hand seen to Random runs' outcomes",
    )
    vmap.add_argument("--seeds", type=_seeds, default=(13300, 15400, 15500), help="comma-separated run seeds")
    vmap.add_argument("--runs", type=int, default=50, help="Random stereo calibration runs per seed (50 samples)")
    vmap.add_argument("--knots", type=int, default=6, help="evenly spaced knots of the piecewise-linear map")
    vmap.add_argument("--renderer", choices=RENDERERS, default=DEFAULT_RENDERER, help="how the frames are drawn")
    vmap.add_argument(
        "--attempts", type=Path, default=None, help="CSV of the runs' attempts: written, or read if it exists"
    )
    vmap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="the per-eye tables file it goes into (default: the committed one); the runs plan with the "
        "committed tables, whose chance the map is fitted to",
    )
    vmap.set_defaults(handler=cmd_visibility_map)
