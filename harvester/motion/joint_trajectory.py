"""The planned trajectory and what sampling and checking it give (see
:mod:`harvester.motion.trajectory`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from harvester.motion.limits import MotionLimits
from harvester.motion.path import point_segment_distance
from harvester.motion.profiles import Profiles
from harvester.motion.scara import Elbow, ScaraKinematics


def rate_times(duration: float, rate_hz: float) -> np.ndarray:
    """The sample times ``0, 1/rate, 2/rate, ...`` of a trajectory of ``duration`` seconds,
    and its end time."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
    n = math.floor(duration * rate_hz + 1e-9)
    t = np.arange(n + 1) / rate_hz
    if t[-1] < duration - 1e-12:
        t = np.append(t, duration)
    return t


@dataclass(frozen=True, eq=False)
class TrajectorySample:
    """A trajectory sampled at ``time`` ``(N,)``: joint position, velocity, acceleration and
    jerk ``(N, 3)`` (rad, m and their rates), the tool point ``(N, 3)`` and its Cartesian
    velocity, acceleration and jerk."""

    time: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    point: np.ndarray
    cartesian_velocity: np.ndarray
    cartesian_acceleration: np.ndarray
    cartesian_jerk: np.ndarray


@dataclass(frozen=True, eq=False)
class TrajectoryCheck:
    """What :meth:`JointTrajectory.check` found, sampling at ``rate_hz``.

    Usages are fractions of the limit (1.0 = at the limit); the deviation is the worst
    distance of the tool from the waypoint polyline, the waypoint error the worst distance
    between a waypoint and the tool at its passing time.
    """

    rate_hz: float
    max_path_deviation: float
    max_waypoint_error: float
    joint_velocity_usage: np.ndarray
    joint_acceleration_usage: np.ndarray
    joint_jerk_usage: np.ndarray
    cartesian_velocity_usage: float
    cartesian_acceleration_usage: float
    cartesian_jerk_usage: float
    within_joint_limits: bool

    @property
    def max_usage(self) -> float:
        """The largest fraction of any velocity, acceleration or jerk limit used."""
        return float(
            max(
                self.joint_velocity_usage.max(),
                self.joint_acceleration_usage.max(),
                self.joint_jerk_usage.max(),
                self.cartesian_velocity_usage,
                self.cartesian_acceleration_usage,
                self.cartesian_jerk_usage,
            )
        )

    def ok(self, usage_tolerance: float = 0.01) -> bool:
        """Within the joint position limits and every limit (plus ``usage_tolerance``)."""
        return self.within_joint_limits and self.max_usage <= 1.0 + usage_tolerance


