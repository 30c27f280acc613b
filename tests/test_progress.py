"""Progress: one helper (``harvester.app.progress``) for every long job: a tqdm bar on a
terminal, plain periodic lines elsewhere, log lines whole above the bar; and
``harvester evaluate``'s output on a terminal and in a pipe, its workers' logs in files."""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pexpect
import pytest

from harvester.app.progress import Progress, log_stream
from harvester.logs import configure_logging, get_logger

REPO = Path(__file__).resolve().parents[1]
EVALUATE_ONE = ["evaluate", "--scenes", "1", "--policy", "none", "--workers", "1"]


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_plain_lines_at_each_tenth_or_every_30_s_with_rate_and_time_left():
    out, clock = io.StringIO(), FakeClock()
    bar = Progress(200, "evaluate", "scenes", stream=out, clock=clock)
    for i in range(1, 201):
        clock.t += 50.0  # 1.2 scenes/min
        bar.update(picked=f"{i / 2:.1f} %")
    bar.close()
    lines = out.getvalue().splitlines()
    # a line per 30 s here (every scene: 50 s apart), the rate and time left in each
    assert len(lines) == 200
    assert lines[36] == "evaluate: 37/200 scenes, 1.2 scenes/min, 2 h 16 min left, picked 18.5 %"
    assert lines[-1] == "evaluate: 200/200 scenes, 1.2 scenes/min, took 2 h 47 min, picked 100.0 %"
    # fast steps: one line per tenth, not per step; the time left in seconds or minutes
    out, clock = io.StringIO(), FakeClock()
    with Progress(50, "train", "steps", stream=out, clock=clock) as bar:
        for _ in range(50):
            clock.t += 0.5
            bar.update(loss="0.123")
    lines = out.getvalue().splitlines()
    assert len(lines) == 10
    assert lines[0] == "train: 5/50 steps, 2.0 steps/s, 22 s left, loss 0.123"
    assert lines[-1] == "train: 50/50 steps, 2.0 steps/s, took 25 s, loss 0.123"


def test_plain_lines_of_an_unknown_total_and_a_total_that_changes():
    out, clock = io.StringIO(), FakeClock()
    with Progress(None, "harvest", "attempts", stream=out, clock=clock) as bar:
        clock.t += 10.0
        bar.update(picked=0)  # under 30 s: no line yet
        clock.t += 25.0
        bar.update(picked=1)
        assert out.getvalue() == "harvest: 2 attempts, 3.4 attempts/min, picked 1\n"
        bar.total = 4
        clock.t += 5.0
        bar.update(0)  # nothing new: no line
        clock.t += 80.0
        bar.update(picked=1)
    assert out.getvalue().splitlines()[1:] == [
        "harvest: 3/4 attempts, 1.5 attempts/min, 40 s left, picked 1"]


def test_iterating_counts_each_item_once_it_is_done():
    out, clock = io.StringIO(), FakeClock()
    bar = Progress(3, "accuracy", "frames", stream=out, clock=clock)
    seen = []
    tracked = bar.track([7, 8, 9])
    assert len(tracked) == 3
    for x in tracked:
        seen.append((x, bar.n))
        clock.t += 60.0
    assert seen == [(7, 0), (8, 1), (9, 2)] and bar.n == 3
    assert out.getvalue().splitlines()[-1] == "accuracy: 3/3 frames, 1.0 frames/min, took 3 min"


def test_terminal_bar_on_stderr_and_log_lines_whole_above_it(capsys):
    configure_logging("console", "info", log_stream())
    with Progress(3, "job", "items", tty=True) as bar:
        bar.update()
        get_logger("t").warning("gripper_fault", reason="ir_stuck")
        bar.write("a note")
        bar.update(2, picked="50.0 %")
    captured = capsys.readouterr()
    assert captured.out == ""
    err = captured.err
    assert "job: 100%" in err and "3/3 [" in err and "picked 50.0 %" in err
    segments = re.split(r"[\r\n]", err)
    (log,) = [s for s in segments if "gripper_fault" in s]
    assert re.match(r"\d{4}-\d\d-\d\dT", log) and "reason=ir_stuck" in log and "job" not in log
    assert "a note" in segments


