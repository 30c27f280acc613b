"""Trajectory executor against a recording fake arm and a fake clock (no real sleeping)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import ruckig
from fakes.devices import FakeClock, RecordingArm, pick_path

from harvester.config import ArmConfig, MotionConfig
from harvester.hardware import Arm
from harvester.motion.executor import SOURCES, CycleInfo, StopSource, TrajectoryExecutor
from harvester.motion.scara import ScaraKinematics
from harvester.motion.trajectory import JointTrajectory, MotionLimits, TrajectoryPlanner

KIN = ScaraKinematics.from_config(ArmConfig())
MOTION = MotionConfig()
LIMITS = MotionLimits.from_config(MOTION)
PERIOD = 1.0 / MOTION.control_rate_hz
TOL = 1.01


@pytest.fixture(scope="module", params=[0.001, 0.0], ids=["blended", "stop-at-corners"])
def traj(request) -> JointTrajectory:
    """The pick path as planned by default (corners blended within 1 mm) and stopping at
    every corner: every executor test runs on both."""
    motion = dataclasses.replace(MOTION, blend_tolerance=request.param)
    return TrajectoryPlanner.from_config(motion, KIN).plan(pick_path())


def make(traj: JointTrajectory, **kw) -> tuple[RecordingArm, FakeClock, TrajectoryExecutor]:
    clock = FakeClock()
    arm = RecordingArm(traj.start_position, clock, **kw)
    assert isinstance(arm, Arm)
    return arm, clock, TrajectoryExecutor(arm, MOTION, clock=clock, sleep=clock.sleep)


def assert_stream_within_limits(arm: RecordingArm, start: np.ndarray) -> None:
    """The streamed setpoints, and finite differences of them, stay within the limits."""
    q = np.vstack((start, arm.positions()))
    v = np.vstack((np.zeros(3), arm.velocities()))
    a = np.vstack((np.zeros(3), arm.accelerations()))
    assert np.all(np.abs(v) <= TOL * LIMITS.joint_velocity)
    assert np.all(np.abs(a) <= TOL * LIMITS.joint_acceleration)
    jerk = np.diff(a, axis=0) / PERIOD
    assert np.all(np.abs(jerk) <= TOL * LIMITS.joint_jerk)
    fd_v = np.diff(q, axis=0) / PERIOD
    assert np.all(np.abs(fd_v) <= TOL * LIMITS.joint_velocity)
    fd_a = np.diff(fd_v, axis=0) / PERIOD
    assert np.all(np.abs(fd_a) <= TOL * LIMITS.joint_acceleration)


def test_streams_the_whole_trajectory_at_the_control_rate(traj) -> None:
    arm, _, ex = make(traj)
    seen: list[CycleInfo] = []
    result = ex.execute(traj, monitor=lambda info: seen.append(info))
    assert result.completed and result.source is StopSource.COMPLETED and result.reason is None
    n = len(traj.sample_at_rate(MOTION.control_rate_hz).time) - 1
    assert result.cycles == len(arm.setpoints) == n == len(seen)
    expected = traj.sample_at_rate(MOTION.control_rate_hz)
    np.testing.assert_allclose(arm.positions(), expected.position[1:], atol=1e-12)
    np.testing.assert_allclose(arm.velocities()[-1], 0.0, atol=1e-12)
    np.testing.assert_allclose(result.final_point, pick_path()[-1], atol=1e-9)
    # one setpoint per period on the (fake) clock, no deadline missed
    times = np.array([s.time for s in arm.setpoints])
    np.testing.assert_allclose(np.diff(times), PERIOD, atol=1e-9)
    assert result.deadline_misses == 0
    assert result.elapsed == pytest.approx(n * PERIOD)
    assert seen[0].index == 1 and seen[0].time == pytest.approx(PERIOD)
    np.testing.assert_allclose(seen[5].point, KIN.fk(seen[5].setpoint), atol=1e-12)
    assert arm.stop_calls == 0
    assert_stream_within_limits(arm, traj.start_position)


def _moving_index(traj: JointTrajectory, what: str = "speed") -> int:
    """A cycle index where the arm moves fastest, or accelerates / jerks hardest while
    moving."""
    smp = traj.sample_at_rate(MOTION.control_rate_hz)
    usage = {
        "speed": np.abs(smp.velocity) / LIMITS.joint_velocity,
        "acceleration": np.abs(smp.acceleration) / LIMITS.joint_acceleration,
        "jerk": np.abs(smp.jerk) / LIMITS.joint_jerk,
    }[what]
    moving = (np.abs(smp.velocity) / LIMITS.joint_velocity).max(axis=1) > 0.2
    return int(np.argmax(np.where(moving, usage.max(axis=1), -1.0))) + 1


@pytest.mark.parametrize("when", ["speed", "acceleration", "jerk"])
def test_monitor_stop_decelerates_within_limits_and_ends_at_rest(traj, when) -> None:
    arm, _, ex = make(traj)
    stop_at = _moving_index(traj, when)

    def monitor(info: CycleInfo) -> str | None:
        return "berry_lost" if info.index == stop_at else None

    result = ex.execute(traj, monitor=monitor)
    assert not result.completed
    assert result.source is StopSource.MONITOR and result.reason == "berry_lost"
    assert result.stop_time == pytest.approx((stop_at - 1) * PERIOD)
    braking = arm.setpoints[stop_at - 1:]
    assert len(braking) > 3  # a ramp, not an instantaneous halt
    np.testing.assert_allclose(braking[-1].velocity, 0.0, atol=1e-9)
    np.testing.assert_allclose(braking[-1].acceleration, 0.0, atol=1e-9)
    # it moved on while braking and stopped there
    before = arm.setpoints[stop_at - 2].position
    moved = np.linalg.norm(KIN.fk(braking[-1].position) - KIN.fk(before))
    assert moved > 1e-4
    np.testing.assert_allclose(result.final_setpoint, braking[-1].position)
    np.testing.assert_allclose(result.final_point, KIN.fk(braking[-1].position))
    np.testing.assert_allclose(result.final_state.velocity, 0.0, atol=1e-9)
    assert_stream_within_limits(arm, traj.start_position)
    assert arm.stop_calls == 0


def test_fault_stops_smoothly(traj) -> None:
    stop_at = _moving_index(traj)
    arm, _, ex = make(traj, fault_after=stop_at)
    result = ex.execute(traj)
    assert result.source is StopSource.FAULT and result.reason == "overcurrent_joint2"
    assert len(arm.setpoints) > stop_at + 3
    np.testing.assert_allclose(arm.setpoints[-1].velocity, 0.0, atol=1e-9)
    assert_stream_within_limits(arm, traj.start_position)


def test_estop_sends_nothing_more(traj) -> None:
    stop_at = _moving_index(traj)
    arm, _, ex = make(traj, estop_after=stop_at)
    result = ex.execute(traj)
    assert result.source is StopSource.ESTOP and not result.completed
    assert len(arm.setpoints) == stop_at
    assert arm.stop_calls == 0
    assert result.final_state.estop


def test_estop_during_braking_ends_the_stop(traj) -> None:
    stop_at = _moving_index(traj)
    arm, _, ex = make(traj, fault_after=stop_at, estop_after=stop_at + 3)
    result = ex.execute(traj)
    assert result.source is StopSource.ESTOP and "overcurrent" in result.reason
    assert len(arm.setpoints) == stop_at + 3


def test_monitor_that_raises_still_stops_smoothly(traj) -> None:
    arm, _, ex = make(traj)

    def monitor(info: CycleInfo) -> str | None:
        if info.index == 40:
            raise RuntimeError("sensor unplugged")
        return None

    result = ex.execute(traj, monitor=monitor)
    assert result.source is StopSource.MONITOR_ERROR and "sensor unplugged" in result.reason
    np.testing.assert_allclose(arm.setpoints[-1].velocity, 0.0, atol=1e-9)
    assert_stream_within_limits(arm, traj.start_position)


def test_hardware_error_asks_the_drive_to_stop(traj) -> None:
    arm, _, ex = make(traj, fail_after=30)
    result = ex.execute(traj)
    assert result.source is StopSource.HARDWARE_ERROR and "serial link lost" in result.reason
    assert arm.stop_calls == 1
    assert len(arm.setpoints) == 30


def test_deadline_misses_are_counted_and_the_schedule_recovers(traj) -> None:
    arm, _, ex = make(traj, slow_cycles={10: 1.5 * PERIOD, 20: 3.5 * PERIOD})
    result = ex.execute(traj)
    assert result.completed
    assert result.deadline_misses == 2
    assert result.worst_lateness == pytest.approx(2.5 * PERIOD)
    times = np.array([s.time for s in arm.setpoints])
    # after the long overrun the next cycles are spaced one period again (no burst)
    np.testing.assert_allclose(np.diff(times[22:40]), PERIOD, atol=1e-9)


def test_refuses_to_start_away_from_the_trajectory(traj) -> None:
    clock = FakeClock()
    arm = RecordingArm(traj.start_position + np.array([0.0, 0.01, 0.0]), clock)
    ex = TrajectoryExecutor(arm, MOTION, clock=clock, sleep=clock.sleep)
    with pytest.raises(ValueError, match=r"joint 2 is off by 0\.01000"):
        ex.execute(traj)
    assert arm.setpoints == []


def test_does_not_start_when_faulted_or_estopped(traj) -> None:
    arm, _, ex = make(traj, fault_after=0)
    assert ex.execute(traj).source is StopSource.FAULT
    arm2, _, ex2 = make(traj, estop_after=0)
    assert ex2.execute(traj).source is StopSource.ESTOP
    assert arm.setpoints == [] and arm2.setpoints == []


def test_stop_uses_ruckig_online_without_waypoints(traj, monkeypatch, capfd) -> None:
    calls = {"update": 0}

    class SpyRuckig(ruckig.Ruckig):
        def update(self, inp, out):  # type: ignore[no-untyped-def]
            calls["update"] += 1
            assert len(inp.intermediate_positions) == 0
            assert inp.control_interface == ruckig.ControlInterface.Velocity
            return super().update(inp, out)

    monkeypatch.setattr(ruckig, "Ruckig", SpyRuckig)
    arm, _, ex = make(traj)
    capfd.readouterr()
    result = ex.execute(traj, monitor=lambda info: "stop" if info.index == 50 else None)
    assert result.source is StopSource.MONITOR
    assert calls["update"] == len(arm.setpoints) - 49
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_sources_are_an_enum_with_the_logged_names() -> None:
    assert SOURCES[:6] == (
        "completed", "monitor", "monitor_error", "fault", "estop", "hardware_error"
    )
    assert SOURCES == tuple(s.value for s in StopSource)
    assert StopSource("setpoint_refused") is StopSource.SETPOINT_REFUSED


class NanArm(RecordingArm):
    """Reports a non-finite joint ``what`` (position or velocity) once ``after`` setpoints
    were sent."""

    def __init__(self, *args, what: str = "position", after: int = 0, **kw) -> None:
        super().__init__(*args, **kw)
        self.what, self.after = what, after

    def read_state(self):  # type: ignore[no-untyped-def]
        state = super().read_state()
        if len(self.setpoints) < self.after:
            return state
        bad = getattr(state, self.what).copy()
        bad[1] = np.nan
        return dataclasses.replace(state, **{self.what: bad})


@pytest.mark.parametrize("what", ["position", "velocity"])
def test_refuses_to_start_on_a_non_finite_joint_state(traj, what) -> None:
    clock = FakeClock()
    arm = NanArm(traj.start_position, clock, what=what)
    ex = TrajectoryExecutor(arm, MOTION, clock=clock, sleep=clock.sleep)
    result = ex.execute(traj)
    assert arm.setpoints == [] and arm.stop_calls == 0
    assert not result.completed and result.source is StopSource.FAULT
    assert f"joint {what} is not finite" in result.reason
    assert result.cycles == 0
    np.testing.assert_allclose(result.final_setpoint, traj.start_position)


def test_a_non_finite_joint_state_while_moving_brakes_smoothly(traj) -> None:
    stop_at = _moving_index(traj)
    clock = FakeClock()
    arm = NanArm(traj.start_position, clock, what="velocity", after=stop_at)
    ex = TrajectoryExecutor(arm, MOTION, clock=clock, sleep=clock.sleep)
    result = ex.execute(traj)
    assert result.source is StopSource.FAULT and "not finite" in result.reason
    assert len(arm.setpoints) > stop_at + 3  # a ramp from the last setpoint taken
    np.testing.assert_allclose(arm.setpoints[-1].velocity, 0.0, atol=1e-9)
    assert_stream_within_limits(arm, traj.start_position)


class RefusingArm(RecordingArm):
    """``send_setpoint`` raises ``error`` (not a ``HardwareError``, e.g. a driver's own
    limit check) on the calls numbered in ``refuse`` (0-based); a refused setpoint is not
    taken."""

    def __init__(self, *args, refuse: set[int], error: Exception, **kw) -> None:
        super().__init__(*args, **kw)
        self.refuse, self.error, self.calls = refuse, error, 0

    def send_setpoint(self, position, velocity, acceleration) -> None:  # type: ignore[no-untyped-def]
        call, self.calls = self.calls, self.calls + 1
        if call in self.refuse:
            raise self.error
        super().send_setpoint(position, velocity, acceleration)


def test_a_refused_setpoint_brakes_smoothly_from_the_last_one_taken(traj) -> None:
    stop_at = _moving_index(traj)
    clock = FakeClock()
    error = ValueError("setpoint velocity[1] 9.9 exceeds the limit 2.0")
    arm = RefusingArm(traj.start_position, clock, refuse={stop_at}, error=error)
    ex = TrajectoryExecutor(arm, MOTION, clock=clock, sleep=clock.sleep)
    result = ex.execute(traj)
    assert not result.completed and result.source is StopSource.SETPOINT_REFUSED
    assert "ValueError" in result.reason and "exceeds the limit" in result.reason
    assert result.stop_time == pytest.approx(stop_at * PERIOD)
    assert len(arm.setpoints) > stop_at + 3  # a ramp, not an instantaneous halt
    np.testing.assert_allclose(arm.setpoints[-1].velocity, 0.0, atol=1e-9)
    np.testing.assert_allclose(arm.setpoints[-1].acceleration, 0.0, atol=1e-9)
    np.testing.assert_allclose(result.final_setpoint, arm.setpoints[-1].position)
    assert_stream_within_limits(arm, traj.start_position)
    assert arm.stop_calls == 0


def test_a_refused_braking_setpoint_asks_the_drive_to_stop(traj) -> None:
    stop_at = _moving_index(traj)
    clock = FakeClock()
    arm = RefusingArm(
        traj.start_position, clock, refuse={stop_at, stop_at + 3}, error=KeyError("bad")
    )
    ex = TrajectoryExecutor(arm, MOTION, clock=clock, sleep=clock.sleep)
    result = ex.execute(traj)
    assert result.source is StopSource.SETPOINT_REFUSED and "while stopping" in result.reason
    assert arm.stop_calls == 1
    assert len(arm.setpoints) == stop_at + 2


def test_a_blended_path_brakes_smoothly_from_any_point() -> None:
    """Braking from every 10th control cycle of the blended pick path: each stop is a ramp
    within the limits that ends at rest, wherever on the rounded corners it starts."""
    blended = TrajectoryPlanner.from_config(MOTION, KIN).plan(pick_path())
    starts, durations = blended.segment_start_times, blended.profiles.duration
    assert MOTION.blend_tolerance > 0
    assert np.any(starts[1:] < starts[:-1] + durations[:-1] - 1e-6)  # corners do overlap
    n = len(blended.sample_at_rate(MOTION.control_rate_hz).time) - 1
    for stop_at in range(2, n, 10):
        arm, _, ex = make(blended)
        result = ex.execute(blended, monitor=lambda info, k=stop_at: (
            "berry_lost" if info.index == k else None))
        assert not result.completed and result.reason == "berry_lost"
        np.testing.assert_allclose(arm.setpoints[-1].velocity, 0.0, atol=1e-9)
        np.testing.assert_allclose(arm.setpoints[-1].acceleration, 0.0, atol=1e-9)
        assert_stream_within_limits(arm, blended.start_position)
