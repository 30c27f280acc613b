"""The step-through debug mode: driven through a pseudo-terminal on the simulated robot,
and its prompt on real hardware (no motion without a 'go')."""

from __future__ import annotations

import io
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pexpect
import pytest

from harvester.app.debug import Debugger, state_names
from harvester.perception.overlay import TARGET_COLOUR
from harvester.records import AttemptStore, Outcome
from states.actions import StageAbort, StopRequested

ROOT = Path(__file__).resolve().parents[1]
PROMPT = r"\(harvester\) "


def _send(child: pexpect.spawn, line: str) -> str:
    child.sendline(line)
    child.expect(PROMPT)
    return child.before


def test_debug_steps_breaks_prints_saves_aborts_and_quits(tmp_path):
    config = tmp_path / "debug.toml"
    config.write_text('[harvest]\nmax_attempts = 2\n[logging]\nlevel = "warning"\n')
    db = tmp_path / "h.db"
    child = pexpect.spawn(
        sys.executable,
        [
            "-m",
            "harvester.app.cli",
            "--config",
            str(config),
            "debug",
            "--db",
            str(db),
            "--pictures",
            str(tmp_path),
        ],
        cwd=str(ROOT),
        env={**os.environ, "TERM": "dumb"},
        encoding="utf-8",
        timeout=120,
        dimensions=(60, 200),
    )
    try:
        child.expect(PROMPT)
        assert "before state idle" in child.before
        assert "before state detect" in _send(child, "step")
        assert "no state 'nowhere'" in _send(child, "break nowhere")
        assert "breakpoint at align" in _send(child, "break align")
        out = _send(child, "continue")
        assert "breakpoint: align" in out and "before state align (attempt 1)" in out
        # The target, its four-layer block grid and the policy's plan are shown.
        assert "target: centre" in out and "policy: paper" in out
        for layer in ("layer 1 (top)", "layer 4 (bottom)", "waypoints (arm frame, mm):"):
            assert layer in out
        out = _send(child, "print")
        assert "state: align" in out and "history: idle > detect > align" in out
        assert _send(child, "print attempt.record_id").strip().endswith("1")
        assert "no field" in _send(child, "print attempt.nothing")
        out = _send(child, "step")
        assert "before a motion in align" in out and "next motion:" in out
        out = _send(child, "save")
        saved = Path(out.split("picture saved:")[1].split()[0])
        assert saved.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        # Beside it, the camera view (the last frame, full size) with the target drawn over.
        camera = Path(out.split("camera view saved:")[1].split()[0])
        assert camera == saved.with_name(saved.stem + "-camera.png")
        view = cv2.cvtColor(cv2.imread(str(camera)), cv2.COLOR_BGR2RGB)
        assert view.shape == (720, 1280, 3)
        assert np.all(view == TARGET_COLOUR, axis=2).sum() > 100
        out = _send(child, "abort")
        assert "aborting the attempt safely" in out and "before state abort" in out
        out = _send(child, "continue")  # the abort's retreat, then the next attempt
        assert "before state align (attempt 2)" in out
        child.sendline("quit")
        child.expect(pexpect.EOF)
        assert "stopping safely" in child.before
    finally:
        child.close()
    assert child.exitstatus == 0
    with AttemptStore(db) as store:
        first, second = store.attempts()
    assert first.outcome is Outcome.FAILURE and first.failure_reason == "operator_abort"
    assert second.outcome is Outcome.INTERRUPTED and second.failure_stage == "before"


def _ctx(stopping: bool = False) -> SimpleNamespace:
    return SimpleNamespace(
        policy=SimpleNamespace(name="paper"),
        devices=SimpleNamespace(name="serial:/dev/ttyUSB0"),
        attempt=SimpleNamespace(record_id=7, plan=None, target=None),
        stopping=stopping,
    )


def _hardware(commands: str) -> tuple[Debugger, io.StringIO]:
    out = io.StringIO()
    dbg = Debugger(hardware=True, stdin=io.StringIO(commands), stdout=out)
    dbg.show = lambda: None  # the views need a real context; the prompt is what is tested
    return dbg, out


PATH = np.array([[0.0, 0.4, 0.1], [0.0, 0.4, 0.2]])


def test_on_real_hardware_no_motion_starts_without_go():
    dbg, out = _hardware("step\ncontinue\ngo\n")
    dbg.before_motion(_ctx(), PATH)  # returns only after 'go'
    text = out.getvalue()
    assert text.count("on real hardware a motion starts only with 'go'") == 2
    assert "type 'go' to start this motion" in text


def test_on_real_hardware_continue_still_stops_before_every_motion():
    dbg, _ = _hardware("continue\n")
    dbg.on_enter("align", _ctx())
    assert dbg.mode == "continue"
    dbg.stdin = io.StringIO("go\n")
    dbg.before_motion(_ctx(), PATH)
    assert dbg.pauses == 2  # the motion paused although continuing


def test_on_real_hardware_quit_stops_and_the_retreat_waits_for_go_too():
    dbg, out = _hardware("quit\n")
    with pytest.raises(StopRequested):
        dbg.before_motion(_ctx(), PATH)
    assert dbg.stop.is_set() and dbg.mode == "quit"
    dbg.stdin = io.StringIO("go\n")
    dbg.before_motion(_ctx(stopping=True), PATH)  # the safe retreat: after a go
    assert "type 'go' to start the safe retreat" in out.getvalue()
    dbg.stdin = io.StringIO("")  # no engineer any more: the retreat is refused
    with pytest.raises(StopRequested):
        dbg.before_motion(_ctx(stopping=True), PATH)


def test_abort_raises_a_stage_abort_only_during_an_attempt():
    dbg, out = _hardware("abort\n")
    dbg.state = "separate.bottom_push"
    with pytest.raises(StageAbort) as exc:
        dbg.before_motion(_ctx(), PATH)
    assert exc.value.reason.value == "operator_abort"
    ctx = _ctx()
    ctx.attempt = None
    dbg.stdin = io.StringIO("abort\ngo\n")
    dbg.before_motion(ctx, PATH)
    assert "no attempt under way to abort" in out.getvalue()


def test_breakpoints_take_parents_and_short_child_names():
    dbg, _ = _hardware("")
    dbg._break("separate")
    dbg._break("drag")
    assert dbg.breakpoints == {"separate", "separate.drag"}
    assert dbg._hit("separate.upward_zigzag") and not dbg._hit("align")
    assert {"interrupted", "separate.bottom_push", "done"} <= set(state_names())
    dbg._clear("drag")
    assert dbg.breakpoints == {"separate"}
