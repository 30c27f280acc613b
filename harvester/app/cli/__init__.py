"""The ``harvester`` command line: one module per command."""

from harvester.app.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
