"""Straight-line, jerk-limited joint trajectories through Cartesian waypoints (DESIGN.md sec. 8).

:class:`TrajectoryPlanner` turns a ``(K, 3)`` waypoint path in the arm frame (as
``plan_separation`` produces) into one :class:`JointTrajectory` for the SCARA-like arm.

Method
------
1. **Segments.** Consecutive duplicate waypoints are dropped and consecutive collinear
   segments (same direction) are merged, so the remaining corners are real direction
   changes. Every waypoint and every segment (sampled every 2 mm) must be reachable
   with the chosen elbow, otherwise :class:`~harvester.motion.scara.UnreachableError` names
   the waypoint or segment and the reason.
2. **Straight lines.** Segment ``k`` runs from ``P_k`` along the unit vector ``u_k`` for
   length ``L_k``: ``p(t) = P_k + u_k s_k(t)``. The path parameter ``s_k`` follows a 1-D
   rest-to-rest profile computed by ruckig (offline ``Ruckig(1).calculate``; the
   ``intermediate_positions`` input is never used, it calls a web service in the community
   version). Because the tool moves exactly on the line, the pushes push in the planned
   direction; the Cartesian velocity, acceleration and jerk are ``u_k`` times the 1-D ones.
3. **Limits.** The 1-D limits of each segment start optimistic (``limit / max|dq_i/ds|``
   over the segment for every joint, and the Cartesian limits), all multiplied by
   ``limit_margin``. The resulting profile is sampled densely (32 uniform samples plus both
   sides of every phase switch) and mapped exactly to joint velocity, acceleration and jerk
   (:meth:`ScaraKinematics.joint_derivatives`, which includes the curvature terms such as
   ``q'' ds^2`` and ``3 q'' ds d2s``). Each limit that is exceeded is shrunk by its excess
   and the segment re-planned and checked again. Whatever still exceeds (by ``r_v, r_a,
   r_j``) is slowed by a uniform time scaling of its profile, ``s(t) -> s(t / k)`` with
   ``k = max(r_v, sqrt(r_a), cbrt(r_j))``: that divides every joint and Cartesian velocity
   by ``k``, acceleration by ``k^2`` and jerk by ``k^3`` at the same normalised sample
   times, so it lands within the limits exactly, without another check. Joint position
   limits and reachability are checked along every segment (ruckig ignores
   ``max_position``). The Cartesian limits are exact on a straight line (``|v| = ds``).
4. **Corners.** With ``blend_tolerance == 0`` (the default) the tool stops at every corner
   between non-collinear segments (rest-to-rest), so every waypoint is passed exactly.
   With a positive tolerance, consecutive segments overlap in time by ``o_k``: while both
   run, the Cartesian motion is the superposition
   ``p(t) = P_{k+1} + u_k (s_k(t) - L_k) + u_{k+1} s_{k+1}(t)``, which rounds the corner
   inside the angle. ``o_k`` is at most half of either segment's duration (so no more than
   two segments ever run at once) and is the largest overlap found (candidate ladder plus
   bisection) for which the tool passes within ``blend_tolerance`` of the corner waypoint
   and deviates from the polyline by at most ``blend_tolerance``; then, sampled over the
   overlap (uniform plus every phase switch of both profiles), it must stay reachable and
   within ``limit_margin`` of every joint and Cartesian velocity, acceleration and jerk
   limit, else it is bisected down; a corner that exceeds a limit even with a tiny overlap
   (two jerk phases adding up, typical of gentle turns) stops. Outside the overlaps the
   path is exactly straight, and the start and end are at rest.
5. **Result.** :class:`JointTrajectory` gives its duration, exact samples at any times or
   control rate (joint position, velocity, acceleration, jerk and the Cartesian point and
   its derivatives), and :meth:`JointTrajectory.check`, which reports the worst deviation
   from the polyline, the worst waypoint miss and the peak usage of every limit.

Everything here is pure: numpy arrays and frozen dataclasses in and out, no I/O, no globals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import ruckig

from harvester.config import MotionConfig
from harvester.motion.scara import Elbow, ScaraKinematics, UnreachableError

_DUP_EPS = 1e-9  # m: consecutive waypoints closer than this are the same point
_COLLINEAR_EPS = 1e-9  # |u_k x u_{k+1}| below this (and same direction) merges segments
_REACH_STEP = 0.002  # m: spacing of the reachability samples along a segment
_SHAPE_SAMPLES = 9  # samples along a segment for the initial 1-D limits
_VERIFY_SAMPLES = 32  # uniform time samples per segment when verifying limits
_BLEND_SAMPLES = 16  # uniform time samples per overlap window in the blend search
_BLEND_CANDIDATES = 2.0 ** (-np.arange(12) / 2.0)  # overlap candidates, fractions of the max
_BLEND_ITERATIONS = 4  # bisection steps refining the best geometric candidate
_BLEND_LIMIT_ITERATIONS = 4  # bisection steps when a blend exceeds a limit
_BLEND_TINY = 0.02  # fraction of the geometric overlap that must be within limits to blend


# --------------------------------------------------------------------------------------
# Limits
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class MotionLimits:
    """Joint (``(3,)`` each) and Cartesian velocity, acceleration and jerk limits, SI."""

    joint_velocity: np.ndarray
    joint_acceleration: np.ndarray
    joint_jerk: np.ndarray
    cartesian_velocity: float
    cartesian_acceleration: float
    cartesian_jerk: float

    def __post_init__(self) -> None:
        for name in ("joint_velocity", "joint_acceleration", "joint_jerk"):
            arr = np.array(getattr(self, name), dtype=float).reshape(-1)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ValueError(f"{name} must be three positive finite numbers, got {arr}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        for name in ("cartesian_velocity", "cartesian_acceleration", "cartesian_jerk"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value}")
            object.__setattr__(self, name, value)

    @classmethod
    def from_config(cls, motion: MotionConfig) -> MotionLimits:
        return cls(
            joint_velocity=np.asarray(motion.max_joint_velocity, dtype=float),
            joint_acceleration=np.asarray(motion.max_joint_acceleration, dtype=float),
            joint_jerk=np.asarray(motion.max_joint_jerk, dtype=float),
            cartesian_velocity=motion.max_cartesian_velocity,
            cartesian_acceleration=motion.max_cartesian_acceleration,
            cartesian_jerk=motion.max_cartesian_jerk,
        )

    def scaled(self, factor: float) -> MotionLimits:
        """Every limit multiplied by ``factor``."""
        return MotionLimits(
            self.joint_velocity * factor,
            self.joint_acceleration * factor,
            self.joint_jerk * factor,
            self.cartesian_velocity * factor,
            self.cartesian_acceleration * factor,
            self.cartesian_jerk * factor,
        )


def _usage_rows(
    limits: MotionLimits,
    qd: np.ndarray,
    qdd: np.ndarray,
    qddd: np.ndarray,
    pd: np.ndarray,
    pdd: np.ndarray,
    pddd: np.ndarray,
) -> np.ndarray:
    """Per sample ``(N, 3)``: the worst fraction of the velocity, acceleration and jerk
    limits used by any joint or by the tool point."""
    rv = np.maximum(
        np.max(np.abs(qd) / limits.joint_velocity, axis=-1),
        np.linalg.norm(pd, axis=-1) / limits.cartesian_velocity,
    )
    ra = np.maximum(
        np.max(np.abs(qdd) / limits.joint_acceleration, axis=-1),
        np.linalg.norm(pdd, axis=-1) / limits.cartesian_acceleration,
    )
    rj = np.maximum(
        np.max(np.abs(qddd) / limits.joint_jerk, axis=-1),
        np.linalg.norm(pddd, axis=-1) / limits.cartesian_jerk,
    )
    return np.stack((rv, ra, rj), axis=-1)


# --------------------------------------------------------------------------------------
# 1-D profiles (stacked, one row per segment)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Profiles:
    """Seven-phase constant-jerk profiles, one row per segment: phase start times
    ``bounds`` ``(n, 8)`` (the last is the duration) and the state at each phase start."""

    bounds: np.ndarray
    p0: np.ndarray
    v0: np.ndarray
    a0: np.ndarray
    jerk: np.ndarray
    length: np.ndarray
    duration: np.ndarray

    def evaluate(
        self, rows: np.ndarray, tau: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``s, ds, d2s, d3s`` of profile ``rows[i]`` at local time ``tau[i]`` (clamped:
        before the start at rest at 0, after the end at rest at the segment length)."""
        rows = np.asarray(rows, dtype=int)
        tau = np.asarray(tau, dtype=float)
        bounds = self.bounds[rows]
        dur = self.duration[rows]
        tc = np.clip(tau, 0.0, dur)
        idx = np.count_nonzero(tc[..., None] >= bounds[..., 1:7], axis=-1)
        flat = rows * 7 + idx
        dt = tc - self.bounds[:, :7].reshape(-1)[flat]
        j = self.jerk.reshape(-1)[flat]
        a = self.a0.reshape(-1)[flat]
        v = self.v0.reshape(-1)[flat]
        p = self.p0.reshape(-1)[flat]
        s = p + dt * (v + dt * (a / 2.0 + dt * j / 6.0))
        sd = v + dt * (a + dt * j / 2.0)
        sdd = a + dt * j
        sddd = j
        done = tau >= dur
        rest = done | (tau <= 0.0)
        s = np.where(done, self.length[rows], s)
        return s, np.where(rest, 0.0, sd), np.where(rest, 0.0, sdd), np.where(rest, 0.0, sddd)


