"""The ``harvester`` command line: the parser, assembled from one module per command, and
the entry point.

Every error a user can act on (a bad configuration file, a malformed argument, a database
or output path that cannot be used) is a :class:`~harvester.errors.UserError`, printed as
one line on stderr with exit status 2, never a traceback; anything else is a bug and shows
its traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from harvester.config import load_config
from harvester.errors import EXIT_USAGE, UsageError, UserError

__all__ = ["EXIT_USAGE", "UsageError", "build_parser", "main"]


def _command_modules() -> list:
    """Each module adds its own subcommands (``add_subcommands(sub)``), in this order."""
    from harvester.app import debug, plot, report
    from harvester.app.cli import (
        calibrate,
        config_cmd,
        detector,
        diagram,
        evaluate,
        plan,
        run,
        sim,
    )
    from harvester.app.daemon import service

    return [config_cmd, plan, run, sim, evaluate, diagram, service, debug, report, plot,
            calibrate, detector]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="harvester", description="Strawberry-harvesting robot controller."
    )
    parser.add_argument("--config", metavar="FILE", help="TOML file merged over the defaults")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in _command_modules():
        module.add_subcommands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)  # range checks of options raise a UsageError here
        config = load_config(args.config)
        return int(args.func(args, config))
    except UserError as exc:
        print(f"harvester: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
