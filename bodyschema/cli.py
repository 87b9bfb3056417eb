"""The ``bodyschema`` command line: calibrate, experiment, derive-dh.

Bad arguments end with one line on stderr and exit status 2 before any work starts.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from bodyschema import adaptation
from bodyschema.calibration import RunConfig, repetition_wear
from common import robots
from common.changes import Change, add_change_arguments, change_from_args, change_settings
from common.noise import MarkerNoise
from common.runtime import ConfigError, write_text_atomic
from common.truth import MAX_WEAR_DEG, MAX_WEAR_MM, run_wear
from components.estimator.core import ESTIMATORS, EKFConfig
from components.planner.core import Method, PlannerConfig

METHOD_CHOICES = ("random", "al", "ucsal", "ccsal")


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _csv_list(kind: type, text: str) -> list[Any]:
    try:
        values = [kind(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of {kind.__name__}, got {text!r}") from None
    return values


def _methods(text: str) -> list[str]:
    methods = [t.strip() for t in text.split(",") if t.strip()]
    bad = [m for m in methods if m not in METHOD_CHOICES]
    if bad or not methods:
        raise argparse.ArgumentTypeError(f"methods must be among {','.join(METHOD_CHOICES)}, got {text!r}")
    return methods


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--robot",
        default=None,
        choices=sorted(robots.MODELS),
        help="true robot model (default thesis; urdf if graphical)",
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
        choices=("shaped", "isotropic"),
        default="shaped",
        help="graphical: the vision's covariance: the fitted shape (depth along the line of sight, lever arm) "
        "or the thesis's isotropic (4.4)",
    )
    p.add_argument(
        "--visibility",
        choices=("detection", "geometry"),
        default="detection",
        help="graphical: the planner's visibility prediction (detection table over the pose's uncertainty, "
        "or the thesis's hard thresholds)",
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bodyschema", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    cal = sub.add_parser("calibrate", help="one end-to-end calibration in-process; prints the result")
    cal.add_argument("--method", choices=METHOD_CHOICES, default="ucsal")
    _add_run_options(cal)
    cal.add_argument("--out", type=Path, default=None, help="write the run (run.json) into this folder")

    rpt = sub.add_parser("report", help="summary of a run: errors, residuals, parameters, identifiability")
    rpt.add_argument("run", type=Path, help="run folder or run.json (calibrate --out), or an estimator checkpoint")
    rpt.add_argument("--out", type=Path, default=None, help="where report.md and report.png go (default: beside)")

    exp_ = sub.add_parser("export", help="write the calibrated model: DH table, iKin block, URDF (checked)")
    exp_.add_argument("run", type=Path)
    exp_.add_argument("--out", type=Path, default=None, help="default: <run folder>/export")
    exp_.add_argument("--online", action="store_true", help="export the online estimate instead of the refined")

    exp = sub.add_parser("experiment", help="the Table 5.2 protocol over methods and parameter sweeps")
    exp.add_argument("--methods", type=_methods, default=list(METHOD_CHOICES))
    exp.add_argument("--reps", type=int, default=50, help="repetitions per variant (Table 5.2: 50)")
    exp.add_argument("--gammas", type=lambda s: _csv_list(float, s), default=[], help="UCSAL gamma sweep")
    exp.add_argument("--deltas", type=lambda s: _csv_list(float, s), default=[], help="CCSAL delta sweep")
    exp.add_argument("--evals-sweep", type=lambda s: _csv_list(int, s), default=[], help="AL budget sweep")
    exp.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    exp.add_argument("--out", type=Path, default=Path("results/experiment"))
    exp.add_argument("--no-plots", action="store_true")
    exp.add_argument("--refine", action="store_true", help="also report the batch-refined error of each run")
    exp.add_argument(
        "--noise-ablation", action="store_true", help="graphical: add Table 5.3's Naive EKF and Naive AL variants"
    )
    _add_run_options(exp)

    up = sub.add_parser("up", help="run compose.yaml's services as local processes and print the result")
    up.add_argument("--compose", type=Path, default=Path("compose.yaml"))
    up.add_argument("--data-dir", type=Path, default=Path("results/up"), help="stands in for the /data volume")
    up.add_argument("--port", type=int, default=7447, help="loopback port of the stand-in router")
    up.add_argument("--samples", type=int, default=None)
    up.add_argument("--seed", type=int, default=None)
    up.add_argument("--method", choices=METHOD_CHOICES, default=None)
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
        "--credentials", type=Path, default=None, help="folder from `bodyschema credentials` (default: fresh)"
    )

    adaptation.add_parser(sub)

    rec = sub.add_parser("record", help="record every message under a prefix to an MCAP file")
    rec.add_argument("file", type=Path)
    rec.add_argument("--connect", action="append", default=None, help="Zenoh endpoint (default tcp/127.0.0.1:7447)")
    rec.add_argument("--prefix", default="bodyschema/icub")
    rec.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    add_auth_arguments(rec)

    rep = sub.add_parser("replay", help="run one component alone against a recording and compare its outputs")
    rep.add_argument("file", type=Path)
    rep.add_argument("--component", required=True, choices=("simulator", "vision", "estimator", "planner"))
    rep.add_argument("--connect", action="append", default=None, help="also publish its outputs via this endpoint")
    rep.add_argument("--tolerance", type=float, default=1e-9, help="largest allowed difference from the recording")
    add_auth_arguments(rep)

    vfit = sub.add_parser(
        "visibility-fit", help="graphical: fit the planner's marker detection table to rendered frames"
    )
    vfit.add_argument("--frames", type=int, default=1500)
    vfit.add_argument("--seed", type=int, default=9100, help="default 9100: not a seed of the tests")
    vfit.add_argument("--out", type=Path, default=None, help="default: the model committed with the code")
    vfit.add_argument(
        "--views", type=Path, default=None, help="CSV of the rendered views: written, or read if it exists"
    )
    vis = sub.add_parser("vision-accuracy", help="graphical: vision error vs truth over rendered frames + noise fit")
    vis.add_argument("--frames", type=int, default=500)
    vis.add_argument("--seed", type=int, default=0)
    vis.add_argument("--out", type=Path, default=Path("results/vision"))
    vis.add_argument("--picture", type=Path, default=None, help="where the annotated example frame goes")
    vis.add_argument(
        "--eyes", choices=("right", "both"), default="right", help="both: stereo against mono on the same frames"
    )

    flt = sub.add_parser("faults", help="kill each component and the router at random moments; print the table")
    flt.add_argument("--samples", type=int, default=50)
    flt.add_argument("--kills", type=int, default=5, help="kills per run")
    flt.add_argument("--seeds", type=lambda s: _csv_list(int, s), default=[0], help="one run per seed and target")
    flt.add_argument("--port", type=int, default=17900)

    cred = sub.add_parser("credentials", help="make fresh Zenoh passwords for every user and the router")
    cred.add_argument("dir", type=Path, nargs="?", default=Path("secrets"))

    bench = sub.add_parser("bench", help="speed and memory figures against their targets and baselines")
    bench.add_argument("--full", action="store_true", help="also the protocol-sized figures (minutes)")
    bench.add_argument("--out", type=Path, default=Path("results/bench.json"))

    der = sub.add_parser("derive-dh", help="derive the URDF right arm's DH table with Pinocchio and check it")
    der.add_argument("--check", type=int, default=1000, help="random configurations for the check")
    der.add_argument("--write", action="store_true", help="store it as the 'urdf' robot model")
    return parser


def add_auth_arguments(p: argparse.ArgumentParser) -> None:
    """How a tool authenticates to the router, as the components do (flags, else the environment)."""
    p.add_argument("--credentials", type=Path, default=None, help="folder from `bodyschema credentials`")
    p.add_argument("--user", default=None, help="Zenoh user (default: observer; replay: the component)")
    p.add_argument("--password-file", default=None, help="file holding the password (or BODYSCHEMA_PASSWORD)")


def _tool_session(args: argparse.Namespace, endpoints: list[str], user: str) -> Any:
    """A tool's Zenoh session: ``--user`` / ``BODYSCHEMA_USER`` (default ``user``), its password from
    ``--password-file``, ``--credentials DIR/<user>.secret``, ``BODYSCHEMA_PASSWORD_FILE`` or
    ``BODYSCHEMA_PASSWORD``; without any, no authentication (a router without it)."""
    from common.runtime import open_session

    name = args.user or os.environ.get("BODYSCHEMA_USER") or user
    password_file = args.password_file or os.environ.get("BODYSCHEMA_PASSWORD_FILE")
    if password_file is None and args.credentials is not None:
        password_file = str(args.credentials / f"{name}.secret")
    settings = {"mode": "client", "connect": endpoints, "listen": [], "user": name, "password_file": password_file}
    return open_session(settings, name)


def add_wear_arguments(p: argparse.ArgumentParser) -> None:
    """The rendered arm's wear (graphical setting): worn by default, as a real arm is."""
    p.add_argument(
        "--no-wear", action="store_true", help="graphical: render the nominal URDF arm (the thesis's nominal = truth)"
    )
    p.add_argument("--wear-seed", type=int, default=None, help="graphical: the wear's seed (default: --seed, + rep)")
    p.add_argument(
        "--wear-mm", type=float, default=2.0, help=f"joint-origin error per axis, up to +-mm (<= {MAX_WEAR_MM:g})"
    )
    p.add_argument("--wear-deg", type=float, default=1.0, help=f"... and +-deg (<= {MAX_WEAR_DEG:g})")
    p.add_argument(
        "--eyes",
        choices=("right", "left", "both"),
        default="right",
        help="graphical: which eyes see the hand (right: the thesis's mono; both: stereo, the joint PnP)",
    )


