"""``calibrate`` (one run in-process) and ``experiment`` (the Table 5.2 protocol over methods and sweeps)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

from bodyschema.calibration import RunConfig, repetition_wear
from bodyschema.commands.common import (
    METHOD_CHOICES,
    CliError,
    add_wear_arguments,
    change_line,
    csv_list,
    methods,
)
from common import robots
from common.changes import add_change_arguments, change_from_args
from common.description import has_fixed_camera
from common.detection import stored_camera_detection
from common.noise import MarkerNoise
from common.runtime import write_text_atomic
from components.estimator.core import ESTIMATORS, EKFConfig
from components.planner.core import Method, PlannerConfig, default_gamma


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--robot",
        type=robots.canonical_robot,
        default=None,
        help=f"robot: {', '.join(robots.model_names())} (icub-right: urdf) or a description's YAML file "
        "(default thesis; urdf if graphical)",
    )
    p.add_argument(
        "--setting",
        choices=("geometric", "graphical"),
        default="geometric",
        help="geometric: Table 4.3 noise; graphical: SAPIEN-rendered iCub + ArUco vision (needs setup-graphical)",
    )
    p.add_argument("--no-occlusion", action="store_true", help="graphical: leave the occlusion model out of the cost")
    p.add_argument("--occlusion-length", type=float, default=0.2, help="kernel length scale (normalised joints)")
    p.add_argument(
        "--vision-noise",
        choices=("corners", "shaped", "isotropic"),
        default="corners",
        help="graphical: the vision's covariance (and the planner's prediction of it): the PnP's own from the "
        "corner noise (corners), (4.4) with its fitted shape (depth along the line of sight, lever arm), or the "
        "thesis's isotropic (4.4)",
    )
    p.add_argument(
        "--visibility",
        choices=("detection", "body", "geometry"),
        default=None,
        help="graphical: the planner's visibility prediction (detection table over the pose's uncertainty; "
        "body: with both eyes, the tables that weigh what the forearm hides; or the thesis's hard thresholds); "
        "default detection for the iCub, geometry for a fixed camera",
    )
    add_wear_arguments(p)
    p.add_argument(
        "--noise-use", choices=("full", "naive-ekf", "naive-al"), default="full", help="graphical: Table 5.3 variant"
    )
    p.add_argument("--samples", type=int, default=50, help="samples per run (Table 5.2: 50)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--evals", type=int, default=2000, help="cost evaluations per decision")
    p.add_argument("--gamma", type=float, default=None, help="UCSAL movement weight (deg^-2)")
    p.add_argument("--delta", type=float, default=None, help="CCSAL box half-width (normalised joints)")
    p.add_argument("--criterion", choices=("scaled", "trace"), default="scaled")
    p.add_argument(
        "--visibility-use",
        choices=("expected", "weighted"),
        default="weighted",
        help="graphical: information weighted by each marker's chance (default) or the expected posterior trace",
    )
    p.add_argument(
        "--min-seen",
        type=float,
        default=PlannerConfig.min_seen,
        help="graphical: rank every pose predicted to be seen with less than this probability after those above "
        "it (where none is, the likeliest is chosen; 0: off)",
    )
    p.add_argument("--penalty-a", type=float, default=0.0, help="a of the arctan(b p_x) term of (3.33)")
    p.add_argument("--penalty-b", type=float, default=10.0, help="b of the arctan(b p_x) term of (3.33), 1/m")
    p.add_argument("--optimizer", choices=("direct", "direct-numpy", "direct-original", "nlopt"), default="direct")
    p.add_argument(
        "--estimator",
        choices=ESTIMATORS,
        default="smoother",
        help="smoother: re-linearised window + change detection (default); ekf: the thesis filter, fixed Q",
    )
    p.add_argument("--process-var", type=float, default=1e-7, help="ekf: the thesis filter's Q (3.24), m^2 / rad^2")
    p.add_argument("--residual", choices=("so3", "angle_axis"), default="so3")
    p.add_argument("--ekf-iterations", type=int, default=5, help="re-linearisations per update (1 = plain EKF)")
    p.add_argument("--prior", choices=("diagonal", "thesis"), default="diagonal", help="P0 variant (3.22)")
    p.add_argument("--n-test", type=int, default=300, help="test configurations for the error metrics")
    p.add_argument("--gate", type=float, default=None, help="chi-square gate probability (default 0.999); 0: off")
    p.add_argument("--outliers", type=float, default=0.0, help="fraction of gross outliers injected")
    p.add_argument("--inflate", type=float, default=None, help="robust update: inflate R beyond this quantile")
    p.add_argument("--reanchor", type=int, default=3, help="re-solve the batch after N gated samples in a row (0: off)")
    add_change_arguments(p)  # experiment: repetition r uses --change-seed + r


def _configs(args: argparse.Namespace, method: str) -> tuple[RunConfig, PlannerConfig]:
    try:
        planner = PlannerConfig(
            method=cast(Method, method),
            max_evals=args.evals,
            criterion=args.criterion,
            visibility_use=args.visibility_use,
            min_seen=args.min_seen,
            optimizer=args.optimizer,
            penalty_a=args.penalty_a,
            penalty_b=args.penalty_b,
        )
        gamma = default_gamma(args.setting, args.eyes) if args.gamma is None else args.gamma
        planner = replace(planner, gamma=gamma)
        if args.delta is not None:
            planner = replace(planner, delta=args.delta)
        # a description file by its absolute path: the run file must find it from anywhere
        robot = (
            str(Path(args.robot).resolve())
            if args.robot and Path(args.robot).is_file()
            else args.robot or ("urdf" if args.setting == "graphical" else "thesis")
        )
        visibility = args.visibility
        if visibility is None:  # a fixed camera without a fitted detection table: the thesis's gates
            fixed = args.setting == "graphical" and has_fixed_camera(robot)
            visibility = "geometry" if fixed and stored_camera_detection(robot) is None else "detection"
        run = RunConfig(
            robot=robot,
            setting=args.setting,
            occlusion=not args.no_occlusion,
            occlusion_length=args.occlusion_length,
            visibility=visibility,
            marker_noise=MarkerNoise.named(args.vision_noise),
            wear=not args.no_wear,
            wear_seed=args.wear_seed,
            wear_mm=args.wear_mm,
            wear_deg=args.wear_deg,
            camera_mm=args.camera_error_mm,
            camera_deg=args.camera_error_deg,
            camera_estimate=not args.no_camera_estimate,
            eyes=args.eyes,
            renderer=args.renderer,
            noise_use=args.noise_use,
            samples=args.samples,
            seed=args.seed,
            n_test=args.n_test,
            prior=args.prior,
            ekf=EKFConfig(
                estimator=args.estimator,
                process_var=args.process_var,
                residual=args.residual,
                iterations=args.ekf_iterations,
                inflate_probability=args.inflate,
                reanchor_after=args.reanchor,
                **_gate(args.gate),
            ),
            outlier_fraction=args.outliers,
            change=change_from_args(args),
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return run, planner


def _gate(value: float | None) -> dict[str, Any]:
    """--gate: None keeps the default, 0 turns the gate off, otherwise the chi-square probability."""
    if value is None:
        return {}
    return {"gate_probability": None if value == 0 else value}


def cmd_calibrate(args: argparse.Namespace) -> int:
    from bodyschema.calibration import calibrate

    if args.dataset is not None:
        from bodyschema.commands.datasets import cmd_calibrate_dataset

        return cmd_calibrate_dataset(args)
    run, planner = _configs(args, args.method)
    t0 = time.perf_counter()
    result = calibrate(run, planner, rep=0)
    wall = time.perf_counter() - t0
    rows = result.rows
    first, last = rows[0], rows[-1]
    print(f"bodyschema calibrate: robot={run.robot} method={planner.method} samples={run.samples} seed={run.seed}")
    print(f"  before: position error {first['pos_err_mm']:.2f} mm, orientation error {first['ori_err_deg']:.2f} deg")
    print(f"  after:  position error {last['pos_err_mm']:.2f} mm, orientation error {last['ori_err_deg']:.2f} deg")
    print(f"  joint movement {last['movement_deg']:.0f} deg, rejected samples {last['discarded']}, wall {wall:.1f} s")
    if run.change is not None:
        print(f"  the arm changed: {change_line(run.change)} (errors against the arm at each sample)")
    if args.out:
        write_run(args.out, run, planner, result, wall)
        print(f"  run written to {args.out / 'run.json'}")
    return 0


def write_run(out: Path, run: RunConfig, planner: PlannerConfig, result: Any, wall: float) -> None:
    """The run file of a harness calibration (``calibrate --out``): what `report` and `export` read."""
    from common import runfile

    rows = result.rows
    # the settings the report needs to find the truth and the test set again
    settings = {
        "run_id": f"calibrate-{run.seed}",
        "robot": run.robot,
        "seed": run.seed,
        "rep": 0,
        "method": planner.method,
        "samples": run.samples,
        "residual": run.ekf.residual,
        "gate_probability": run.ekf.gate_probability,
        "estimator": run.ekf.estimator,
        "setting": run.setting,
        "eyes": run.eyes,
        "renderer": run.renderer,
        "wear": None if (w := repetition_wear(run, 0)) is None else w.describe(),
        "n_test": run.n_test,
        "change": None if run.change is None else run.change.describe(),  # rep 0: the change as given
    }
    assert result.estimator is not None
    record = runfile.RunRecord(
        settings,
        result.start.x0,
        result.p0,
        result.start.q0,
        result.samples,
        result.accepted,
        result.reasons,
        result.ekf.x,
        result.ekf.P,
        rows,
        wall,
        statuses=list(result.estimator.statuses),
        changes=[c.to_json() for c in result.estimator.changes],
    )
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "run.json", json.dumps(runfile.to_json(record)) + "\n")


def cmd_experiment(args: argparse.Namespace) -> int:
    from bodyschema.experiment import format_summary, make_variants, run_experiment, save_results

    if args.reps < 1:
        raise CliError(f"--reps must be >= 1, not {args.reps}")
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers must be >= 1, not {args.workers}")
    run, planner = _configs(args, "al")
    try:
        for g in args.gammas:
            PlannerConfig(method="ucsal", gamma=g)
        for d in args.deltas:
            PlannerConfig(method="ccsal", delta=d)
        for e in args.evals_sweep:
            PlannerConfig(method="al", max_evals=e)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.noise_ablation and run.setting != "graphical":
        raise CliError("--noise-ablation needs --setting graphical (the geometric noise has no model to leave out)")
    variants = make_variants(
        args.methods, planner, args.gammas, args.deltas, args.evals_sweep, noise_ablation=args.noise_ablation
    )
    print(f"bodyschema experiment: {len(variants)} variants x {args.reps} repetitions -> {args.out}", file=sys.stderr)
    t0 = time.perf_counter()
    from bodyschema.executors import ExecutorError

    try:
        rows = run_experiment(
            run, variants, args.reps, args.workers, refine=args.refine, executor=args.executor, address=args.address
        )
    except ExecutorError as exc:
        raise CliError(str(exc)) from None
    wall = time.perf_counter() - t0
    summary = save_results(rows, args.out, run, variants, plots=not args.no_plots)
    print(format_summary(summary))
    print(f"wall time {wall:.1f} s; results in {args.out}")
    return 0


def register(sub: Any) -> None:
    cal = sub.add_parser("calibrate", help="one end-to-end calibration in-process; prints the result")
    cal.add_argument("--method", choices=METHOD_CHOICES, default="ucsal")
    _add_run_options(cal)
    cal.add_argument("--out", type=Path, default=None, help="write the run (run.json) into this folder")
    from bodyschema.commands.datasets import add_dataset_options

    add_dataset_options(cal)
    cal.set_defaults(handler=cmd_calibrate)

    exp = sub.add_parser("experiment", help="the Table 5.2 protocol over methods and parameter sweeps")
    exp.add_argument("--methods", type=methods, default=list(METHOD_CHOICES))
    exp.add_argument("--reps", type=int, default=50, help="repetitions per variant (Table 5.2: 50)")
    exp.add_argument("--gammas", type=lambda s: csv_list(float, s), default=[], help="UCSAL gamma sweep")
    exp.add_argument("--deltas", type=lambda s: csv_list(float, s), default=[], help="CCSAL delta sweep")
    exp.add_argument("--evals-sweep", type=lambda s: csv_list(int, s), default=[], help="AL budget sweep")
    exp.add_argument(
        "--workers", type=int, default=None, help="processes, or Ray actors (default: the cores, or the cluster's)"
    )
    exp.add_argument(
        "--executor", choices=("local", "ray"), default="local", help="where the runs execute (ray: a Ray cluster)"
    )
    exp.add_argument("--address", default=None, help="--executor ray: the cluster to join (default: start one here)")
    exp.add_argument("--out", type=Path, default=Path("results/experiment"))
    exp.add_argument("--no-plots", action="store_true")
    exp.add_argument("--refine", action="store_true", help="also report the batch-refined error of each run")
    exp.add_argument(
        "--noise-ablation", action="store_true", help="graphical: add Table 5.3's Naive EKF and Naive AL variants"
    )
    _add_run_options(exp)
    exp.set_defaults(handler=cmd_experiment)
