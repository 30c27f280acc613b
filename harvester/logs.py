"""Structured logging with structlog: JSON lines for the daemon, readable in a terminal."""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import structlog

_LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
}


def configure_logging(
    fmt: str = "auto", level: str = "info", stream: IO[str] | None = None
) -> None:
    """Configure structlog. ``fmt`` is ``"json"``, ``"console"`` or ``"auto"`` (console when
    ``stream`` is a terminal). Logs go to ``stream`` (default stderr, so that a command's
    own output on stdout stays clean)."""
    out = stream if stream is not None else sys.stderr
    if fmt == "auto":
        fmt = "console" if getattr(out, "isatty", lambda: False)() else "json"
    if fmt not in ("json", "console"):
        raise ValueError(f"log format must be json, console or auto, got {fmt!r}")
    if level not in _LEVELS:
        raise ValueError(f"log level must be one of {', '.join(_LEVELS)}, got {level!r}")
    renderer: structlog.typing.Processor = (
        structlog.processors.JSONRenderer()
        if fmt == "json"
        else structlog.dev.ConsoleRenderer(colors=False)
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS[level]),
        logger_factory=structlog.PrintLoggerFactory(out),
        cache_logger_on_first_use=False,
    )


@contextmanager
def kept_logging() -> Iterator[None]:
    """The logging set-up as it is now comes back after the block."""
    before = structlog.get_config()
    try:
        yield
    finally:
        structlog.configure(**before)


@contextmanager
def logging_to_file(path: str | Path, level: str = "info") -> Iterator[Path]:
    """JSON lines to the new file ``path`` while the block runs (a worker process's log);
    the set-up before it comes back after."""
    path = Path(path)
    with open(path, "w", encoding="utf-8") as f, kept_logging():
        configure_logging("json", level, f)
        yield path


def errors_in(path: str | Path) -> list[dict[str, Any]]:
    """The records of level ``error`` or ``critical`` in a JSON-lines log (none when the
    file is missing; lines that are not JSON objects are skipped)."""
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return []
    out = []
    for line in text.splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and rec.get("level") in ("error", "critical"):
            out.append(rec)
    return out


def console_line(record: dict[str, Any]) -> str:
    """A JSON log record as the console renderer writes it."""
    return str(structlog.dev.ConsoleRenderer(colors=False)(None, "", dict(record)))


def get_logger(name: str) -> structlog.typing.FilteringBoundLogger:
    return structlog.get_logger(name)
