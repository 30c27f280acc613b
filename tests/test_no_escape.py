"""Nothing a state's work raises escapes the harvest machine mid-attempt, and the arm ends
safe (DESIGN.md secs. 6 and 10, ``states.machine``): an attempt error (a bad camera frame)
aborts the attempt and retreats; a refused setpoint and an unexpected exception (a bug) end
in ``fault`` with the arm stopped; every attempt is recorded with a named reason."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import structlog
from fakes.cycle import Sphere, rig
from structlog.testing import capture_logs

from harvester.config import Config
from harvester.records import AttemptStore, Outcome
from states import machine as machine_module
from states.context import Context
from states.machine import HarvestMachine
from states.policies import get_policy

CONFIG = Config()
SAFE_Z = CONFIG.harvest.safe_z


def make(tmp_path, spheres=None, **kw):
    r = rig(spheres or [Sphere(np.array([0.0, 0.40, 0.30]), 0.015)], CONFIG, **kw)
    store = AttemptStore(tmp_path / "h.db", clock=r.world.clock)
    run = store.start_run("fake", "paper")
    ctx = Context.create(
        CONFIG, r.devices, get_policy("paper"), store, run, structlog.get_logger()
    )
    return r, store, HarvestMachine(ctx)


def compact(history: list[str]) -> list[str]:
    out: list[str] = []
    for s in history:
        if not out or out[-1] != s:
            out.append(s)
    return out


def short_frames(camera, bad: set[int]) -> None:
    """The camera's captures numbered in ``bad`` (1-based) come one row short."""
    capture = camera.capture

    def wrapped():
        frame = capture()
        if camera.captures in bad:
            return dataclasses.replace(frame, rgb=frame.rgb[:-1], depth=frame.depth[:-1])
        return frame

    camera.capture = wrapped


def test_a_frame_one_row_short_during_align_aborts_and_retreats(tmp_path) -> None:
    r, store, m = make(tmp_path)
    short_frames(r.camera, {2})  # 1: detect; 2: align's re-localisation
    assert m.run() == "done"
    assert compact(m.ctx.history) == ["idle", "detect", "align", "abort", "detect", "unload"]
    (rec,) = store.attempts()
    assert rec.outcome is Outcome.FAILURE
    assert rec.failure_reason == "bad_frame" and rec.failure_stage == "before"
    assert rec.stages["whole"].outcome is Outcome.FAILURE
    assert SAFE_Z <= m.ctx.travel_height() < 0.30 - 0.015  # below the berry's bottom
    assert r.arm.tool()[2] <= m.ctx.travel_height() + 1e-6  # retreated below the canopy
    assert r.gripper.opening == 1.0
    assert m.ctx.fault is None and m.ctx.attempt is None


def test_a_bad_frame_in_detect_is_a_fault_not_an_escape(tmp_path) -> None:
    r, store, m = make(tmp_path)
    short_frames(r.camera, {1})
    assert m.run() == "fault"
    assert "FrameError" in m.ctx.fault and "detect" in m.ctx.fault
    assert store.attempts() == []  # no attempt had started
    assert r.arm.stops == 1


def test_an_unexpected_exception_mid_attempt_is_a_recorded_fault(tmp_path) -> None:
    r, store, m = make(tmp_path)

    def broken_cut() -> None:
        raise ZeroDivisionError("a bug in the cutter code")

    r.gripper.cut = broken_cut
    with capture_logs() as logs:
        assert m.run() == "fault"
    assert m.ctx.history[-2:] == ["cut", "fault"]
    (rec,) = store.attempts()
    assert rec.outcome is Outcome.FAILURE and rec.ended_at is not None
    assert rec.failure_reason == "controller_error" and rec.failure_stage == "whole"
    assert "ZeroDivisionError" in m.ctx.fault and "cut" in m.ctx.fault
    assert r.arm.stops == 1  # the arm was told to stop
    (event,) = [e for e in logs if e["event"] == "controller_error"]
    assert event["state"] == "cut" and isinstance(event["exc_info"], ZeroDivisionError)
    # an explicit reset clears it, as for any fault
    m.reset()
    assert m.state == "idle" and m.ctx.fault is None and m.ctx.fault_reason is None


def test_an_exception_while_streaming_still_stops_the_arm(tmp_path) -> None:
    """The arm driver itself raises something unexpected mid-motion (not a HardwareError),
    and again when the fault state reads it: the fault state still asks it to stop and
    records the attempt."""
    r, store, m = make(tmp_path)
    read = r.arm.read_state

    def flaky():
        if r.arm.setpoints > 200:
            raise RuntimeError("driver bug: bad telemetry parse")
        return read()

    r.arm.read_state = flaky
    assert m.run() == "fault"
    (rec,) = store.attempts()
    assert rec.outcome is Outcome.FAILURE and rec.failure_reason == "controller_error"
    assert "RuntimeError" in m.ctx.fault
    assert r.arm.stops >= 1


def test_a_trigger_the_state_does_not_have_is_a_fault(tmp_path, monkeypatch) -> None:
    _, store, m = make(tmp_path)
    monkeypatch.setitem(machine_module.STAGES, "cut", lambda ctx: "no_such_trigger")
    assert m.run() == "fault"
    (rec,) = store.attempts()
    assert rec.failure_reason == "controller_error"
    assert "no_such_trigger" in m.ctx.fault


class RefusingArm:
    """Wraps the fake arm: ``send_setpoint`` raises ``ValueError`` (a driver's own limit
    check) from the ``after``-th call on."""

    def __init__(self, arm, after: int) -> None:
        self.arm, self.after, self.calls = arm, after, 0

    def __call__(self, position, velocity, acceleration) -> None:
        self.calls += 1
        if self.calls > self.after:
            raise ValueError("setpoint velocity over the driver's limit")
        type(self.arm).send_setpoint(self.arm, position, velocity, acceleration)


@pytest.mark.parametrize("after", [150, 10_000_000])
def test_a_refused_setpoint_mid_attempt_ends_in_fault_with_the_arm_stopped(
    tmp_path, after
) -> None:
    r, store, m = make(tmp_path)
    refusing = RefusingArm(r.arm, after)
    r.arm.send_setpoint = refusing
    final = m.run()
    (rec,) = store.attempts()
    if after > refusing.calls:  # never refused: the control run
        assert final == "done" and rec.outcome is Outcome.SUCCESS
        return
    assert final == "fault"
    assert rec.outcome is Outcome.FAILURE and rec.failure_reason == "driver_fault"
    assert "setpoint refused" in m.ctx.fault and "ValueError" in m.ctx.fault
    assert r.arm.stops >= 1  # braking refused too: the drive was asked to stop
