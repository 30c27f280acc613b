"""``harvester diagram``: the harvest state machine as a Mermaid diagram, from the code."""

from __future__ import annotations

import argparse

from harvester.config import Config


def _diagram(args: argparse.Namespace, config: Config) -> int:
    from states.machine import mermaid  # the application layer may use the states package

    print(mermaid())
    return 0


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "diagram", help="print the harvest state machine as a Mermaid diagram (from the code)"
    )
    p.set_defaults(func=_diagram)
