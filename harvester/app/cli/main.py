"""The ``harvester`` command line: the parser, assembled from one module per command, and
the entry point.

Every error a user can act on (a bad configuration file, a malformed argument, a database
or output path that cannot be used) is a :class:`~harvester.errors.UserError`, printed as
one line on stderr with exit status 2, never a traceback; anything else is a bug and shows
its traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence

from harvester.config import Config, load_config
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
    from harvester.app.coordinator import command as coordinator
    from harvester.app.daemon import service
    from harvester.app.ros import recorder

    return [config_cmd, plan, run, sim, evaluate, diagram, service, coordinator, debug,
            report, plot, calibrate, detector, recorder]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="harvester", description="Strawberry-harvesting robot controller."
    )
    parser.add_argument("--config", metavar="FILE", help="TOML file merged over the defaults")
    parser.add_argument("--log-format", choices=("console", "json", "auto"),
                        help="logs on stderr as readable lines or JSON lines (overrides "
                        "logging.format; auto: console on a terminal)")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"),
                        help="the least level logged (overrides logging.level)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in _command_modules():
        module.add_subcommands(sub)
    return parser


def _with_log_options(config: Config, args: argparse.Namespace) -> Config:
    """``--log-format`` and ``--log-level`` over the configuration's ``[logging]``."""
    changes = {k: v for k, v in (("format", args.log_format), ("level", args.log_level)) if v}
    if not changes:
        return config
    return dataclasses.replace(config, logging=dataclasses.replace(config.logging, **changes))


def _configure_logging(config: Config) -> None:
    """Every command's logs on stderr, whole lines above any progress bar (a command may
    set up its own: the daemon's JSON lines on stdout)."""
    from harvester.app.progress import log_stream
    from harvester.logs import configure_logging

    configure_logging(config.logging.format, config.logging.level, log_stream())


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)  # range checks of options raise a UsageError here
        config = _with_log_options(load_config(args.config), args)
        _configure_logging(config)
        return int(args.func(args, config))
    except UserError as exc:
        print(f"harvester: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
