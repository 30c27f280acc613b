"""Helpers for the simulator tests (and the Arm contract): closed-form SCARA IK and
setpoint streaming."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from sim_drivers.robot import SimRobot


def ik(robot: SimRobot, p: np.ndarray) -> np.ndarray:
    """Joint position putting the tool point at ``p`` (elbow with q2 > 0)."""
    l1, l2 = robot.config.arm.l1, robot.config.arm.l2
    x, y, z = (float(v) for v in p)
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    q2 = math.acos(max(-1.0, min(1.0, c2)))
    q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return np.array([q1, q2, z])


def cosine_move(
    start: np.ndarray, target: np.ndarray, duration: float, period: float
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The setpoints ``(position, velocity, acceleration)`` of a smooth (cosine) joint move
    from ``start`` to ``target`` over ``duration`` seconds, one every ``period`` seconds;
    it starts and ends at rest."""
    n = max(1, math.ceil(duration / period))
    dt = period
    for k in range(1, n + 1):
        s = 0.5 - 0.5 * math.cos(math.pi * k / n)
        ds = 0.5 * math.pi / n * math.sin(math.pi * k / n) / dt
        dds = 0.5 * (math.pi / n) ** 2 * math.cos(math.pi * k / n) / dt**2
        yield start + s * (target - start), ds * (target - start), dds * (target - start)


def move_joints(robot: SimRobot, target: np.ndarray, duration: float) -> None:
    """Stream a smooth (cosine) joint move to ``target`` over ``duration`` seconds."""
    start = robot.arm.q_cmd.copy()
    for p, v, a in cosine_move(start, target, duration, robot.arm.period):
        robot.arm.send_setpoint(p, v, a)


def move_line(robot: SimRobot, p0: np.ndarray, p1: np.ndarray, speed: float) -> None:
    """Stream a straight Cartesian line at ``speed`` m/s (dense IK, cosine-timed)."""
    dist = float(np.linalg.norm(np.asarray(p1) - np.asarray(p0)))
    n = max(1, math.ceil(dist / speed / robot.arm.period))
    prev = robot.arm.q_cmd.copy()
    dt = robot.arm.period
    for k in range(1, n + 1):
        s = 0.5 - 0.5 * math.cos(math.pi * k / n)
        q = ik(robot, np.asarray(p0) + s * (np.asarray(p1) - np.asarray(p0)))
        robot.arm.send_setpoint(q, (q - prev) / dt, np.zeros(3))
        prev = q


def go_below(robot: SimRobot, p: np.ndarray, depth: float = 0.08) -> np.ndarray:
    """Move (joint space) to ``depth`` below ``p`` with the fingers open; returns there."""
    below = np.asarray(p) - np.array([0.0, 0.0, depth])
    move_joints(robot, ik(robot, below), 1.5)
    return below
