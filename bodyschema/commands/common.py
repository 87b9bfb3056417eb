"""What the sub-commands share: the user-error type, list parsing, the wear / eyes and auth options."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common.camera import DEFAULT_RENDERER, EYES, RENDERERS
from common.changes import Change
from common.truth import CAMERA_DEG, CAMERA_MM, MAX_WEAR_DEG, MAX_WEAR_MM

METHOD_CHOICES = ("random", "al", "ucsal", "ccsal")


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def csv_list(kind: type, text: str) -> list[Any]:
    try:
        values = [kind(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of {kind.__name__}, got {text!r}") from None
    return values


def check_writable(paths: list[Path]) -> None:
    """A one-line CliError where a result could not be written: checked before the runs are rendered
    (minutes), not after."""
    for path in paths:
        if not path.parent.is_dir() or not os.access(path.parent, os.W_OK):
            raise CliError(f"cannot write {path}: its folder does not exist or is not writable")


def load_csv(path: Path, what: str) -> Any:
    """A CSV of numbers under one header line as a 2-d array, or a one-line CliError naming ``what``."""
    import warnings

    import numpy as np

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty file: numpy warns, the caller's check says it in one line
            return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError) as exc:
        raise CliError(f"cannot read {what} {path}: {str(exc).splitlines()[0] if str(exc) else exc}") from None


def load_rows(path: Path, what: str, columns: tuple[str, ...], row_ok: Callable[[Any], Any]) -> Any:
    """:func:`load_csv`, then every row of ``len(columns)`` numbers passing ``row_ok`` (an array -> a mask per
    row), or a one-line CliError naming the first bad row."""
    import numpy as np

    rows = load_csv(path, what)
    if rows.size == 0 or rows.shape[1] != len(columns):
        raise CliError(f"{path}: expected rows of {len(columns)} columns ({','.join(columns)})")
    ok = np.asarray(row_ok(rows), dtype=bool)
    if not ok.all():
        raise CliError(f"{path}: row {int(np.argmin(ok)) + 2}: bad value(s)")
    return rows


def methods(text: str) -> list[str]:
    methods = [t.strip() for t in text.split(",") if t.strip()]
    bad = [m for m in methods if m not in METHOD_CHOICES]
    if bad or not methods:
        raise argparse.ArgumentTypeError(f"methods must be among {','.join(METHOD_CHOICES)}, got {text!r}")
    return methods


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
        "--camera-error-mm",
        type=float,
        default=CAMERA_MM,
        help="an arm with a camera beside it: the rendered camera off its described pose by up to +-mm per axis "
        "(part of the wear; 0: where described)",
    )
    p.add_argument("--camera-error-deg", type=float, default=CAMERA_DEG, help="... and +-deg per axis")
    p.add_argument(
        "--no-camera-estimate",
        action="store_true",
        help="an arm with a camera beside it: do not estimate the camera's pose (trust its description)",
    )
    p.add_argument(
        "--eyes",
        choices=EYES,
        default="right",
        help="graphical: which eyes see the hand (right: the thesis's mono; both: stereo, the joint PnP)",
    )
    p.add_argument(
        "--renderer",
        choices=RENDERERS,
        default=DEFAULT_RENDERER,
        help="graphical: lit (one forward pass) or sapien (its deferred pipeline: 2-3x slower, the same detection)",
    )


def add_auth_arguments(p: argparse.ArgumentParser) -> None:
    """How a tool authenticates to the router, as the components do (flags, else the environment)."""
    p.add_argument("--credentials", type=Path, default=None, help="folder from `bodyschema credentials`")
    p.add_argument("--user", default=None, help="Zenoh user (default: observer; replay: the component)")
    p.add_argument("--password-file", default=None, help="file holding the password (or BODYSCHEMA_PASSWORD)")


def tool_session(args: argparse.Namespace, endpoints: list[str], user: str) -> Any:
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


def change_line(change: Change) -> str:
    d = change.describe()
    return f"{d['kind']} {d['parameter']} {d['magnitude']:g} {d['unit']} from sample {d['at']} (seed {d['seed']})"
