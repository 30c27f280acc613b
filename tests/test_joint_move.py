"""Joint-interpolated travel moves (``harvester.motion.joint_move``): ends, limits on dense
samples, heights between the ends, the tool derivatives, braking from any point, and the
travel height the controller chooses."""

from __future__ import annotations

import numpy as np
import pytest
from fakes.devices import FakeClock, RecordingArm
from hypothesis import given, settings
from hypothesis import strategies as st

from harvester.config import ArmConfig, MotionConfig
from harvester.motion.executor import TrajectoryExecutor
from harvester.motion.scara import ScaraKinematics, UnreachableError
from harvester.motion.trajectory import MotionLimits, TrajectoryPlanner
from states.detect import travel_height

KIN = ScaraKinematics.from_config(ArmConfig())
MOTION = MotionConfig()
LIMITS = MotionLimits.from_config(MOTION)
PLANNER = TrajectoryPlanner.from_config(MOTION, KIN)
PERIOD = 1.0 / MOTION.control_rate_hz

#: A long travel below the plants, from one side of the bench to the other.
A = np.array([-0.297, 0.409, 0.143])
B = np.array([0.156, 0.409, 0.202])

points = st.tuples(st.floats(-0.35, 0.35), st.floats(0.25, 0.50), st.floats(0.05, 0.40))


def test_a_joint_move_runs_from_rest_to_rest_between_its_ends() -> None:
    move = PLANNER.plan_joint(KIN.ik(A), B)
    smp = move.sample(np.array([0.0, move.duration]))
    np.testing.assert_allclose(smp.position[0], KIN.ik(A), atol=1e-12)
    np.testing.assert_allclose(smp.point[-1], B, atol=1e-9)
    np.testing.assert_allclose(smp.velocity, 0.0, atol=1e-9)
    np.testing.assert_allclose(smp.acceleration, 0.0, atol=1e-9)


def test_the_long_travel_is_faster_than_the_straight_line() -> None:
    """Only the joint limits bind; the straight line's 1-D profile must respect the worst
    joint jerk anywhere on the line (1.48 s against 1.00 s here)."""
    joint = PLANNER.plan_joint(KIN.ik(A), B).duration
    line = PLANNER.plan(np.array([A, B])).duration
    assert joint == pytest.approx(1.000, abs=0.005)
    assert line > 1.4 * joint


@settings(max_examples=40, deadline=None)
@given(points, points)
def test_every_joint_limit_holds_and_the_height_stays_between_the_ends(a, b) -> None:
    a, b = np.array(a), np.array(b)
    try:
        q0 = KIN.ik(a)
        move = PLANNER.plan_joint(q0, b)
    except UnreachableError:
        return
    smp = move.sample_at_rate(1000.0)
    m = MOTION.limit_margin * (1 + 1e-9)
    assert np.all(np.abs(smp.velocity) <= m * LIMITS.joint_velocity + 1e-12)
    assert np.all(np.abs(smp.acceleration) <= m * LIMITS.joint_acceleration + 1e-9)
    assert np.all(np.abs(smp.jerk) <= m * LIMITS.joint_jerk + 1e-6)
    assert np.all(KIN.within_limits_many(smp.position))
    z = smp.point[:, 2]
    assert z.min() >= min(a[2], b[2]) - 1e-9 and z.max() <= max(a[2], b[2]) + 1e-9


def test_the_tool_derivatives_are_those_of_the_tool_points() -> None:
    move = PLANNER.plan_joint(KIN.ik(A), B)
    t, h = np.linspace(0.05, move.duration - 0.05, 30), 1e-5
    s, up, down = move.sample(t), move.sample(t + h), move.sample(t - h)
    np.testing.assert_allclose((up.point - down.point) / (2 * h), s.cartesian_velocity,
                               atol=1e-7)
    np.testing.assert_allclose(
        (up.cartesian_velocity - down.cartesian_velocity) / (2 * h), s.cartesian_acceleration,
        atol=1e-6)


def test_an_unreachable_goal_is_refused() -> None:
    with pytest.raises(UnreachableError):
        PLANNER.plan_joint(KIN.ik(A), np.array([0.9, 0.9, 0.2]))


def test_a_joint_move_brakes_smoothly_from_any_point() -> None:
    """Braking from every 10th control cycle: a ramp within the limits that ends at rest."""
    move = PLANNER.plan_joint(KIN.ik(A), B)
    n = len(move.sample_at_rate(MOTION.control_rate_hz).time) - 1
    for stop_at in range(2, n, 10):
        clock = FakeClock()
        arm = RecordingArm(move.start_position, clock)
        ex = TrajectoryExecutor(arm, MOTION, clock=clock, sleep=clock.sleep)
        result = ex.execute(move, monitor=lambda info, k=stop_at: (
            "berry_lost" if info.index == k else None))
        assert not result.completed and result.reason == "berry_lost"
        np.testing.assert_allclose(arm.setpoints[-1].velocity, 0.0, atol=1e-9)
        np.testing.assert_allclose(arm.setpoints[-1].acceleration, 0.0, atol=1e-9)
        v = np.vstack((np.zeros(3), arm.velocities()))
        a = np.vstack((np.zeros(3), arm.accelerations()))
        assert np.all(np.abs(v) <= 1.01 * LIMITS.joint_velocity)
        assert np.all(np.abs(a) <= 1.01 * LIMITS.joint_acceleration)
        assert np.all(np.abs(np.diff(a, axis=0) / PERIOD) <= 1.01 * LIMITS.joint_jerk)


def test_a_completed_joint_move_streams_every_setpoint_to_the_goal() -> None:
    move = PLANNER.plan_joint(KIN.ik(A), B)
    clock = FakeClock()
    arm = RecordingArm(move.start_position, clock)
    result = TrajectoryExecutor(arm, MOTION, clock=clock, sleep=clock.sleep).execute(move)
    assert result.completed
    np.testing.assert_allclose(KIN.fk(arm.setpoints[-1].position), B, atol=1e-9)


@pytest.mark.parametrize(
    ("entries", "expected"),
    [
        ((0.20, 0.25, 0.166), 0.146),  # clearance below the lowest entry
        ((0.09,), 0.08),  # never below safe_z
        ((), 0.08),  # nothing detected: safe_z
        ((float("nan"), 0.30), 0.28),  # a non-finite entry is ignored
    ],
)
def test_the_travel_height_is_just_below_the_lowest_entry(entries, expected) -> None:
    assert travel_height(entries, 0.08, 0.02) == pytest.approx(expected, abs=1e-12)