class _OneDof:
    """Reusable ruckig objects for 1-D rest-to-rest profiles (offline ``calculate``; the
    ``intermediate_positions`` input is left empty)."""

    def __init__(self) -> None:
        self.otg = ruckig.Ruckig(1)
        self.inp = ruckig.InputParameter(1)
        self.traj = ruckig.Trajectory(1)
        self.inp.current_position = [0.0]
        self.inp.current_velocity = [0.0]
        self.inp.current_acceleration = [0.0]
        self.inp.target_velocity = [0.0]
        self.inp.target_acceleration = [0.0]


def _ruckig_profile(
    one: _OneDof, length: float, v: float, a: float, j: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rest-to-rest 1-D profile from 0 to ``length``: (bounds, p0, v0, a0, jerk)."""
    inp, traj = one.inp, one.traj
    inp.target_position = [float(length)]
    inp.max_velocity = [float(v)]
    inp.max_acceleration = [float(a)]
    inp.max_jerk = [float(j)]
    result = one.otg.calculate(inp, traj)
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise RuntimeError(
            f"ruckig could not plan a segment of length {length:.6f} m with limits "
            f"v={v:.6g}, a={a:.6g}, j={j:.6g}: {result}"
        )
    prof = traj.profiles[0][0]
    if prof.brake.duration > 0.0:  # pragma: no cover - rest-to-rest never brakes
        raise RuntimeError("unexpected brake phase in a rest-to-rest profile")
    t = np.asarray(prof.t, dtype=float)
    bounds = np.concatenate(([0.0], np.cumsum(t)))
    return (
        bounds,
        np.asarray(prof.p, dtype=float)[:7],
        np.asarray(prof.v, dtype=float)[:7],
        np.asarray(prof.a, dtype=float)[:7],
        np.asarray(prof.j, dtype=float),
    )


def _time_scaled(
    row: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], k: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The profile ``s(t / k)``: every velocity divided by ``k``, acceleration by ``k^2``,
    jerk by ``k^3``, at the same normalised times (so sampled usages scale exactly)."""
    k *= 1.0 + 1e-9
    bounds, p0, v0, a0, jerk = row
    return bounds * k, p0, v0 / k, a0 / k**2, jerk / k**3


def _verify_times(bounds: np.ndarray) -> np.ndarray:
    """Local sample times ``(n, S)`` of profiles with phase starts ``bounds`` ``(n, 8)``:
    uniform plus both sides of every phase switch."""
    dur = bounds[:, -1:]
    eps = 1e-9 * np.maximum(dur, 1e-12)
    uniform = dur * np.linspace(0.0, 1.0, _VERIFY_SAMPLES)[None, :]
    inner = bounds[:, 1:-1]
    return np.concatenate((uniform, inner - eps, inner + eps), axis=1)


# --------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of ``points`` ``(N, 3)`` from the segments ``a``-``b`` (``(3,)`` or
    ``(N, 3)`` each)."""
    p = np.asarray(points, dtype=float)
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ab = b - a
    denom = np.sum(ab * ab, axis=-1)
    t = np.where(denom > 0, np.sum((p - a) * ab, axis=-1) / np.where(denom > 0, denom, 1), 0)
    t = np.clip(t, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1)


def _clean_path(
    waypoints: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop duplicate waypoints and merge collinear segments.

    Returns the corner points ``(n + 1, 3)``, and for every input waypoint the segment it
    lies on and its distance along that segment (a corner belongs to the segment it
    starts, the last waypoint to the last segment).
    """
    w = waypoints
    # a waypoint is kept when it differs from the previous kept one; duplicates of a
    # point are contiguous, so comparing with the previous input point is enough
    step = np.linalg.norm(np.diff(w, axis=0), axis=1)
    keep = np.concatenate(([True], step > _DUP_EPS))
    kept_idx = np.flatnonzero(keep)
    pts = w[kept_idx]
    if len(pts) == 1:
        return pts, np.zeros(len(w), dtype=int), np.zeros(len(w))
    d = np.diff(pts, axis=0)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    cross = np.linalg.norm(np.cross(u[:-1], u[1:]), axis=1)
    straight = (cross < _COLLINEAR_EPS) & (np.sum(u[:-1] * u[1:], axis=1) > 0)
    is_corner = np.concatenate(([True], ~straight, [True]))
    corners = np.flatnonzero(is_corner)  # indices into pts
    corner_pts = pts[corners]
    n_seg = len(corners) - 1
    j = np.cumsum(keep) - 1  # for every input waypoint: index of its kept point in pts
    seg_of = np.clip(np.searchsorted(corners, j, side="right") - 1, 0, n_seg - 1)
    along = np.linalg.norm(pts[j] - corner_pts[seg_of], axis=1)
    return corner_pts, seg_of, along


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------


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
    profiles: _Profiles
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
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
        n = math.floor(self.duration * rate_hz + 1e-9)
        t = np.arange(n + 1) / rate_hz
        if t[-1] < self.duration - 1e-12:
            t = np.append(t, self.duration)
        return self.sample(t)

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


