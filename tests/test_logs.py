"""Structured logs: JSON lines when asked (the daemon), filtered by level."""

from __future__ import annotations

import io
import json

import pytest

from harvester.logs import configure_logging, get_logger


def test_json_lines_and_level_filter():
    out = io.StringIO()
    configure_logging("json", "info", out)
    log = get_logger("test")
    log.debug("hidden")
    log.info("attempt_started", target=3, centre=[0.1, 0.4, 0.3])
    (line,) = out.getvalue().splitlines()
    rec = json.loads(line)
    assert rec["event"] == "attempt_started" and rec["target"] == 3 and rec["level"] == "info"
    assert "timestamp" in rec


def test_console_is_readable_and_auto_picks_json_off_a_terminal():
    out = io.StringIO()
    configure_logging("console", "debug", out)
    get_logger("t").warning("gripper_fault", reason="ir_stuck")
    text = out.getvalue()
    assert "gripper_fault" in text and "reason=ir_stuck" in text
    out = io.StringIO()
    configure_logging("auto", "info", out)
    get_logger("t").info("x")
    json.loads(out.getvalue())


def test_bad_settings():
    with pytest.raises(ValueError, match="log format"):
        configure_logging("xml")
    with pytest.raises(ValueError, match="log level"):
        configure_logging("json", "loud")
