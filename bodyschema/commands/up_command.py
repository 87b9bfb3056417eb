"""``up``: compose.yaml's services as local processes, a line per sample, the result."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, cast

from bodyschema.commands.common import (
    METHOD_CHOICES,
    CliError,
    add_wear_arguments,
    change_line,
)
from common import robots
from common.camera import DEFAULT_RENDERER
from common.changes import add_change_arguments, change_from_args, change_settings
from common.description import has_fixed_camera
from common.detection import stored_camera_detection
from common.truth import run_wear
from components.estimator.core import ESTIMATORS


def cmd_up(args: argparse.Namespace) -> int:
    from bodyschema import compose, up

    if not 1 <= args.port <= 65535:
        raise CliError(f"--port must be in 1..65535, not {args.port}")
    if args.samples is not None and args.samples < 1:
        raise CliError("--samples must be >= 1")
    overrides = {"BODYSCHEMA_RUN_ID": args.run_id or f"up-{int(time.time())}"}
    if args.samples is not None:
        overrides["BODYSCHEMA_SAMPLES"] = str(args.samples)
    if args.seed is not None:
        overrides["BODYSCHEMA_SEED"] = str(args.seed)
    if args.estimator is not None:
        overrides["BODYSCHEMA_ESTIMATOR"] = args.estimator  # read by the estimator alone
    if args.setting == "geometric":
        overrides.update(compose.GEOMETRIC)  # the fast option: Table 4.3 noise on the thesis arm's pose
    elif args.setting == "graphical":
        overrides.update(BODYSCHEMA_SETTING="graphical", BODYSCHEMA_ROBOT="urdf")  # the rendered arm
    try:  # the setting the run will have: the flag's, else compose.yaml's (the rendered system)
        composed = compose.services_from_compose(
            compose.load_compose(args.compose), "tcp/127.0.0.1:0", args.data_dir, overrides
        )
        setting = next(s.environment for s in composed if s.name == "planner").get("BODYSCHEMA_SETTING", "geometric")
    except (compose.ComposeError, StopIteration) as exc:
        raise CliError(str(exc) or "the compose file has no planner service") from None
    if args.robot is not None:
        robot = str(Path(args.robot).resolve()) if Path(args.robot).is_file() else args.robot  # the components' cwd
        try:
            robots.get_model(robot)
            fixed = has_fixed_camera(robot)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        if setting == "graphical" and robot != "urdf" and not fixed:
            raise CliError(
                "the graphical setting renders the iCub (robot urdf) or a description with markers and a camera"
            )
        overrides["BODYSCHEMA_ROBOT"] = robot
        if setting == "graphical" and fixed:
            if args.eyes != "right":
                raise CliError("a fixed camera is one camera: --eyes is for the iCub only")
            if args.change is not None:
                raise CliError("a change of the arm is rendered for the iCub only (robot urdf)")
            if stored_camera_detection(robot) is None:  # no detection table fitted for that camera: the gates
                overrides["BODYSCHEMA_VISIBILITY"] = "geometry"
    if args.eyes != "right":
        if setting != "graphical":
            raise CliError("--eyes needs the graphical setting")
        overrides["BODYSCHEMA_EYES"] = args.eyes  # the simulator renders them, the vision fuses, the planner predicts
    if args.renderer != DEFAULT_RENDERER and setting != "graphical":
        raise CliError("--renderer needs the graphical setting")
    try:
        change = change_from_args(args)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    # The change goes to the simulator alone: the estimator and the planner never see it.
    sim_env = {f"BODYSCHEMA_{k.upper()}": str(v) for k, v in change_settings(change).items()}
    if args.wear_seed is not None and setting != "graphical":
        raise CliError("--wear-seed needs the graphical setting")
    # The wear too is the simulator's alone (worn unless --no-wear; seeded by --wear-seed, else --seed).
    sim_env.update(
        BODYSCHEMA_WEAR=str(not args.no_wear).lower(),
        BODYSCHEMA_WEAR_MM=str(args.wear_mm),
        BODYSCHEMA_WEAR_DEG=str(args.wear_deg),
        BODYSCHEMA_CAMERA_MM=str(args.camera_error_mm),
        BODYSCHEMA_CAMERA_DEG=str(args.camera_error_deg),
    )
    if args.no_camera_estimate:
        overrides["BODYSCHEMA_CAMERA_ESTIMATE"] = "false"  # what the robot knows: every component's
    if args.wear_seed is not None:
        sim_env["BODYSCHEMA_WEAR_SEED"] = str(args.wear_seed)
    if setting == "graphical":  # how the frames are drawn: the simulator's business, recorded for its replay
        sim_env["BODYSCHEMA_RENDERER"] = args.renderer
    try:
        data = compose.load_compose(args.compose)
        services = compose.services_from_compose(data, "tcp/127.0.0.1:0", args.data_dir, overrides)
        env = next(s.environment for s in services if s.name == "planner")
        samples = int(env.get("BODYSCHEMA_SAMPLES", "50"))
        if change is not None and change.at > samples:
            raise CliError(f"the change at sample {change.at} is beyond the run's {samples} samples")
        settings = {
            "prefix": env.get("BODYSCHEMA_PREFIX", "bodyschema/icub"),
            "robot": env.get("BODYSCHEMA_ROBOT", "thesis"),
            "seed": int(env.get("BODYSCHEMA_SEED", "0")),
            "wear": run_wear(
                env.get("BODYSCHEMA_SETTING", "geometric"),
                not args.no_wear,
                args.wear_seed,
                int(env.get("BODYSCHEMA_SEED", "0")),
                0,
                args.wear_mm,
                args.wear_deg,
                args.camera_error_mm,
                args.camera_error_deg,
            ),
            "change": change,
        }
        if args.check_alone and args.robots is None:
            raise CliError("--check-alone compares the robots of --robots N with the same runs alone")
        if args.robots is not None:
            return _up_fleet(args, overrides, settings, sim_env)
        view = None
        if args.view or args.view_save is not None or args.view_serve is not None:
            from bodyschema.commands.view_command import make_view

            # Made before anything starts (a bad sink is one line and exit 2); run_up hands it the truth.
            view = make_view(str(settings["robot"]), 0, args.view_save, args.view_serve, args.view)
        print(
            f"bodyschema up: {', '.join(s.name for s in services)} + router on tcp/127.0.0.1:{args.port}, "
            f"run {overrides['BODYSCHEMA_RUN_ID']}",
            flush=True,
        )
        result = up.run_up(
            args.compose,
            args.data_dir,
            args.port,
            overrides,
            args.timeout,
            settings,
            args.method,
            args.record,
            args.credentials,
            {"simulator": sim_env} if sim_env else None,
            progress=lambda line: print(line, flush=True),
            view=view,
        )
    except (compose.ComposeError, StopIteration, ValueError) as exc:
        raise CliError(str(exc) or "the compose file has no planner service") from None
    print(f"  samples {result.samples}, updates {result.n_updates}, rejected {result.n_rejected}")
    print(f"  before: position error {result.pos_before_mm:.2f} mm, orientation error {result.ori_before_deg:.2f} deg")
    print(f"  after:  position error {result.pos_after_mm:.2f} mm, orientation error {result.ori_after_deg:.2f} deg")
    print(
        f"  refined (batch MAP): position error {result.pos_refined_mm:.2f} mm, "
        f"orientation error {result.ori_refined_deg:.2f} deg"
    )
    print(f"  joint movement {result.movement_deg:.0f} deg, wall {result.wall_s:.1f} s")
    print(f"  median loop iteration {result.iteration_ms:.1f} ms, restarts {result.restarts}")
    if change is not None:
        print(f"  the arm changed: {change_line(change)} (after: against the arm at the last sample)")
    return 0


def _up_fleet(args: argparse.Namespace, overrides: dict[str, str], settings: dict[str, Any], sim_env: Any) -> int:
    """``up --robots N``: N calibrations through one router; a line per robot, then the cost."""
    from bodyschema import fleet

    if args.record is not None or args.view or args.view_save is not None or args.view_serve is not None:
        raise CliError("--record and --view show one robot: leave them out with --robots")
    if args.check_alone and settings.get("wear") is not None:
        raise CliError("--check-alone compares geometric runs: add --setting geometric")
    if args.credentials is not None or args.run_id is not None:
        raise CliError("--robots makes its own credentials and run ids: leave out --credentials and --run-id")
    try:
        names = fleet.robot_names(args.robots)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(f"bodyschema up: {len(names)} robots x 4 components + one router on tcp/127.0.0.1:{args.port}", flush=True)
    result = fleet.run_fleet(
        args.compose,
        args.data_dir,
        args.port,
        args.robots,
        overrides,
        args.timeout,
        int(settings["seed"]),
        str(settings["robot"]),
        args.method,
        {"simulator": sim_env} if sim_env else None,
        progress=lambda line: print(line, flush=True),
        rendered=None if settings.get("wear") is None else _rendered_arm(args, str(settings["robot"])),
    )
    print("| robot | seed | samples | updates | refused | position mm | orientation deg | loop ms (median) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in result.robots:
        print(
            f"| {r.robot} | {r.seed} | {r.samples} | {r.n_updates} | {r.n_rejected} | {r.pos_mm:.3f} | "
            f"{r.ori_deg:.3f} | {r.iteration_ms:.1f} |"
        )
    if args.check_alone:
        _check_alone(result, settings, args.method or "ucsal")
    n = len(result.robots)
    print(
        f"  wall {result.wall_s:.1f} s; up (router + observers) CPU {result.up_cpu_s:.1f} s = "
        f"{result.up_cpu_s / n:.2f} s per robot ({100 * result.up_cpu_s / result.wall_s:.0f} % of one core); "
        f"components CPU {result.components_cpu_s:.1f} s = {result.components_cpu_s / n:.1f} s per robot"
    )
    return 0


def _rendered_arm(args: argparse.Namespace, robot: str) -> Any:
    """The arm each fleet robot's simulator renders, from its seed (as the simulator wears it)."""
    from common.truth import run_wear
    from components.simulator.arm_scene import rendered_truth

    def arm(seed: int) -> Any:
        wear = run_wear(
            "graphical", True, args.wear_seed, seed, 0, args.wear_mm, args.wear_deg, args.camera_error_mm,
            args.camera_error_deg,
        )  # fmt: skip
        return rendered_truth(robot, wear)

    return arm