def _configs(args: argparse.Namespace, method: str) -> tuple[RunConfig, PlannerConfig]:
    try:
        planner = PlannerConfig(
            method=cast(Method, method),
            max_evals=args.evals,
            criterion=args.criterion,
            optimizer=args.optimizer,
            penalty_a=args.penalty_a,
            penalty_b=args.penalty_b,
        )
        if args.gamma is not None:
            planner = replace(planner, gamma=args.gamma)
        if args.delta is not None:
            planner = replace(planner, delta=args.delta)
        run = RunConfig(
            robot=args.robot or ("urdf" if args.setting == "graphical" else "thesis"),
            setting=args.setting,
            occlusion=not args.no_occlusion,
            occlusion_length=args.occlusion_length,
            visibility=args.visibility,
            marker_noise=MarkerNoise()
            if args.vision_noise == "shaped"
            else MarkerNoise(los_share=1 / 3, normal_share=1 / 3),
            wear=not args.no_wear,
            wear_seed=args.wear_seed,
            wear_mm=args.wear_mm,
            wear_deg=args.wear_deg,
            eyes=args.eyes,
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
        print(f"  the arm changed: {_change_line(run.change)} (errors against the arm at each sample)")
    if args.out:
        from common import runfile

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
        args.out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.out / "run.json", json.dumps(runfile.to_json(record)) + "\n")
        print(f"  run written to {args.out / 'run.json'}")
    return 0


