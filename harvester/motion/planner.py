"""The trajectory planner: Cartesian waypoints to one jerk-limited :class:`JointTrajectory`
(the method is in :mod:`harvester.motion.trajectory`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from harvester.config import MotionConfig
from harvester.motion.blending import blend
from harvester.motion.joint_move import JointMove, plan_joint_move
from harvester.motion.joint_trajectory import JointTrajectory
from harvester.motion.limits import MotionLimits
from harvester.motion.path import DUP_EPS, clean_path
from harvester.motion.profiles import (
    OneDof,
    Profiles,
    ruckig_profile,
    time_at_length,
    time_scaled,
    verify_times,
)
from harvester.motion.scara import Elbow, ScaraKinematics, UnreachableError

_REACH_STEP = 0.002  # m: spacing of the reachability samples along a segment
_SHAPE_SAMPLES = 9  # samples along a segment for the initial 1-D limits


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
    def plan_joint(self, start: np.ndarray, goal: np.ndarray) -> JointMove:
        """A joint-interpolated rest-to-rest move from joint position ``start`` to the tool
        point ``goal`` (:mod:`harvester.motion.joint_move`): only the joint limits (times
        ``limit_margin``) bind, and the tool's ``(x, y)`` follows an arc, not a line."""
        return plan_joint_move(self.kinematics, self.limits, start, goal, self.limit_margin)

    def plan(
        self, waypoints: np.ndarray, elbow: Elbow | None = None, stops: Sequence[int] = ()
    ) -> JointTrajectory:
        """One rest-to-rest trajectory through ``waypoints`` ``(K, 3)`` (arm frame, m).

        With a blend tolerance the tool passes the corners at speed, except at the
        waypoints whose indices are in ``stops``: it comes to rest there (a waypoint on a
        straight stretch is no corner and is passed at speed either way)."""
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
        corners, seg_of, along = clean_path(w)
        start_q = kin.ik(corners[0], side)
        n = len(corners) - 1
        lim = self.limits.scaled(self.limit_margin)
        if n == 0:
            z = np.zeros
            empty = Profiles(z((0, 8)), z((0, 7)), z((0, 7)), z((0, 7)), z((0, 7)), z(0), z(0))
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
            overlaps, corner_times = blend(
                kin, self.blend_tolerance, corners, u, profiles, side, lim
            )
            rest = stop_corners(stops, seg_of, along, n)
            overlaps[rest] = 0.0  # a stop always keeps within every limit
            corner_times[rest] = 0.0
        starts = np.zeros(n)
        for k in range(1, n):
            starts[k] = starts[k - 1] + profiles.duration[k - 1] - overlaps[k - 1]
        # passing time of every waypoint
        begin = np.concatenate(([0.0], starts[1:] + corner_times))  # time at corner k
        times = begin[seg_of].copy()
        last = (seg_of == n - 1) & (along >= lengths[-1] - DUP_EPS)
        times[last] = starts[-1] + profiles.duration[-1]
        inner = (along > DUP_EPS) & ~last
        if np.any(inner):
            ks = seg_of[inner]
            times[inner] = starts[ks] + time_at_length(profiles, ks, along[inner])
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
    ) -> Profiles:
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

        one = OneDof()
        rows = [ruckig_profile(one, lengths[k], *vaj[k]) for k in range(n)]
        # pass 1: shrink each exceeded limit by its excess and re-plan
        ratios = self._segment_usage(rows, np.arange(n), corners, u, side, lim)
        over = np.flatnonzero(np.max(ratios, axis=1) > 1.0)
        vaj[over] /= np.maximum(ratios[over] * 1.002, 1.0)
        for k in over:
            rows[k] = ruckig_profile(one, lengths[k], *vaj[k])
        # pass 2: what still exceeds is slowed by an exact uniform time scaling
        if len(over):
            ratios = self._segment_usage(rows, over, corners, u, side, lim)
            still = np.max(ratios, axis=1) > 1.0
            for k, r in zip(over[still], ratios[still], strict=True):
                rows[k] = time_scaled(rows[k], max(r[0], math.sqrt(r[1]), math.cbrt(r[2])))
        bounds, p0, v0, a0, jerk = (np.stack([r[i] for r in rows]) for i in range(5))
        return Profiles(bounds, p0, v0, a0, jerk, lengths.copy(), bounds[:, -1].copy())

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
        prof = Profiles(bounds, p0, v0, a0, jerk, lengths, bounds[:, -1])
        taus = verify_times(bounds)  # (m, S)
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


def stop_corners(
    stops: Sequence[int], seg_of: np.ndarray, along: np.ndarray, n: int
) -> np.ndarray:
    """The interior corners (indices into the ``n - 1`` blends) at the waypoints ``stops``
    (indices into the waypoints that :func:`~harvester.motion.path.clean_path` mapped to
    ``seg_of`` and ``along``): a waypoint starting segment ``k`` (``1 <= k < n``) is corner
    ``k - 1``; the ends and waypoints inside a segment are none."""
    idx = np.asarray(list(stops), dtype=int).reshape(-1)
    if len(idx) and (idx.min() < -len(seg_of) or idx.max() >= len(seg_of)):
        raise ValueError(f"stops {sorted(set(idx.tolist()))} outside the {len(seg_of)} waypoints")
    k = seg_of[idx]
    at_corner = (along[idx] <= DUP_EPS) & (k >= 1) & (k < n)
    return np.unique(k[at_corner] - 1)


def plan_trajectory(
    waypoints: np.ndarray,
    kinematics: ScaraKinematics,
    motion: MotionConfig,
    elbow: Elbow | None = None,
) -> JointTrajectory:
    """Convenience: ``TrajectoryPlanner.from_config(motion, kinematics).plan(waypoints)``."""
    return TrajectoryPlanner.from_config(motion, kinematics).plan(waypoints, elbow)
