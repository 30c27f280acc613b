"""Joint-interpolated travel moves: one time-optimal, jerk-limited, rest-to-rest ``ruckig``
trajectory in joint space (the three joints synchronised to finish together).

The tool does not follow a straight line: its ``(x, y)`` sweeps an arc between the two
points while ``z`` moves with joint 3, never outside the heights of the two ends (a
rest-to-rest ruckig profile does not overshoot). Only the drives' joint limits bind, so a
long move below the plants takes about half the time of the straight line, whose 1-D
parameterisation must respect the worst joint jerk anywhere on the line. Used for travel
outside the canopy (``states.actions.move_joint``), never for a separation motion.

A :class:`JointMove` quacks like a :class:`~harvester.motion.joint_trajectory.
JointTrajectory` for the executor (``kinematics``, ``start_position``, ``duration``,
``sample``, ``sample_at_rate``), which brakes from any point of it as from any other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import ruckig

from harvester.motion.joint_trajectory import TrajectorySample, rate_times
from harvester.motion.limits import MotionLimits
from harvester.motion.scara import ScaraKinematics


@dataclass(frozen=True, eq=False)
class JointMove:
    """A rest-to-rest joint-space move from ``start_position`` to ``end_position``."""

    kinematics: ScaraKinematics
    limits: MotionLimits
    start_position: np.ndarray
    end_position: np.ndarray
    trajectory: ruckig.Trajectory

    @property
    def duration(self) -> float:
        """Total time from rest to rest, s."""
        return float(self.trajectory.duration)

    def sample(self, times: np.ndarray) -> TrajectorySample:
        """States at ``times`` (s, clamped to ``[0, duration]``). The jerk is the mean jerk
        over the interval to the next sample (the profile's jerk is piecewise constant, so
        it never exceeds the limit); the tool's derivatives come from the Jacobian."""
        t = np.clip(np.atleast_1d(np.asarray(times, dtype=float)), 0.0, self.duration)
        q = np.empty((len(t), 3))
        qd = np.empty((len(t), 3))
        qdd = np.empty((len(t), 3))
        at = self.trajectory.at_time
        for i, ti in enumerate(t.tolist()):
            q[i], qd[i], qdd[i] = at(ti)
        if len(t) > 1:
            dt = np.diff(t)
            ok = dt > 1e-12
            step = np.zeros((len(t) - 1, 3))
            step[ok] = np.diff(qdd, axis=0)[ok] / dt[ok, None]
            qddd = np.vstack([step, step[-1:]])
        else:
            qddd = np.zeros((1, 3))
        p = self.kinematics.fk_many(q)
        pd, pdd, pddd = _tool_derivatives(self.kinematics, q, qd, qdd, qddd)
        return TrajectorySample(t, q, qd, qdd, qddd, p, pd, pdd, pddd)

    def sample_at_rate(self, rate_hz: float) -> TrajectorySample:
        """Samples at ``0, 1/rate, 2/rate, ...`` and the end time."""
        return self.sample(rate_times(self.duration, rate_hz))


def _tool_derivatives(
    kin: ScaraKinematics, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, qddd: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tool's velocity, acceleration and jerk from the joints' (planar two-link arm
    and a vertical axis): differentiating ``x = l1 cos a1 + l2 cos a12`` (``a12 = q1 +
    q2``) and ``y`` likewise, three times."""
    l1, l2 = kin.l1, kin.l2
    a1, a12 = q[:, 0], q[:, 0] + q[:, 1]
    w1, w12 = qd[:, 0], qd[:, 0] + qd[:, 1]
    e1, e12 = qdd[:, 0], qdd[:, 0] + qdd[:, 1]
    j1, j12 = qddd[:, 0], qddd[:, 0] + qddd[:, 1]
    out = []
    for order in (1, 2, 3):
        terms = []
        for length, a, w, e, j in ((l1, a1, w1, e1, j1), (l2, a12, w12, e12, j12)):
            c, s = np.cos(a), np.sin(a)
            if order == 1:
                dx, dy = -s * w, c * w
            elif order == 2:
                dx, dy = -c * w * w - s * e, -s * w * w + c * e
            else:
                dx = s * w**3 - 3 * c * w * e - s * j
                dy = -c * w**3 - 3 * s * w * e + c * j
            terms.append((length * dx, length * dy))
        x = terms[0][0] + terms[1][0]
        y = terms[0][1] + terms[1][1]
        z = (qd, qdd, qddd)[order - 1][:, 2]
        out.append(np.stack([x, y, z], axis=1))
    return out[0], out[1], out[2]


def plan_joint_move(
    kinematics: ScaraKinematics,
    limits: MotionLimits,
    start: np.ndarray,
    goal: np.ndarray,
    margin: float = 1.0,
) -> JointMove:
    """The move from joint position ``start`` to the tool point ``goal`` (its inverse
    kinematics with the configured elbow), planned to the joint limits times ``margin``. Raises
    :class:`~harvester.motion.scara.UnreachableError` for a goal out of reach."""
    q0 = np.asarray(start, dtype=float).reshape(3)
    q1 = kinematics.ik(np.asarray(goal, dtype=float))
    inp = ruckig.InputParameter(3)
    inp.current_position = q0.tolist()
    inp.current_velocity = [0.0, 0.0, 0.0]
    inp.current_acceleration = [0.0, 0.0, 0.0]
    inp.target_position = q1.tolist()
    inp.target_velocity = [0.0, 0.0, 0.0]
    inp.target_acceleration = [0.0, 0.0, 0.0]
    inp.max_velocity = (limits.joint_velocity * margin).tolist()
    inp.max_acceleration = (limits.joint_acceleration * margin).tolist()
    inp.max_jerk = (limits.joint_jerk * margin).tolist()
    trajectory = ruckig.Trajectory(3)
    result = ruckig.Ruckig(3).calculate(inp, trajectory)
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise RuntimeError(f"ruckig could not plan the joint move: {result}")
    q0.setflags(write=False)
    q1.setflags(write=False)
    return JointMove(kinematics, limits, q0, q1, trajectory)