@dataclass(frozen=True, eq=False)
class JointTrajectory:
    """A jerk-limited joint trajectory whose tool point follows a straight-segment path.

    Built by :class:`TrajectoryPlanner`; starts and ends at rest. Segment ``k`` runs from
    ``corners[k]`` to ``corners[k + 1]`` starting at ``segment_start_times[k]``; in a blend
    two consecutive segments run at once (see the module docstring).
    """

    kinematics: ScaraKinematics
    limits: MotionLimits
    elbow: Elbow
    waypoints: np.ndarray
    waypoint_times: np.ndarray
    corners: np.ndarray
    segment_start_times: np.ndarray
    profiles: Profiles
    start_position: np.ndarray

    @property
    def duration(self) -> float:
        """Total time from rest to rest, s."""
        if len(self.segment_start_times) == 0:
            return 0.0
        return float(self.segment_start_times[-1] + self.profiles.duration[-1])

    @property
    def n_segments(self) -> int:
        return len(self.segment_start_times)

    @property
    def end_position(self) -> np.ndarray:
        """Joint position at the end."""
        return self.sample(np.array([self.duration])).position[0]

    def _cartesian(
        self, t: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Cartesian state at times ``t`` and the index of the last started segment."""
        n = self.n_segments
        if n == 0:
            shape = (len(t), 3)
            z = np.zeros(shape)
            return np.broadcast_to(self.corners[0], shape).copy(), z, z, z, np.zeros(len(t), int)
        k = np.clip(np.searchsorted(self.segment_start_times, t, side="right") - 1, 0, n - 1)
        u = self._directions
        s, sd, sdd, sddd = self.profiles.evaluate(k, t - self.segment_start_times[k])
        p = self.corners[k] + u[k] * s[:, None]
        pd = u[k] * sd[:, None]
        pdd = u[k] * sdd[:, None]
        pddd = u[k] * sddd[:, None]
        prev = np.maximum(k - 1, 0)
        has_prev = (k > 0)[:, None]
        s0, sd0, sdd0, sddd0 = self.profiles.evaluate(prev, t - self.segment_start_times[prev])
        up = u[prev]
        p = p + np.where(has_prev, up * (s0 - self.profiles.length[prev])[:, None], 0.0)
        pd = pd + np.where(has_prev, up * sd0[:, None], 0.0)
        pdd = pdd + np.where(has_prev, up * sdd0[:, None], 0.0)
        pddd = pddd + np.where(has_prev, up * sddd0[:, None], 0.0)
        return p, pd, pdd, pddd, k

    @property
    def _directions(self) -> np.ndarray:
        d = np.diff(self.corners, axis=0)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def sample(self, times: np.ndarray) -> TrajectorySample:
        """Exact states at ``times`` (s, clamped to ``[0, duration]``)."""
        t = np.clip(np.atleast_1d(np.asarray(times, dtype=float)), 0.0, self.duration)
        p, pd, pdd, pddd, _ = self._cartesian(t)
        q = self._joint_positions(p)
        qd, qdd, qddd = self.kinematics.joint_derivatives(q, pd, pdd, pddd)
        return TrajectorySample(t, q, qd, qdd, qddd, p, pd, pdd, pddd)

    def sample_at_rate(self, rate_hz: float) -> TrajectorySample:
        """Samples at ``0, 1/rate, 2/rate, ...`` and the end time."""
        return self.sample(rate_times(self.duration, rate_hz))

    def _joint_positions(self, points: np.ndarray) -> np.ndarray:
        side = 1.0 if self.elbow == "right" else -1.0
        q, _ = self.kinematics._ik_many_unchecked(points, side, check_limits=False)
        # keep joint 1 on the branch of the start (continuous motion)
        q[:, 0] = (
            self.start_position[0]
            + np.mod(q[:, 0] - self.start_position[0] + math.pi, 2 * math.pi)
            - math.pi
        )
        return q

    def check(self, rate_hz: float = 1000.0) -> TrajectoryCheck:
        """Sample at ``rate_hz`` and report the worst path deviation, waypoint error and
        usage of every limit (exact derivatives at the samples)."""
        smp = self.sample_at_rate(rate_hz)
        lim = self.limits
        if self.n_segments > 0:
            _, _, _, _, k = self._cartesian(smp.time)
            prev = np.maximum(k - 1, 0)
            d_cur = point_segment_distance(smp.point, self.corners[k], self.corners[k + 1])
            d_prev = point_segment_distance(smp.point, self.corners[prev], self.corners[prev + 1])
            # in a blend (the previous segment still running) either segment counts
            blending = (k > 0) & (
                smp.time < self.segment_start_times[prev] + self.profiles.duration[prev]
            )
            deviation = float(np.max(np.where(blending, np.minimum(d_cur, d_prev), d_cur)))
        else:
            deviation = float(np.max(np.linalg.norm(smp.point - self.corners[0], axis=1)))
        at_wp = self.sample(self.waypoint_times).point
        wp_err = float(np.max(np.linalg.norm(at_wp - self.waypoints, axis=1)))
        return TrajectoryCheck(
            rate_hz=rate_hz,
            max_path_deviation=deviation,
            max_waypoint_error=wp_err,
            joint_velocity_usage=np.max(np.abs(smp.velocity), axis=0) / lim.joint_velocity,
            joint_acceleration_usage=np.max(np.abs(smp.acceleration), axis=0)
            / lim.joint_acceleration,
            joint_jerk_usage=np.max(np.abs(smp.jerk), axis=0) / lim.joint_jerk,
            cartesian_velocity_usage=float(
                np.max(np.linalg.norm(smp.cartesian_velocity, axis=1)) / lim.cartesian_velocity
            ),
            cartesian_acceleration_usage=float(
                np.max(np.linalg.norm(smp.cartesian_acceleration, axis=1))
                / lim.cartesian_acceleration
            ),
            cartesian_jerk_usage=float(
                np.max(np.linalg.norm(smp.cartesian_jerk, axis=1)) / lim.cartesian_jerk
            ),
            within_joint_limits=bool(np.all(self.kinematics.within_limits_many(smp.position))),
        )