def _scene(job):
    """A scene without a harvest: one attempt, picked."""
    from harvester.app.evaluation.harvest import AttemptResult

    return [AttemptResult(seed=job.seed, policy=job.policy, success=True, failure_reason=None,
                          failure_stage=None, obstacles={"bottom": 0, "central": 0, "top": 0},
                          stage_success={}, manipulation_time_s=1.0, damaged=0)]


def _scene_with_an_error(job):
    get_logger("fake").error("arm_fault", seed=job.seed, code=7)
    return _scene(job)


def test_worker_errors_surface_as_console_lines_and_their_logs_are_kept(
        monkeypatch, tmp_path, capsys):
    from harvester.app.cli import main
    from harvester.app.evaluation import harvest

    monkeypatch.setattr(harvest, "_run_scene", _scene_with_an_error)
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    assert main(EVALUATE_ONE) == 0
    err = capsys.readouterr().err
    assert '{"' not in err
    (line,) = [x for x in err.splitlines() if "arm_fault" in x]
    assert line.startswith("none seed 1: ") and "[error    ] arm_fault" in line
    assert "code=7" in line
    (kept,) = [x for x in err.splitlines() if x.startswith("worker logs (1 error): ")]
    folder = Path(kept.split(": ", 1)[1])
    assert folder.parent == tmp_path
    (rec,) = [json.loads(x) for x in (folder / "none-seed1.jsonl").read_text().splitlines()]
    assert rec["event"] == "arm_fault" and rec["level"] == "error"
    # the main process logs to stderr again afterwards
    get_logger("t").warning("after")
    assert "after" in capsys.readouterr().err


def test_without_errors_the_temporary_log_folder_goes(monkeypatch, tmp_path, capsys):
    from harvester.app.cli import main
    from harvester.app.evaluation import harvest

    monkeypatch.setattr(harvest, "_run_scene", _scene)
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    assert main(EVALUATE_ONE) == 0
    err = capsys.readouterr().err
    assert "worker logs" not in err and list(tmp_path.iterdir()) == []
    assert "evaluate: 1/1 scenes" in err and "none picked 100.0 %" in err


@pytest.mark.slow
def test_evaluate_on_a_terminal_shows_one_bar_and_no_json(tmp_path):
    """A real scene in a pseudo-terminal (about 12 s): a bar with its total and time left,
    the warnings of the worker in its log file, not on the screen."""
    child = pexpect.spawn(sys.executable, ["-m", "harvester.app.cli", *EVALUATE_ONE],
                          cwd=str(tmp_path), env={**os.environ, "COLUMNS": "120"},
                          encoding="utf-8", timeout=90, dimensions=(40, 120))
    child.expect(pexpect.EOF)
    child.close()
    screen = child.before
    assert child.exitstatus == 0, screen[-2000:]
    assert re.search(r"evaluate: +100%\|.*\| 1/1 \[\d\d:\d\d<00:00", screen), screen[-2000:]
    assert '{"' not in screen
    assert "whole-process success" in screen  # the report, on stdout


@pytest.mark.slow
def test_evaluate_in_a_pipe_prints_plain_lines_and_out_gets_the_worker_logs(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "harvester.app.cli", *EVALUATE_ONE,
                           "--out", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stderr.splitlines()
    assert re.fullmatch(r"evaluate: 1/1 scenes, [\d.]+ scenes/(s|min), took \d+ s, "
                        r"none picked [\d.]+ %", lines[1]), lines
    assert "\r" not in proc.stderr and '{"' not in proc.stderr
    assert f"worker logs: {out / 'worker-logs'}" in lines
    (log,) = (out / "worker-logs").iterdir()
    assert log.name == "none-seed1.jsonl"
    records = [json.loads(x) for x in log.read_text().splitlines()]
    events = {r["event"] for r in records}
    assert {"detected", "target_chosen"} <= events  # logging.level info, in the file
    assert "whole-process success" in proc.stdout