def _check_alone(result: Any, settings: dict[str, Any], method: str) -> None:
    """Each robot's run again, alone and in one process (the harness, same seed): the same final errors?"""
    from bodyschema.calibration import RunConfig, run_calibration
    from components.planner.core import Method, PlannerConfig

    equal = 0
    for r in result.robots:
        rows = run_calibration(
            RunConfig(robot=str(settings["robot"]), samples=r.samples, seed=r.seed),
            PlannerConfig(method=cast(Method, method)),
            0,
        )
        same = abs(rows[-1]["pos_err_mm"] - r.pos_mm) <= 1e-9 * max(1.0, r.pos_mm) and abs(
            rows[-1]["ori_err_deg"] - r.ori_deg
        ) <= 1e-9 * max(1.0, r.ori_deg)
        equal += same
        if not same:
            print(f"  {r.robot}: alone {rows[-1]['pos_err_mm']:.6f} mm / {rows[-1]['ori_err_deg']:.6f} deg: DIFFERS")
    print(f"  the same runs alone (in-process harness, same seeds): {equal}/{len(result.robots)} equal to 1e-9")


def register(sub: Any) -> None:
    up = sub.add_parser("up", help="run compose.yaml's services as local processes and print the result")
    up.add_argument("--compose", type=Path, default=Path("compose.yaml"))
    up.add_argument("--data-dir", type=Path, default=Path("results/up"), help="stands in for the /data volume")
    up.add_argument("--port", type=int, default=7447, help="loopback port of the stand-in router")
    up.add_argument("--samples", type=int, default=None)
    up.add_argument("--seed", type=int, default=None)
    up.add_argument("--method", choices=METHOD_CHOICES, default=None)
    up.add_argument(
        "--robot",
        type=robots.canonical_robot,
        default=None,
        help="a preset or a description YAML (graphical: urdf, or with a camera)",
    )
    up.add_argument(
        "--setting",
        choices=("geometric", "graphical"),
        default=None,
        help="default compose.yaml's: graphical (SAPIEN + vision); geometric: the fast option",
    )
    add_wear_arguments(up)
    up.add_argument("--estimator", choices=ESTIMATORS, default=None, help="smoother (default) or ekf (the thesis's)")
    add_change_arguments(up)  # the simulator's alone
    up.add_argument("--run-id", default=None, help="default: a fresh id; an existing one resumes that run")
    up.add_argument("--timeout", type=float, default=900.0, help="give up after this many seconds")
    up.add_argument("--record", type=Path, default=None, help="also record every message to this MCAP file")
    up.add_argument(
        "--robots", type=int, default=None, help="N independent robots through one router (bodyschema/icub-1..N)"
    )
    up.add_argument(
        "--check-alone", action="store_true", help="with --robots, geometric: re-run each robot alone and compare"
    )
    up.add_argument("--view", action="store_true", help="show the run live in the native Rerun viewer")
    up.add_argument("--view-save", type=Path, default=None, metavar="FILE.rrd", help="show it into a Rerun recording")
    up.add_argument("--view-serve", type=int, default=None, metavar="PORT", help="show it on Rerun's web viewer")
    up.add_argument(
        "--credentials", type=Path, default=None, help="folder from `bodyschema credentials` (default: fresh)"
    )
    up.set_defaults(handler=cmd_up)
