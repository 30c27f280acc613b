"""``harvester config show``: the effective configuration as TOML."""

from __future__ import annotations

import argparse

from harvester.app.cli.options import add_config
from harvester.config import Config, config_to_toml


def _config_show(args: argparse.Namespace, config: Config) -> int:
    source = args.config or "built-in defaults"
    print(f"# effective configuration ({source})")
    print(config_to_toml(config), end="")
    return 0


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="inspect the configuration")
    config_sub = p.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    p_show = config_sub.add_parser("show", help="print the effective configuration as TOML")
    add_config(p_show)
    p_show.set_defaults(func=_config_show)
