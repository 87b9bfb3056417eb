"""``faults``, ``credentials``, ``bench``, ``derive-dh``: the operator's tools."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from bodyschema.commands.common import (
    CliError,
    csv_list,
)
from common import robots


def cmd_faults(args: argparse.Namespace) -> int:
    from bodyschema.faults import fault_table, stress_table

    if args.random is not None:
        if not 1 <= args.random <= 10_000 or args.samples < 8:
            raise CliError("need 1 <= --random <= 10000 and --samples >= 8")
        table = stress_table(args.random, args.samples, args.seeds[0], args.port)
        print(table)
        return 0 if " 0 hangs, 0 duplicates, 0 losses, 0 final" in table.splitlines()[0] else 1
    if args.samples < 4 or not 1 <= args.kills < args.samples - 2:
        raise CliError("need --samples >= 4 and 1 <= --kills < samples - 2")
    print(fault_table(args.samples, args.kills, tuple(args.seeds), args.port))
    return 0


def cmd_credentials(args: argparse.Namespace) -> int:
    from common import access

    robots = None
    if args.robots is not None:
        from bodyschema.fleet import robot_names

        try:
            robots = robot_names(args.robots)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    for path in access.make_credentials(args.dir, robots):
        print(f"wrote {path}")
    print("keep this folder out of version control; compose.yaml and bodyschema up --credentials read it")
    return 0


def cmd_fleet_compose(args: argparse.Namespace) -> int:
    from bodyschema.compose import ComposeError
    from bodyschema.fleet import write_fleet_deployment

    try:
        paths = write_fleet_deployment(args.compose, args.robots, args.out or Path(f"deploy/fleet-{args.robots}"))
    except (ComposeError, ValueError) as exc:
        raise CliError(str(exc)) from None
    for path in paths:
        print(f"wrote {path}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from bodyschema.bench import format_table, run_bench

    figures = run_bench(args.full, args.out)
    print(format_table(figures))
    print(f"written to {args.out}")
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


def cmd_robots(args: argparse.Namespace) -> int:
    """The robots a run may name: joints, DH parameters, how many the poses can tell apart."""
    from common.identifiability import parameter_rank

    if args.configurations < 1:
        raise CliError(f"--configurations must be >= 1, not {args.configurations}")
    try:
        models = [(name, robots.get_model(name)) for name in ([args.robot] if args.robot else robots.model_names())]
    except ValueError as exc:
        raise CliError(str(exc)) from None
    from common import dh
    from common.description import has_fixed_camera

    print("| robot | joints | DH parameters | Hayati links | identifiable | not identifiable (combinations) |")
    print("|---|---|---|---|---|---|")
    for name, model in models:
        rows = [(name, model)]
        if name not in robots.MODELS and has_fixed_camera(name):  # graphical: its camera's pose estimated too
            rows.append((f"{name} + camera", model.with_camera()))
        for label, m in rows:
            rank = parameter_rank(m, args.configurations)
            hayati = ", ".join(str(i) for i in np.flatnonzero(m.kinds == dh.HAYATI)) or "-"
            unidentifiable = ", ".join(rank.unidentifiable) or "-"
            print(f"| {label} | {m.n_joints} | {rank.n_params} | {hayati} | {rank.rank} | {unidentifiable} |")
    return 0


def register(sub: Any) -> None:
    flt = sub.add_parser("faults", help="kill each component and the router at random moments; print the table")
    flt.add_argument("--samples", type=int, default=50)
    flt.add_argument("--kills", type=int, default=5, help="kills per run")
    flt.add_argument("--seeds", type=lambda s: csv_list(int, s), default=[0], help="one run per seed and target")
    flt.add_argument("--port", type=int, default=17900)
    flt.add_argument(
        "--random",
        type=int,
        default=None,
        metavar="N",
        help="stress: N seeded schedules of 1-5 kills, one target or two at once (router included); "
        "exit 1 on any hang, duplicate, loss or differing final estimate",
    )

    cred = sub.add_parser("credentials", help="make fresh Zenoh passwords for every user and the router")
    cred.add_argument("dir", type=Path, nargs="?", default=Path("secrets"))
    cred.add_argument("--robots", type=int, default=None, help="a fleet's users (see fleet-compose)")

    fc = sub.add_parser("fleet-compose", help="write a compose file and router config for N robots, one router")
    fc.add_argument("robots", type=int)
    fc.add_argument("--compose", type=Path, default=Path("compose.yaml"), help="the one-robot file to repeat")
    fc.add_argument("--out", type=Path, default=None, help="folder (default deploy/fleet-N)")
    fc.set_defaults(handler=cmd_fleet_compose)

    bench = sub.add_parser("bench", help="speed and memory figures against their targets and baselines")
    bench.add_argument("--full", action="store_true", help="also the protocol-sized figures (minutes)")
    bench.add_argument("--out", type=Path, default=Path("results/bench.json"))

    der = sub.add_parser("derive-dh", help="derive the URDF right arm's DH table with Pinocchio and check it")
    der.add_argument("--check", type=int, default=1000, help="random configurations for the check")
    der.add_argument("--write", action="store_true", help="store it as the 'urdf' robot model")
    rob = sub.add_parser("robots", help="the robot presets: joints, DH parameters, the identifiable ones")
    rob.add_argument("robot", nargs="?", default=None, help="one preset or a description's YAML file")
    rob.add_argument("--configurations", type=int, default=200, help="random poses of the regressor")
    rob.set_defaults(handler=cmd_robots)
    flt.set_defaults(handler=cmd_faults)
    cred.set_defaults(handler=cmd_credentials)
    bench.set_defaults(handler=cmd_bench)
    der.set_defaults(handler=cmd_derive_dh)