def _load_run(path: Path) -> object:
    from common import runfile

    try:
        return runfile.load(path)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _change_line(change: Change) -> str:
    d = change.describe()
    return f"{d['kind']} {d['parameter']} {d['magnitude']:g} {d['unit']} from sample {d['at']} (seed {d['seed']})"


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
    rows = run_experiment(run, variants, args.reps, args.workers, refine=args.refine)
    wall = time.perf_counter() - t0
    summary = save_results(rows, args.out, run, variants, plots=not args.no_plots)
    print(format_summary(summary))
    print(f"wall time {wall:.1f} s; results in {args.out}")
    return 0


def cmd_derive_dh(args: argparse.Namespace) -> int:
    from common import urdf_dh

    if args.check < 1:
        raise CliError("--check must be >= 1")
    try:
        arm = urdf_dh.PinocchioArm()
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    derived = urdf_dh.derive_dh(arm, n_check=args.check)
    print(f"URDF chain root_link -> {urdf_dh.HAND_FRAME} as base transform + 7 DH links")
    print(
        f"  DH FK vs Pinocchio at {derived.n_check} random configurations: max position error "
        f"{derived.max_pos_err_m:.2e} m, max rotation error {derived.max_rot_err_rad:.2e} rad"
    )
    print("  differences from Table 4.1 (mm / deg):")
    for name, a, b, diff in urdf_dh.compare_tables(robots.thesis_model().x, derived.x):
        print(f"    {name:8s} table {a:11.5f}  urdf {b:11.5f}  diff {diff:+.5f}")
    base_diff = derived.base @ np.linalg.inv(robots.ikin_base())
    print(f"  base transform vs iKin's: translation {np.linalg.norm(base_diff[:3, 3]) * 1000:.4f} mm")
    if args.write:
        urdf_dh.write_model(derived)
        print(f"  written to {robots.URDF_MODEL_FILE}")
    return 0


