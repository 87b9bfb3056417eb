"""``view``: a live run (as the ``observer`` user) or an MCAP recording, shown with Rerun."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

from bodyschema.commands.common import CliError, add_auth_arguments, tool_session
from common.robots import canonical_robot

_FOLDERS: list[tempfile.TemporaryDirectory[str]] = []  # removed at exit (TemporaryDirectory's finalizer)


def make_view(robot: str, seed: int, save: Path | None, serve: int | None, spawn: bool, truth_error: Any = None) -> Any:
    """A :class:`bodyschema.view.RunView` over the sinks asked for, with the robot's description."""
    try:
        from bodyschema import view
    except ImportError as exc:
        raise CliError(f"the viewer needs rerun-sdk ({exc.name} is missing): pip install rerun-sdk") from None
    from common import run_start

    if save is None and serve is None and not spawn:
        raise CliError("nothing to show the run on: give --save FILE.rrd, --serve PORT or --spawn")
    if save is not None and save.suffix != ".rrd":
        raise CliError(f"--save {save}: a Rerun recording ends in .rrd")
    try:
        chain = run_start.draw_start(robot, seed, 0).robot  # the description: base, tool, joint names
    except (KeyError, ValueError) as exc:
        raise CliError(f"robot {robot!r}: {exc}") from None
    try:
        rec = view.open_stream(save, serve, spawn)
    except Exception as exc:  # Rerun raises its own types for a port in use or a viewer it cannot start
        raise CliError(f"cannot open the viewer: {exc}") from None
    try:
        # Rerun's loaders read the URDF and its meshes in the background, so the folder lives until the
        # process ends (each call used to leave one under /tmp).
        folder = tempfile.TemporaryDirectory(prefix="bodyschema-view-")
        _FOLDERS.append(folder)
        urdf = view.viewer_urdf(Path(folder.name), robot)
    except ValueError as exc:
        raise CliError(f"robot {robot!r}: {exc}") from None
    return view.RunView(rec, chain, truth_error, urdf, view.viewer_base_link(robot))


def cmd_view(args: argparse.Namespace) -> int:
    from bodyschema import view

    if args.recording is not None:
        from bodyschema.recording import read_recording

        try:
            rec = read_recording(args.recording)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        robot = args.robot or str(rec.settings.get("robot", "urdf"))
        save = args.save
        if save is None and args.serve is None and not args.spawn:
            save = args.recording.with_suffix(".rrd")
        run_view = make_view(robot, 0, save, args.serve, args.spawn)
        count = view.convert(rec.messages, run_view)
        view.finish(run_view.rec)
        print(
            f"{count} messages of {args.recording} shown ({run_view.garbage} ignored)"
            + (f"; saved {save}" if save else "")
        )
        return 0
    from common.runtime import Shutdown

    run_view = make_view(args.robot or "urdf", 0, args.save, args.serve, args.spawn)
    endpoints = args.connect or ["tcp/127.0.0.1:7447"]
    session = tool_session(args, endpoints, "observer")
    shutdown = Shutdown()
    shutdown.install()
    live = view.LiveView(session, args.prefix, run_view)
    print(f"viewing {args.prefix}/** (Ctrl-C to stop)", file=sys.stderr)
    shutdown.event.wait(args.duration)
    live.close()
    session.close()
    view.finish(run_view.rec)
    print(f"{live.fed} messages shown ({run_view.garbage} ignored)" + (f"; saved {args.save}" if args.save else ""))
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("view", help="show a live run or an MCAP recording in Rerun (arm, images, estimate, curves)")
    p.add_argument("recording", type=Path, nargs="?", default=None, help="an MCAP file from `record` or `up --record`")
    p.add_argument("--connect", action="append", default=None, help="Zenoh endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--prefix", default="bodyschema/icub")
    p.add_argument(
        "--robot", type=canonical_robot, default=None, help="robot description (default: the recording's, else urdf)"
    )
    p.add_argument("--save", type=Path, default=None, help="write a Rerun recording (.rrd)")
    p.add_argument("--serve", type=int, default=None, metavar="PORT", help="serve the web viewer on PORT")
    p.add_argument("--spawn", action="store_true", help="start the native Rerun viewer (needs a display)")
    p.add_argument("--duration", type=float, default=None, help="live: stop after this many seconds")
    add_auth_arguments(p)
    p.set_defaults(handler=cmd_view)
