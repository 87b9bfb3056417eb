"""The ``bodyschema`` command line: one dispatcher; each tool module registers its own sub-command.

Bad arguments end with one line on stderr and exit status 2 before any work starts.
``bodyschema <component> ...`` runs one component (``python -m components.<component> ...``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from bodyschema import adaptation
from bodyschema.commands import (
    calibrate,
    datasets,
    results,
    tools,
    up_command,
    view_command,
    visibility_map,
    vision,
    wire,
)
from bodyschema.commands.common import CliError
from common.runtime import ConfigError

COMPONENTS = ("simulator", "vision", "estimator", "planner")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bodyschema", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for module in (calibrate, datasets, results, up_command, view_command, wire, vision, visibility_map, tools):
        module.register(sub)
    adaptation.add_parser(sub)
    sub.choices["adaptation"].set_defaults(handler=adaptation.run)
    return parser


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
    try:
        return int(args.handler(args))
    except (CliError, ConfigError) as exc:
        print(f"bodyschema {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C, or up's SIGTERM / SIGHUP (what it started is stopped)
        print(f"bodyschema {args.command}: {'stopped by ' + str(exc) if str(exc) else 'interrupted'}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
