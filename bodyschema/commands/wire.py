"""``record`` a running system to MCAP, ``replay`` one component against a recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from bodyschema.commands.common import (
    CliError,
    add_auth_arguments,
    tool_session,
)


def cmd_record(args: argparse.Namespace) -> int:

    from bodyschema.recording import LiveRecorder
    from common.runtime import Shutdown

    endpoints = args.connect or ["tcp/127.0.0.1:7447"]
    session = tool_session(args, endpoints, "observer")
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
    from common.settings import (
        CommonSettings,
        EstimatorSettings,
        PlannerSettings,
        SimulatorSettings,
        VisionSettings,
        defaults,
        typed,
    )

    try:
        rec = recording.read_recording(args.file)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    schemas: dict[str, type[CommonSettings]] = {
        "estimator": EstimatorSettings,
        "planner": PlannerSettings,
        "simulator": SimulatorSettings,
        "vision": VisionSettings,
    }
    schema = schemas[args.component]
    base = defaults(schema)  # the component's own DEFAULTS
    overrides = _key_values(args.set)
    unknown = sorted(set(overrides) - set(base))
    if unknown:
        raise CliError(f"--set: the {args.component} has no settings {unknown}")
    given = recording.replay_settings(rec, overrides)
    try:
        settings = typed({**base, **{k: v for k, v in given.items() if k in base}}, schema)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    publish = None
    session = None
    if args.connect:  # its outputs go out as the component's own user (the ACL lets it publish them)
        session = tool_session(args, args.connect, args.component)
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


def _key_values(pairs: list[str] | None) -> dict[str, str]:
    out = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise CliError(f"--set {pair!r}: expected KEY=VALUE")
        out[key.strip().replace("-", "_")] = value
    return out


def register(sub: Any) -> None:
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
    rep.add_argument(
        "--set",
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help="a setting the recording lacks or one to override (e.g. seed=3, method=al)",
    )
    add_auth_arguments(rep)
    rec.set_defaults(handler=cmd_record)
    rep.set_defaults(handler=cmd_replay)
