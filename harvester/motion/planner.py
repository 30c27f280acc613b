"""The trajectory planner: Cartesian waypoints to one jerk-limited :class:`JointTrajectory`
(the method is in :mod:`harvester.motion.trajectory`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from harvester.config import MotionConfig
from harvester.motion.blending import blend
from harvester.motion.joint_move import JointMove, plan_joint_move
from harvester.motion.joint_trajectory import JointTrajectory
from harvester.motion.limits import MotionLimits, order_usage
from harvester.motion.path import DUP_EPS, clean_path
from harvester.motion.profiles import (
    FlatProfiles,
    OneDof,
    Profiles,
    ruckig_profiles,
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
        # every waypoint reachable: the check of ik_many, which names the first that is not
        # (and refuses a bad elbow)
        if side not in ("left", "right") or np.any(
            kin._ik_rates(w.T, None, 1.0 if side == "right" else -1.0)[1]
        ):
            try:
                kin.ik_many(w, side)
            except UnreachableError as exc:
                raise UnreachableError(
                    exc.reason, f"waypoint {exc.index}: {exc.detail}", exc.point
                ) from None
        corners, seg_of, along = clean_path(w)
        start_q = kin.ik(corners[0], side)
        n = len(corners) - 1
        lim = self._margin_limits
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
        # starts[k] = starts[k - 1] + duration[k - 1] - overlaps[k - 1], in Python floats
        start = [0.0]
        for dur, ov in zip(profiles.duration[:-1].tolist(), overlaps.tolist(), strict=True):
            start.append(start[-1] + dur - ov)
        starts = np.array(start)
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
    @cached_property
    def _margin_limits(self) -> MotionLimits:
        """The limits times ``limit_margin``, the ones the plans keep within."""
        return self.limits.scaled(self.limit_margin)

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
        pts = corners.T.take(seg, axis=1)  # coordinate rows (3, N)
        pts += s * u.T.take(seg, axis=1)
        q, bad, _ = kin._ik_rates(pts, None, sgn)
        jump = np.zeros(len(seg), dtype=bool)
        jump[1:] = (np.abs(np.diff(q[0])) > math.pi) & (seg[1:] == seg[:-1])
        if not (np.any(bad) or np.any(jump)):
            return
        i = int(np.argmax(bad | jump))
        k = int(seg[i])
        pt = pts[:, i]
        where = f"segment {k} from {corners[k].round(4)} to {corners[k + 1].round(4)}"
        if bad[i]:
            try:
                kin.ik(pt, side)
            except UnreachableError as exc:
                raise UnreachableError(
                    exc.reason, f"{where} leaves the workspace {s[i]:.4f} m along: {exc}", pt
                ) from None
        raise UnreachableError(
            "joint_limit",
            f"{where} would swing joint 1 through its limit near {pt.round(4)}",
            pt,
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
        ct, ut = np.ascontiguousarray(corners.T), np.ascontiguousarray(u.T)
        # initial (optimistic) 1-D limits from the first-order joint rates along each line
        frac = np.linspace(0.0, 1.0, _SHAPE_SAMPLES)
        pts = ct[:, :-1, None] + frac[None, None, :] * (lengths[None, :, None] * ut[:, :, None])
        _, _, dq_ds = kin._ik_rates(
            pts.reshape(3, -1), ut.repeat(_SHAPE_SAMPLES, axis=1)[:, None], sgn,
            check_limits=False,
        )
        assert dq_ds is not None
        q1max = np.abs(dq_ds[:, 0]).reshape(3, n, _SHAPE_SAMPLES).max(axis=2).T  # (n, 3)
        with np.errstate(divide="ignore"):
            vmax = np.minimum(lim.cartesian_velocity, np.min(lim.joint_velocity / q1max, axis=1))
            amax = np.minimum(
                lim.cartesian_acceleration, np.min(lim.joint_acceleration / q1max, axis=1)
            )
            jmax = np.minimum(lim.cartesian_jerk, np.min(lim.joint_jerk / q1max, axis=1))
        vaj = np.stack((vmax, amax, jmax), axis=1)

        one = OneDof()
        rows = ruckig_profiles(one, lengths, vaj)  # bounds, p0, v0, a0, jerk
        # pass 1: shrink each exceeded limit by its excess and re-plan
        ratios = self._segment_usage(rows, np.arange(n), ct, ut, lengths, sgn, lim)
        over = np.flatnonzero(np.max(ratios, axis=1) > 1.0)
        if len(over):
            vaj[over] /= np.maximum(ratios[over] * 1.002, 1.0)
            for whole, part in zip(rows, ruckig_profiles(one, lengths[over], vaj[over]),
                                   strict=True):
                whole[over] = part
            # pass 2: what still exceeds is slowed by an exact uniform time scaling
            ratios = self._segment_usage(
                tuple(x[over] for x in rows), over, ct, ut, lengths, sgn, lim
            )
            still = np.max(ratios, axis=1) > 1.0
            bounds, p0, v0, a0, jerk = rows
            for k, r in zip(over[still], ratios[still].tolist(), strict=True):
                scaled = time_scaled(
                    (bounds[k], p0[k], v0[k], a0[k], jerk[k]),
                    max(r[0], math.sqrt(r[1]), math.cbrt(r[2])),
                )
                for whole, part in zip(rows, scaled, strict=True):
                    whole[k] = part
        bounds, p0, v0, a0, jerk = rows
        return Profiles(bounds, p0, v0, a0, jerk, lengths.copy(), bounds[:, -1].copy())

    def _segment_usage(
        self,
        rows: tuple[np.ndarray, ...],
        pending: np.ndarray,
        ct: np.ndarray,
        ut: np.ndarray,
        lengths: np.ndarray,
        sgn: float,
        lim: MotionLimits,
    ) -> np.ndarray:
        """Worst usage ``(len(pending), 3)`` of the velocity, acceleration and jerk limits of
        each pending segment's own (rest-to-rest) motion (``rows``: its profiles' bounds,
        p0, v0, a0 and jerk; ``ct``, ``ut``: the corners and directions as coordinate
        rows)."""
        bounds, p0, v0, a0, jerk = rows
        prof = FlatProfiles.of(Profiles(bounds, p0, v0, a0, jerk, lengths[pending], bounds[:, -1]))
        taus = verify_times(bounds)  # (m, S)
        m, n_s = taus.shape
        s, rates = prof.state(np.arange(m).repeat(n_s), taus.reshape(-1))
        k = pending.repeat(n_s)
        uk = ut.take(k, axis=1)
        p = ct.take(k, axis=1)
        pr = np.empty((3, 3, len(k)))  # per coordinate and order, row by row
        for c in range(3):
            p[c] += uk[c] * s
            for o in range(3):
                np.multiply(uk[c], rates[o], out=pr[c, o])
        _, _, qr = self.kinematics._ik_rates(p, pr, sgn, check_limits=False)
        assert qr is not None
        # on a straight line the Cartesian rates are the 1-D ones
        use = order_usage(lim, qr, np.abs(rates))  # (3, m n_s)
        return use.reshape(3, m, n_s).max(axis=2).T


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
