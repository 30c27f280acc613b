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


def test_a_file_log_for_a_block_then_the_set_up_before(tmp_path):
    from harvester.logs import console_line, errors_in, logging_to_file

    out = io.StringIO()
    configure_logging("console", "info", out)
    path = tmp_path / "w.jsonl"
    with logging_to_file(path, "warning"):
        log = get_logger("w")
        log.info("hidden")
        log.warning("attempt_aborted", reason="berry_lost")
        log.error("arm_fault", code=7)
    get_logger("t").info("back")
    assert "back" in out.getvalue() and "arm_fault" not in out.getvalue()
    records = [json.loads(x) for x in path.read_text().splitlines()]
    assert [r["event"] for r in records] == ["attempt_aborted", "arm_fault"]
    path.write_text(path.read_text() + "not json\n")
    (error,) = errors_in(path)
    assert error["code"] == 7 and errors_in(tmp_path / "missing.jsonl") == []
    line = console_line(error)
    assert line.startswith(error["timestamp"]) and "[error    ] arm_fault" in line
    assert "code=7" in line and '{"' not in line


def test_log_options_before_the_command_override_the_configuration(tmp_path, capsys):
    from harvester.app.cli import main

    (tmp_path / "c.toml").write_text('[logging]\nformat = "console"\nlevel = "info"\n')
    assert main(["--config", str(tmp_path / "c.toml"), "--log-format", "json",
                 "--log-level", "warning", "config", "show"]) == 0
    out = capsys.readouterr().out
    assert 'format = "json"' in out and 'level = "warning"' in out
    log = get_logger("t")  # and the command's logs follow them, on stderr
    log.info("hidden")
    log.warning("shown", n=1)
    (line,) = capsys.readouterr().err.splitlines()
    assert json.loads(line)["event"] == "shown"