# --------------------------------------------------------------------------------------
# Planner
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TrajectoryPlanner:
    """Plans :class:`JointTrajectory` objects for one arm and one set of limits."""

    kinematics: ScaraKinematics
    limits: MotionLimits
    blend_tolerance: float = 0.0
    limit_margin: float = 0.98

    def __post_init__(self) -> None:
        if not (0.0 <= self.blend_tolerance <= 0.05):
            raise ValueError(f"blend_tolerance must be in [0, 0.05] m, got {self.blend_tolerance}")
        if not (0.5 < self.limit_margin <= 1.0):
            raise ValueError(f"limit_margin must be in (0.5, 1], got {self.limit_margin}")

    @classmethod
    def from_config(cls, motion: MotionConfig, kinematics: ScaraKinematics) -> TrajectoryPlanner:
        return cls(
            kinematics=kinematics,
            limits=MotionLimits.from_config(motion),
            blend_tolerance=motion.blend_tolerance,
            limit_margin=motion.limit_margin,
        )

    # ------------------------------------------------------------------ public
    def plan(self, waypoints: np.ndarray, elbow: Elbow | None = None) -> JointTrajectory:
        """One rest-to-rest trajectory through ``waypoints`` ``(K, 3)`` (arm frame, m)."""
        w = np.array(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 3 or len(w) == 0:
            raise ValueError(f"waypoints must have shape (K, 3) with K >= 1, got {w.shape}")
        if not np.all(np.isfinite(w)):
            bad = int(np.argmax(~np.all(np.isfinite(w), axis=1)))
            raise ValueError(f"waypoint {bad} is not finite: {w[bad]}")
        side: Elbow = elbow or self.kinematics.elbow
        kin = self.kinematics
        try:
            kin.ik_many(w, side)
        except UnreachableError as exc:
            raise UnreachableError(
                exc.reason, f"waypoint {exc.index}: {exc.detail}", exc.point
            ) from None
        corners, seg_of, along = _clean_path(w)
        start_q = kin.ik(corners[0], side)
        n = len(corners) - 1
        lim = self.limits.scaled(self.limit_margin)
        if n == 0:
            z = np.zeros
            empty = _Profiles(z((0, 8)), z((0, 7)), z((0, 7)), z((0, 7)), z((0, 7)), z(0), z(0))
            return JointTrajectory(
                kin, self.limits, side, w, np.zeros(len(w)), corners, np.zeros(0), empty, start_q
            )
        d = np.diff(corners, axis=0)
        lengths = np.linalg.norm(d, axis=1)
        u = d / lengths[:, None]
        self._check_reach(corners, u, lengths, side)
        profiles = self._plan_segments(corners, u, lengths, side, lim)
        overlaps = np.zeros(max(n - 1, 0))
        corner_times = np.zeros(max(n - 1, 0))  # local time within the overlap window
        if self.blend_tolerance > 0 and n > 1:
            overlaps, corner_times = self._blend(corners, u, profiles, side, lim)
        starts = np.zeros(n)
        for k in range(1, n):
            starts[k] = starts[k - 1] + profiles.duration[k - 1] - overlaps[k - 1]
        # passing time of every waypoint
        begin = np.concatenate(([0.0], starts[1:] + corner_times))  # time at corner k
        times = begin[seg_of].copy()
        last = (seg_of == n - 1) & (along >= lengths[-1] - _DUP_EPS)
        times[last] = starts[-1] + profiles.duration[-1]
        inner = (along > _DUP_EPS) & ~last
        if np.any(inner):
            ks = seg_of[inner]
            times[inner] = starts[ks] + self._time_at_length(profiles, ks, along[inner])
        return JointTrajectory(kin, self.limits, side, w, times, corners, starts, profiles, start_q)

    # ------------------------------------------------------------------ steps
    def _check_reach(
        self, corners: np.ndarray, u: np.ndarray, lengths: np.ndarray, side: Elbow
    ) -> None:
        kin = self.kinematics
        sgn = 1.0 if side == "right" else -1.0
        counts = np.maximum(2, np.ceil(lengths / _REACH_STEP).astype(int) + 1)
        seg = np.repeat(np.arange(len(lengths)), counts)
        first = np.concatenate(([0], np.cumsum(counts)[:-1]))
        frac = (np.arange(len(seg)) - first[seg]) / (counts[seg] - 1)
        s = frac * lengths[seg]
        pts = corners[seg] + s[:, None] * u[seg]
        q, bad = kin._ik_many_unchecked(pts, sgn)
        jump = np.zeros(len(seg), dtype=bool)
        jump[1:] = (np.abs(np.diff(q[:, 0])) > math.pi) & (seg[1:] == seg[:-1])
        if not (np.any(bad) or np.any(jump)):
            return
        i = int(np.argmax(bad | jump))
        k = int(seg[i])
        where = f"segment {k} from {corners[k].round(4)} to {corners[k + 1].round(4)}"
        if bad[i]:
            try:
                kin.ik(pts[i], side)
            except UnreachableError as exc:
                raise UnreachableError(
                    exc.reason, f"{where} leaves the workspace {s[i]:.4f} m along: {exc}", pts[i]
                ) from None
        raise UnreachableError(
            "joint_limit",
            f"{where} would swing joint 1 through its limit near {pts[i].round(4)}",
            pts[i],
        )

    def _plan_segments(
        self,
        corners: np.ndarray,
        u: np.ndarray,
        lengths: np.ndarray,
        side: Elbow,
        lim: MotionLimits,
    ) -> _Profiles:
        kin = self.kinematics
        sgn = 1.0 if side == "right" else -1.0
        n = len(lengths)
        # initial (optimistic) 1-D limits from the first-order joint rates along each line
        frac = np.linspace(0.0, 1.0, _SHAPE_SAMPLES)
        pts = corners[:-1, None, :] + frac[None, :, None] * (lengths[:, None, None] * u[:, None])
        pts = pts.reshape(-1, 3)
        q, _ = kin._ik_many_unchecked(pts, sgn, check_limits=False)
        uu = np.repeat(u, _SHAPE_SAMPLES, axis=0)
        zero = np.zeros_like(uu)
        dq_ds, _, _ = kin.joint_derivatives(q, uu, zero, zero)
        q1max = np.max(np.abs(dq_ds).reshape(n, _SHAPE_SAMPLES, 3), axis=1)  # (n, 3)
        with np.errstate(divide="ignore"):
            vmax = np.minimum(lim.cartesian_velocity, np.min(lim.joint_velocity / q1max, axis=1))
            amax = np.minimum(
                lim.cartesian_acceleration, np.min(lim.joint_acceleration / q1max, axis=1)
            )
            jmax = np.minimum(lim.cartesian_jerk, np.min(lim.joint_jerk / q1max, axis=1))
        vaj = np.stack((vmax, amax, jmax), axis=1)

        one = _OneDof()
        rows = [_ruckig_profile(one, lengths[k], *vaj[k]) for k in range(n)]
        # pass 1: shrink each exceeded limit by its excess and re-plan
        ratios = self._segment_usage(rows, np.arange(n), corners, u, side, lim)
        over = np.flatnonzero(np.max(ratios, axis=1) > 1.0)
        vaj[over] /= np.maximum(ratios[over] * 1.002, 1.0)
        for k in over:
            rows[k] = _ruckig_profile(one, lengths[k], *vaj[k])
        # pass 2: what still exceeds is slowed by an exact uniform time scaling
        if len(over):
            ratios = self._segment_usage(rows, over, corners, u, side, lim)
            still = np.max(ratios, axis=1) > 1.0
            for k, r in zip(over[still], ratios[still], strict=True):
                rows[k] = _time_scaled(rows[k], max(r[0], math.sqrt(r[1]), math.cbrt(r[2])))
        bounds, p0, v0, a0, jerk = (np.stack([r[i] for r in rows]) for i in range(5))
        return _Profiles(bounds, p0, v0, a0, jerk, lengths.copy(), bounds[:, -1].copy())

    def _segment_usage(
        self,
        rows: list[tuple[np.ndarray, ...]],
        pending: np.ndarray,
        corners: np.ndarray,
        u: np.ndarray,
        side: Elbow,
        lim: MotionLimits,
    ) -> np.ndarray:
        """Worst usage ``(len(pending), 3)`` of the velocity, acceleration and jerk limits of
        each pending segment's own (rest-to-rest) motion."""
        sub = [rows[k] for k in pending]
        bounds, p0, v0, a0, jerk = (np.stack([r[i] for r in sub]) for i in range(5))
        lengths = np.linalg.norm(corners[pending + 1] - corners[pending], axis=1)
        prof = _Profiles(bounds, p0, v0, a0, jerk, lengths, bounds[:, -1])
        taus = _verify_times(bounds)  # (m, S)
        m, n_s = taus.shape
        rix = np.repeat(np.arange(m), n_s)
        s, sd, sdd, sddd = prof.evaluate(rix, taus.reshape(-1))
        uk = u[pending][rix]
        p = corners[pending][rix] + uk * s[:, None]
        sgn = 1.0 if side == "right" else -1.0
        q, _ = self.kinematics._ik_many_unchecked(p, sgn, check_limits=False)
        pd, pdd, pddd = uk * sd[:, None], uk * sdd[:, None], uk * sddd[:, None]
        qd, qdd, qddd = self.kinematics.joint_derivatives(q, pd, pdd, pddd)
        # on a straight line the Cartesian rates are the 1-D ones
        shape = (m, n_s)
        rv = np.maximum(
            np.max(np.abs(qd) / lim.joint_velocity, axis=1), np.abs(sd) / lim.cartesian_velocity
        )
        ra = np.maximum(
            np.max(np.abs(qdd) / lim.joint_acceleration, axis=1),
            np.abs(sdd) / lim.cartesian_acceleration,
        )
        rj = np.maximum(
            np.max(np.abs(qddd) / lim.joint_jerk, axis=1), np.abs(sddd) / lim.cartesian_jerk
        )
        return np.stack(
            (
                rv.reshape(shape).max(axis=1),
                ra.reshape(shape).max(axis=1),
                rj.reshape(shape).max(axis=1),
            ),
            axis=1,
        )

    def _blend(
        self,
        corners: np.ndarray,
        u: np.ndarray,
        profiles: _Profiles,
        side: Elbow,
        lim: MotionLimits,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Overlap of every pair of consecutive segments and the local time (from the start
        of the overlap) of the closest approach to each corner.

        First the largest overlap that keeps within ``blend_tolerance`` of the corner and of
        the polyline (a geometric ladder of candidates up to half of either segment's
        duration, so no more than two segments ever run at once, refined by bisection; all
        corners at once); then, where a blend exceeds a velocity, acceleration or jerk limit
        or leaves the workspace, a bisection for the largest overlap that does not, between
        that overlap and a tiny one; a corner whose tiny overlap already exceeds a limit stops
        (a stop always qualifies).
        """
        n = len(profiles.duration)
        c = n - 1
        kk = np.arange(c)
        hi = 0.5 * np.minimum(profiles.duration[:-1], profiles.duration[1:])
        g = len(_BLEND_CANDIDATES)
        cand = hi[:, None] * _BLEND_CANDIDATES[None, :]  # (c, g), descending
        ok, _ = self._blend_geometry(
            corners, u, profiles, np.repeat(kk, g), cand.reshape(-1), _BLEND_SAMPLES // 2
        )
        ok = ok.reshape(c, g)
        first = np.argmax(ok, axis=1)
        found = ok[kk, first]
        lo = np.where(found, cand[kk, first], 0.0)
        up = np.where(found & (first > 0), cand[kk, np.maximum(first - 1, 0)], cand[:, -1])
        refine = np.flatnonzero(~(found & (first == 0)))
        for _ in range(_BLEND_ITERATIONS):
            if len(refine) == 0:
                break
            mid = 0.5 * (lo[refine] + up[refine])
            good, _ = self._blend_geometry(corners, u, profiles, kk[refine], mid, _BLEND_SAMPLES)
            lo[refine[good]] = mid[good]
            up[refine[~good]] = mid[~good]
        overlap = lo
        pending = np.flatnonzero(overlap > 0)
        if len(pending):
            # the geometric overlap, and a tiny one: a blend that exceeds a limit even when
            # barely overlapping (e.g. two jerk phases adding up) stops instead
            m = len(pending)
            both = np.concatenate((overlap[pending], _BLEND_TINY * overlap[pending]))
            good = self._blend_within_limits(
                corners, u, profiles, side, lim, np.concatenate((pending, pending)), both
            )
            ok_full, ok_tiny = good[:m], good[m:]
            overlap[pending[~ok_tiny]] = 0.0
            failed = pending[ok_tiny & ~ok_full]
            # bisection between the tiny overlap (within limits) and the failed one
            lo_l = _BLEND_TINY * overlap[failed]
            hi_l = overlap[failed].copy()
            for _ in range(_BLEND_LIMIT_ITERATIONS):
                if len(failed) == 0:
                    break
                mid = 0.5 * (lo_l + hi_l)
                good = self._blend_within_limits(corners, u, profiles, side, lim, failed, mid)
                lo_l = np.where(good, mid, lo_l)
                hi_l = np.where(good, hi_l, mid)
            overlap[failed] = lo_l
        _, closest = self._blend_geometry(corners, u, profiles, kk, overlap, 8 * _BLEND_SAMPLES)
        return overlap, closest

    def _blend_geometry(
        self,
        corners: np.ndarray,
        u: np.ndarray,
        profiles: _Profiles,
        k: np.ndarray,
        overlap: np.ndarray,
        m: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Whether each blend keeps within the tolerance of its corner and the polyline, and
        the window time of its closest approach to the corner.

        In the window ``p - C = -ra u_k + rb u_{k+1}`` with ``ra`` the distance segment
        ``k`` still has to go and ``rb`` the distance ``k + 1`` has gone, so distances follow
        from ``ra``, ``rb`` and ``cos = u_k . u_{k+1}`` alone.
        """
        sigma = overlap[:, None] * np.linspace(0.0, 1.0, m)[None, :]
        ka = np.repeat(k, m)
        sig = sigma.reshape(-1)
        sa = profiles.evaluate(ka, profiles.duration[ka] - np.repeat(overlap, m) + sig)[0]
        sb = profiles.evaluate(ka + 1, sig)[0]
        ra = (profiles.length[ka] - sa).reshape(len(k), m)
        rb = sb.reshape(len(k), m)
        cos = np.clip(np.sum(u[k] * u[k + 1], axis=1), -1.0, 1.0)[:, None]
        sin = np.sqrt(1.0 - cos * cos)
        to_corner = np.sqrt(np.maximum(ra * ra + rb * rb - 2.0 * ra * rb * cos, 0.0))
        # distance to segment k (points C - t u_k, t >= 0) and to segment k + 1
        d_a = np.where(ra - rb * cos >= 0.0, rb * sin, to_corner)
        d_b = np.where(rb - ra * cos >= 0.0, ra * sin, to_corner)
        dev = np.minimum(d_a, d_b)
        tol = self.blend_tolerance
        ok = (np.min(to_corner, axis=1) <= tol) & (np.max(dev, axis=1) <= tol)
        closest = sigma[np.arange(len(k)), np.argmin(to_corner, axis=1)]
        return ok, closest

    def _blend_within_limits(
        self,
        corners: np.ndarray,
        u: np.ndarray,
        profiles: _Profiles,
        side: Elbow,
        lim: MotionLimits,
        k: np.ndarray,
        overlap: np.ndarray,
    ) -> np.ndarray:
        """Whether the blends of corners ``k`` with overlaps ``overlap`` stay reachable and
        within every limit."""
        offset = profiles.duration[k] - overlap  # local time of segment k at the window start
        # uniform samples plus both sides of every phase switch of either profile inside the
        # window: the 1-D jerks are constant between switches, so no short piece is missed
        switches = np.concatenate(
            (profiles.bounds[k] - offset[:, None], profiles.bounds[k + 1]), axis=1
        )
        eps = 1e-9
        uniform = overlap[:, None] * np.linspace(0.0, 1.0, _BLEND_SAMPLES)[None, :]
        extra = np.concatenate((switches - eps, switches + eps), axis=1)
        inside = (extra > 0.0) & (extra < overlap[:, None])
        sigma = np.concatenate((uniform, extra), axis=1)
        keep = np.concatenate((np.ones_like(uniform, dtype=bool), inside), axis=1)
        row = np.nonzero(keep)[0]  # sample -> blend (sorted)
        sig = sigma[keep]
        ka = k[row]
        kb = ka + 1
        sa, sda, sdda, sddda = profiles.evaluate(ka, offset[row] + sig)
        sb, sdb, sddb, sdddb = profiles.evaluate(kb, sig)
        ua, ub = u[ka], u[kb]
        p = corners[kb] + ua * (sa - profiles.length[ka])[:, None] + ub * sb[:, None]
        pd = ua * sda[:, None] + ub * sdb[:, None]
        pdd = ua * sdda[:, None] + ub * sddb[:, None]
        pddd = ua * sddda[:, None] + ub * sdddb[:, None]
        sgn = 1.0 if side == "right" else -1.0
        q, bad = self.kinematics._ik_many_unchecked(p, sgn)
        qd, qdd, qddd = self.kinematics.joint_derivatives(q, pd, pdd, pddd)
        worst = np.max(_usage_rows(lim, qd, qdd, qddd, pd, pdd, pddd), axis=1)
        worst = np.where(bad, np.inf, worst)
        starts = np.flatnonzero(np.concatenate(([True], row[1:] != row[:-1])))
        return np.maximum.reduceat(worst, starts) <= 1.0

    @staticmethod
    def _time_at_length(profiles: _Profiles, k: np.ndarray, s_target: np.ndarray) -> np.ndarray:
        """Local times at which segments ``k`` reach ``s_target``: find the phase from the
        phase-start positions (s is non-decreasing), then solve its cubic by safeguarded
        Newton iteration."""
        starts = profiles.p0[k]  # (c, 7)
        ph = np.clip(np.sum(s_target[:, None] >= starts[:, 1:], axis=1), 0, 6)
        t0 = profiles.bounds[k, ph]
        width = profiles.bounds[k, ph + 1] - t0
        p, v = starts[np.arange(len(k)), ph], profiles.v0[k, ph]
        a, j = profiles.a0[k, ph], profiles.jerk[k, ph]
        lo, hi = np.zeros(len(k)), width.copy()
        x = 0.5 * width
        for _ in range(40):
            f = p + x * (v + x * (a / 2.0 + x * j / 6.0)) - s_target
            if np.all(np.abs(f) <= 1e-12):
                break
            lo = np.where(f < 0, x, lo)
            hi = np.where(f < 0, hi, x)
            df = v + x * (a + x * j / 2.0)
            with np.errstate(divide="ignore", invalid="ignore"):
                nx = x - f / df
            bad = ~np.isfinite(nx) | (nx < lo) | (nx > hi)
            x = np.where(bad, 0.5 * (lo + hi), nx)
        return t0 + x


def plan_trajectory(
    waypoints: np.ndarray,
    kinematics: ScaraKinematics,
    motion: MotionConfig,
    elbow: Elbow | None = None,
) -> JointTrajectory:
    """Convenience: ``TrajectoryPlanner.from_config(motion, kinematics).plan(waypoints)``."""
    return TrajectoryPlanner.from_config(motion, kinematics).plan(waypoints, elbow)