def cmd_visibility_fit(args: argparse.Namespace) -> int:
    from bodyschema.visibility import fit_detection
    from common.detection import DETECTION_FILE

    if not 10 <= args.frames <= 100_000:
        raise CliError("--frames must be in 10..100000")
    model, info = fit_detection(args.frames, args.seed, args.views)
    out = args.out or DETECTION_FILE
    write_text_atomic(out, json.dumps({**model.to_json(), "fit": info}, indent=1) + "\n")
    print(f"bodyschema visibility-fit: {info['markers']} marker views in {args.frames} frames -> {out}")
    print(f"  {model.views} views facing the eye; not found, by cause: {info.get('unfound_facing', '(from file)')}")
    for b in info["calibration"]:
        span = f"{b['lo']:.1f}-{b['hi']:.1f}"
        print(f"  predicted {span}: {b['n']:5d} views, predicted {b['predicted']:.2f}, found {b['observed']:.2f}")
    return 0


def cmd_vision_accuracy(args: argparse.Namespace) -> int:
    from bodyschema.vision_accuracy import format_summary, run

    if not 1 <= args.frames <= 1_000_000:
        raise CliError(f"--frames must be in 1..1000000, not {args.frames}")
    if args.eyes == "both":
        from bodyschema import stereo_accuracy

        print(stereo_accuracy.format_summary(stereo_accuracy.run(args.frames, args.out, args.seed)))
        print(f"results in {args.out}")
        return 0
    summary = run(args.frames, args.out, args.seed, args.picture)
    print(format_summary(summary))
    print(f"results in {args.out}")
    return 0


def cmd_up(args: argparse.Namespace) -> int:
    from bodyschema import up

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
        overrides.update(up.GEOMETRIC)  # the fast option: Table 4.3 noise on the thesis arm's pose
    elif args.setting == "graphical":
        overrides.update(BODYSCHEMA_SETTING="graphical", BODYSCHEMA_ROBOT="urdf")  # the rendered arm
    try:  # the setting the run will have: the flag's, else compose.yaml's (the rendered system)
        composed = up.services_from_compose(up.load_compose(args.compose), "tcp/127.0.0.1:0", args.data_dir, overrides)
        setting = next(s.environment for s in composed if s.name == "planner").get("BODYSCHEMA_SETTING", "geometric")
    except (up.ComposeError, StopIteration) as exc:
        raise CliError(str(exc) or "the compose file has no planner service") from None
    if args.eyes != "right":
        if setting != "graphical":
            raise CliError("--eyes needs the graphical setting")
        overrides["BODYSCHEMA_EYES"] = args.eyes  # the simulator renders them, the vision fuses, the planner predicts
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
    )
    if args.wear_seed is not None:
        sim_env["BODYSCHEMA_WEAR_SEED"] = str(args.wear_seed)
    try:
        compose = up.load_compose(args.compose)
        services = up.services_from_compose(compose, "tcp/127.0.0.1:0", args.data_dir, overrides)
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
            ),
            "change": change,
        }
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
        )
    except (up.ComposeError, StopIteration, ValueError) as exc:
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
        print(f"  the arm changed: {_change_line(change)} (after: against the arm at the last sample)")
    return 0


def cmd_faults(args: argparse.Namespace) -> int:
    from bodyschema.faults import fault_table

    if args.samples < 4 or not 1 <= args.kills < args.samples - 2:
        raise CliError("need --samples >= 4 and 1 <= --kills < samples - 2")
    print(fault_table(args.samples, args.kills, tuple(args.seeds), args.port))
    return 0


def cmd_credentials(args: argparse.Namespace) -> int:
    from common import access

    for path in access.make_credentials(args.dir):
        print(f"wrote {path}")
    print("keep this folder out of version control; compose.yaml and bodyschema up --credentials read it")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from bodyschema.bench import format_table, run_bench

    figures = run_bench(args.full, args.out)
    print(format_table(figures))
    print(f"written to {args.out}")
    return 0


def cmd_record(args: argparse.Namespace) -> int:

    from bodyschema.recording import LiveRecorder
    from common.runtime import Shutdown

    endpoints = args.connect or ["tcp/127.0.0.1:7447"]
    session = _tool_session(args, endpoints, "observer")
    shutdown = Shutdown()
    shutdown.install()
    recorder = LiveRecorder(session, args.prefix, args.file)
    print(f"recording {args.prefix}/** to {args.file} (Ctrl-C to stop)", file=sys.stderr)
    shutdown.event.wait(args.duration)
    count = recorder.close()
    session.close()
    print(f"recorded {count} messages to {args.file}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from bodyschema import recording
    from components.estimator.node import DEFAULTS as EST
    from components.planner.node import DEFAULTS as PLAN
    from components.simulator.node import DEFAULTS as SIM
    from components.vision.node import DEFAULTS as VIS

    try:
        rec = recording.read_recording(args.file)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    defaults = {"estimator": EST, "planner": PLAN, "simulator": SIM, "vision": VIS}[args.component]
    settings = {**defaults, **{k: v for k, v in rec.settings.items() if k in defaults}}
    for key in ("seed", "samples"):
        settings[key] = int(settings[key])
    publish = None
    session = None
    if args.connect:  # its outputs go out as the component's own user (the ACL lets it publish them)
        session = _tool_session(args, args.connect, args.component)
        publish = session.put
    try:
        report = recording.replay(rec, args.component, settings, publish)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        if session is not None:
            session.close()
    print(
        f"replay {args.component}: {report.inputs} inputs -> {report.outputs} outputs; compared {report.compared} "
        f"with the recording: max |difference| {report.max_abs_diff:.3g}; missing {report.missing or 'none'}"
    )
    ok = report.ok(args.tolerance)
    if report.empty:
        print(f"  the recording holds no inputs for the {args.component} (nothing to compare)")
        return 0
    print("  equal to the recording within" if ok else "  DIFFERS from the recording beyond", f"{args.tolerance:g}")
    return 0 if ok else 1


COMPONENTS = ("simulator", "vision", "estimator", "planner")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in COMPONENTS:
        # `bodyschema estimator ...` is `python -m components.estimator ...`
        import importlib

        node = importlib.import_module(f"components.{argv[0]}.node")
        return int(node.main(argv[1:]))
    parser = build_parser()
    parser.epilog = f"components: bodyschema {{{','.join(COMPONENTS)}}} [options] runs one component"
    args = parser.parse_args(argv)
    handlers = {
        "calibrate": cmd_calibrate,
        "experiment": cmd_experiment,
        "vision-accuracy": cmd_vision_accuracy,
        "visibility-fit": cmd_visibility_fit,
        "derive-dh": cmd_derive_dh,
        "up": cmd_up,
        "record": cmd_record,
        "report": cmd_report,
        "bench": cmd_bench,
        "credentials": cmd_credentials,
        "faults": cmd_faults,
        "export": cmd_export,
        "replay": cmd_replay,
        "adaptation": adaptation.run,
    }
    try:
        return handlers[args.command](args)
    except (CliError, ConfigError) as exc:
        print(f"bodyschema {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C, or up's SIGTERM / SIGHUP (what it started is stopped)
        print(f"bodyschema {args.command}: {'stopped by ' + str(exc) if str(exc) else 'interrupted'}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
