"""Closed-form kinematics of the SCARA-like arm (DESIGN.md sec. 8).

Frames and units follow DESIGN.md sec. 3: arm frame origin on the axis of joint 1, ``z`` up,
SI units. The joint vector is ``q = (q1 [rad], q2 [rad], q3 [m])``:

* joint 1 turns link 1 (length ``l1``) about the vertical axis through the origin,
  ``q1 = 0`` along ``+x``, positive counter-clockwise seen from above;
* joint 2 turns link 2 (length ``l2``) relative to link 1;
* joint 3 is the vertical stroke; the tool point is at ``z = q3 + tool_z_offset``
  (offset 0 in the defaults, so ``z = q3``).

Forward kinematics::

    x = l1 cos(q1) + l2 cos(q1 + q2)
    y = l1 sin(q1) + l2 sin(q1 + q2)
    z = q3 + tool_z_offset

Elbow ``"right"`` is ``q2 > 0`` (seen from above, the elbow lies to the right of the line
from joint 1 to the tool, like a right arm); ``"left"`` is ``q2 < 0``.

A point is reachable when its height lies in the vertical stroke, its horizontal distance
``r`` from joint 1 lies in the annulus ``|l1 - l2| <= r <= l1 + l2``, the elbow is bent at
least ``|sin(q2)| >= singularity_margin`` (the Jacobian determinant is ``l1 l2 sin(q2)``)
and the joint angles for the chosen elbow lie within their limits. Anything else raises
:class:`UnreachableError` whose ``reason`` is one of :data:`REASONS`.

Besides the single-point functions, the ``*_many`` variants work on ``(N, 3)`` arrays and
:meth:`ScaraKinematics.joint_derivatives` maps Cartesian velocity, acceleration and jerk of
the tool point to joint velocity, acceleration and jerk exactly (used by the trajectory
planner to check joint limits on a Cartesian path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from harvester.config import ArmConfig

Elbow = Literal["left", "right"]

#: Why a point cannot be reached.
REASONS = ("annulus", "singularity", "joint_limit", "stroke", "invalid")

_TWO_PI = 2.0 * math.pi
# Round-off allowance on the annulus boundary (|cos q2| may exceed 1 by this much).
_COS_EPS = 1e-12
# Round-off allowance on the joint limits: a joint this close beyond a limit is clipped to it.
_LIMIT_EPS = 1e-10


class UnreachableError(ValueError):
    """A point (or joint position) the arm cannot reach; ``reason`` says why.

    ``reason`` is one of :data:`REASONS`: ``"annulus"`` (horizontal distance outside
    ``[|l1 - l2|, l1 + l2]``), ``"singularity"`` (too close to the stretched or folded arm),
    ``"joint_limit"`` (a joint angle beyond its limit for the chosen elbow), ``"stroke"``
    (height outside the vertical stroke) or ``"invalid"`` (not a finite 3-vector).
    """

    def __init__(
        self,
        reason: str,
        message: str,
        point: np.ndarray | None = None,
        index: int | None = None,
    ) -> None:
        if reason not in REASONS:  # pragma: no cover - programming error
            raise ValueError(f"unknown reason {reason!r}")
        self.reason = reason
        self.point = None if point is None else np.array(point, dtype=float)
        self.index = index  # which of several points, when known
        self.detail = message
        super().__init__(message if index is None else f"point {index}: {message}")


def _fmt(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.4f}" for v in np.asarray(p, dtype=float).reshape(-1)) + ")"


def _check_elbow(elbow: str) -> float:
    if elbow == "right":
        return 1.0
    if elbow == "left":
        return -1.0
    raise ValueError(f"elbow must be 'left' or 'right', got {elbow!r}")


@dataclass(frozen=True, eq=False)
class ScaraKinematics:
    """Forward/inverse kinematics, Jacobian and joint-limit checks of the SCARA-like arm."""

    l1: float
    l2: float
    joint_min: np.ndarray
    joint_max: np.ndarray
    tool_z_offset: float = 0.0
    singularity_margin: float = 0.02
    elbow: Elbow = "right"

    def __post_init__(self) -> None:
        lo = np.array(self.joint_min, dtype=float).reshape(-1)
        hi = np.array(self.joint_max, dtype=float).reshape(-1)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError(f"joint limits must be 3-vectors, got {lo.shape} and {hi.shape}")
        if not (self.l1 > 0 and self.l2 > 0):
            raise ValueError(f"link lengths must be positive, got l1={self.l1}, l2={self.l2}")
        if np.any(lo >= hi):
            raise ValueError(f"joint_min {lo.tolist()} must be below joint_max {hi.tolist()}")
        if hi[0] - lo[0] > _TWO_PI:
            raise ValueError(f"joint 1 range {hi[0] - lo[0]:.3f} rad exceeds one turn (2*pi)")
        if not 0 <= self.singularity_margin < 1:
            raise ValueError(f"singularity_margin must be in [0, 1), got {self.singularity_margin}")
        _check_elbow(self.elbow)
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "joint_min", lo)
        object.__setattr__(self, "joint_max", hi)

    @classmethod
    def from_config(cls, arm: ArmConfig) -> ScaraKinematics:
        """The kinematics described by an :class:`~harvester.config.ArmConfig`."""
        return cls(
            l1=arm.l1,
            l2=arm.l2,
            joint_min=np.asarray(arm.joint_min, dtype=float),
            joint_max=np.asarray(arm.joint_max, dtype=float),
            tool_z_offset=arm.tool_z_offset,
            singularity_margin=arm.singularity_margin,
            elbow=arm.elbow,  # type: ignore[arg-type]
        )

    # ---------------------------------------------------------------- geometry
    @property
    def r_min(self) -> float:
        """Inner radius of the reachable annulus (ignoring joint limits)."""
        return abs(self.l1 - self.l2)

    @property
    def r_max(self) -> float:
        """Outer radius of the reachable annulus."""
        return self.l1 + self.l2

    @property
    def z_range(self) -> tuple[float, float]:
        """Lowest and highest tool height (the vertical stroke)."""
        return (
            float(self.joint_min[2] + self.tool_z_offset),
            float(self.joint_max[2] + self.tool_z_offset),
        )

    # ---------------------------------------------------------------- forward
    def fk(self, q: np.ndarray) -> np.ndarray:
        """Tool point ``(3,)`` for joint position ``q`` ``(3,)`` (no limit check)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (3,):
            raise ValueError(f"q must have shape (3,), got {q.shape}")
        return self.fk_many(q[None, :])[0]

    def fk_many(self, q: np.ndarray) -> np.ndarray:
        """Tool points ``(N, 3)`` for joint positions ``(N, 3)``."""
        q = np.asarray(q, dtype=float)
        a1 = q[:, 0]
        a12 = a1 + q[:, 1]
        return np.stack(
            (
                self.l1 * np.cos(a1) + self.l2 * np.cos(a12),
                self.l1 * np.sin(a1) + self.l2 * np.sin(a12),
                q[:, 2] + self.tool_z_offset,
            ),
            axis=1,
        )

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """``d(x, y, z)/d(q1, q2, q3)``, ``(3, 3)``; its determinant is ``l1 l2 sin(q2)``."""
        q = np.asarray(q, dtype=float)
        if q.shape != (3,):
            raise ValueError(f"q must have shape (3,), got {q.shape}")
        s1, c1 = math.sin(q[0]), math.cos(q[0])
        s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
        return np.array(
            [
                [-self.l1 * s1 - self.l2 * s12, -self.l2 * s12, 0.0],
                [self.l1 * c1 + self.l2 * c12, self.l2 * c12, 0.0],
                [0.0, 0.0, 1.0],
            ]
        )

    # ---------------------------------------------------------------- limits
    def joint_limit_violation(self, q: np.ndarray) -> str | None:
        """``None`` when ``q`` is within the joint limits and clear of the singularity,
        else a sentence saying which joint is out and by how much."""
        q = np.asarray(q, dtype=float)
        if q.shape != (3,) or not np.all(np.isfinite(q)):
            return f"joint position {q!r} is not a finite 3-vector"
        names = ("q1", "q2", "q3")
        units = ("rad", "rad", "m")
        for i in range(3):
            if q[i] < self.joint_min[i] or q[i] > self.joint_max[i]:
                return (
                    f"{names[i]} = {q[i]:.4f} {units[i]} is beyond its limit "
                    f"[{self.joint_min[i]:.4f}, {self.joint_max[i]:.4f}] {units[i]}"
                )
        s2 = abs(math.sin(q[1]))
        if s2 < self.singularity_margin:
            return (
                f"|sin(q2)| = {s2:.4f} is below the singularity margin "
                f"{self.singularity_margin:.4f} (arm nearly stretched or folded)"
            )
        return None

    def within_limits(self, q: np.ndarray) -> bool:
        """Whether ``q`` is within the joint limits and clear of the singularity."""
        return self.joint_limit_violation(q) is None

    def check_joint_limits(self, q: np.ndarray) -> None:
        """Raise :class:`UnreachableError` when :meth:`joint_limit_violation` finds a problem."""
        problem = self.joint_limit_violation(q)
        if problem is not None:
            reason = "singularity" if problem.startswith("|sin") else "joint_limit"
            if "finite" in problem:
                reason = "invalid"
            raise UnreachableError(reason, problem)

    def within_limits_many(self, q: np.ndarray) -> np.ndarray:
        """Boolean mask ``(N,)`` of the joint positions ``(N, 3)`` that :meth:`within_limits`."""
        q = np.asarray(q, dtype=float)
        ok = np.all((q >= self.joint_min) & (q <= self.joint_max), axis=1)
        return ok & (np.abs(np.sin(q[:, 1])) >= self.singularity_margin)

    # ---------------------------------------------------------------- inverse
    def ik(self, p: np.ndarray, elbow: Elbow | None = None) -> np.ndarray:
        """Joint position ``(3,)`` that puts the tool at ``p`` ``(3,)`` with the given elbow
        (default: the configured one). Raises :class:`UnreachableError` saying why not."""
        side = _check_elbow(elbow or self.elbow)
        p = np.asarray(p, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise UnreachableError("invalid", f"target {p!r} is not a finite 3-vector")
        x, y, z = (float(v) for v in p)
        q3 = z - self.tool_z_offset
        zlo, zhi = self.z_range
        if q3 < self.joint_min[2] or q3 > self.joint_max[2]:
            raise UnreachableError(
                "stroke",
                f"point {_fmt(p)} is outside the vertical stroke: z = {z:.4f} m is not in "
                f"[{zlo:.4f}, {zhi:.4f}] m",
                p,
            )
        r = math.hypot(x, y)
        c2 = (r * r - self.l1**2 - self.l2**2) / (2.0 * self.l1 * self.l2)
        if c2 > 1.0 + _COS_EPS or c2 < -1.0 - _COS_EPS:
            side_text = (
                f"> l1 + l2 = {self.r_max:.4f} m" if c2 > 1 else f"< |l1 - l2| = {self.r_min:.4f} m"
            )
            raise UnreachableError(
                "annulus",
                f"point {_fmt(p)} is outside the reachable annulus: horizontal distance "
                f"{r:.4f} m from joint 1 {side_text}",
                p,
            )
        c2 = min(1.0, max(-1.0, c2))
        s2 = side * math.sqrt(max(0.0, 1.0 - c2 * c2))
        if abs(s2) < self.singularity_margin:
            raise UnreachableError(
                "singularity",
                f"point {_fmt(p)} is too close to a singularity: |sin(q2)| = {abs(s2):.4f} < "
                f"singularity margin {self.singularity_margin:.4f} (horizontal distance "
                f"{r:.4f} m, arm nearly stretched or folded)",
                p,
            )
        q2 = math.atan2(s2, c2)
        q1 = math.atan2(y, x) - math.atan2(self.l2 * s2, self.l1 + self.l2 * c2)
        q1 = self._wrap_q1(q1)
        q = np.array([q1, q2, q3])
        lo, hi = self.joint_min[:2], self.joint_max[:2]
        near = (q[:2] >= lo - _LIMIT_EPS) & (q[:2] <= hi + _LIMIT_EPS)
        q[:2] = np.where(near, np.clip(q[:2], lo, hi), q[:2])
        for i, name in ((0, "q1"), (1, "q2")):
            if q[i] < self.joint_min[i] or q[i] > self.joint_max[i]:
                raise UnreachableError(
                    "joint_limit",
                    f"point {_fmt(p)} needs {name} = {q[i]:.4f} rad with the "
                    f"{elbow or self.elbow} elbow, beyond its limit "
                    f"[{self.joint_min[i]:.4f}, {self.joint_max[i]:.4f}] rad",
                    p,
                )
        return q

    def _wrap_q1(self, q1: float) -> float:
        """The representative of ``q1`` (mod 2 pi) inside the joint-1 limits, if any, else the
        one nearest to them."""
        lo, hi = float(self.joint_min[0]), float(self.joint_max[0])
        best = q1
        best_err = math.inf
        for k in (-1, 0, 1):
            cand = q1 + k * _TWO_PI
            err = max(lo - cand, cand - hi, 0.0)
            if err < best_err - 1e-15:
                best, best_err = cand, err
        return best

    def ik_many(self, points: np.ndarray, elbow: Elbow | None = None) -> np.ndarray:
        """Joint positions ``(N, 3)`` for tool points ``(N, 3)``; raises
        :class:`UnreachableError` for the first point that :meth:`ik` would refuse (the
        message names its index)."""
        side = _check_elbow(elbow or self.elbow)
        p = np.asarray(points, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {p.shape}")
        q, bad = self._ik_many_unchecked(p, side)
        if np.any(bad):
            i = int(np.argmax(bad))
            try:
                self.ik(p[i], elbow)
            except UnreachableError as exc:
                raise UnreachableError(exc.reason, str(exc), p[i], index=i) from None
            raise UnreachableError(  # pragma: no cover - the checks agree
                "joint_limit", f"point {i} {_fmt(p[i])} is not reachable", p[i]
            )
        return q

    def _ik_many_unchecked(
        self, p: np.ndarray, side: float, check_limits: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised IK without raising: joint positions and a mask of unreachable points
        (outside the annulus, and with ``check_limits`` beyond a joint limit or too close to
        the singularity)."""
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        r2 = x * x + y * y
        c2 = (r2 - self.l1**2 - self.l2**2) / (2.0 * self.l1 * self.l2)
        bad = ~np.isfinite(c2) | (np.abs(c2) > 1.0 + _COS_EPS)
        c2 = np.clip(np.nan_to_num(c2), -1.0, 1.0)
        s2 = side * np.sqrt(np.maximum(0.0, 1.0 - c2 * c2))
        q2 = np.arctan2(s2, c2)
        q1 = np.arctan2(y, x) - np.arctan2(self.l2 * s2, self.l1 + self.l2 * c2)
        lo, hi = self.joint_min[0], self.joint_max[0]
        q1 = np.where(q1 < lo, q1 + _TWO_PI, q1)
        q1 = np.where(q1 > hi, q1 - _TWO_PI, q1)
        q = np.stack((q1, q2, z - self.tool_z_offset), axis=1)
        if check_limits:
            bad |= ~self.within_limits_many(q)
        return q, bad

    def _ik_rates(
        self,
        points: np.ndarray,
        rates: np.ndarray | None,
        side: float,
        check_limits: bool = True,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """:meth:`_ik_many_unchecked` and :meth:`joint_derivatives` in one pass, for the
        planner's hot loops: the same formulas in the same floating-point order, so the
        same numbers bit for bit, on contiguous rows (no stacking, no column views) and
        with the shared work done once.

        ``points`` ``(3, N)`` are the tool points' ``x, y, z`` rows; ``rates``
        ``(3, m, N)`` (``m <= 3`` orders: velocity, then acceleration, then jerk) their
        Cartesian rates per coordinate, or ``None``. Returns the joint positions
        ``(3, N)``, the unreachable mask ``(N,)`` and the joint rates ``(3, m, N)`` per
        joint (``None`` without ``rates``)."""
        # the operations write into buffers (positional out, in place) where they can:
        # fewer allocations; the operands and their order are those of the plain formulas
        # (a + b is b + a and a * b is b * a exactly)
        mul, add, sub, div = np.multiply, np.add, np.subtract, np.divide
        l1, l2 = self.l1, self.l2
        x, y, z = points
        n = len(x)
        # c2 = (x^2 + y^2 - l1^2 - l2^2) / (2 l1 l2)
        c2 = x * x
        tmp = y * y
        c2 += tmp
        sub(c2, l1**2, c2)
        sub(c2, l2**2, c2)
        div(c2, 2.0 * l1 * l2, c2)
        np.abs(c2, tmp)
        if tmp.max(initial=0.0) <= 1.0:  # nothing to clip (NaN takes the other branch)
            bad = np.zeros(n, dtype=bool)
        else:
            bad = ~(tmp <= 1.0 + _COS_EPS)  # also NaN
            # = np.clip(np.nan_to_num(c2), -1, 1): the bounds are not zero, so no signed
            # zero differs; NaN (only where bad) becomes 0 as nan_to_num makes it
            c2 = np.minimum(np.maximum(c2, -1.0), 1.0)
            c2[np.isnan(c2)] = 0.0
        # s2 = side sqrt(max(0, 1 - c2^2)): with |c2| <= 1, 1 - c2^2 is never below +0
        s2 = mul(c2, c2, tmp)
        sub(1.0, s2, s2)
        np.sqrt(s2, s2)
        if side != 1.0:
            mul(s2, side, s2)
        q = np.empty((3, n))
        q1, q2, q3 = q
        np.arctan2(s2, c2, q2)
        # q1 = atan2(y, x) - atan2(l2 s2, l1 + l2 c2)
        den = mul(c2, l2, c2)
        add(den, l1, den)
        num = mul(s2, l2)
        np.arctan2(y, x, q1)
        sub(q1, np.arctan2(num, den, num), q1)
        # q1 < lo gets + 2 pi, then q1 > hi - 2 pi (the bounds checked first; NaN fails them)
        lo, hi = self.joint_min[0], self.joint_max[0]
        if not q1.min(initial=np.inf) >= lo:
            q1[q1 < lo] += _TWO_PI
        if not q1.max(initial=-np.inf) <= hi:
            q1[q1 > hi] -= _TWO_PI
        sub(z, self.tool_z_offset, q3)
        if check_limits:
            jmin, jmax = self.joint_min, self.joint_max
            ok = np.abs(np.sin(q2, num), num) >= self.singularity_margin
            # the joint limits elementwise only where some joint is beyond one (NaN too)
            if not (
                (q.min(axis=1, initial=np.inf) >= jmin).all()
                and (q.max(axis=1, initial=-np.inf) <= jmax).all()
            ):
                ok &= (q1 >= jmin[0]) & (q1 <= jmax[0])
                ok &= (q2 >= jmin[1]) & (q2 <= jmax[1])
                ok &= (q3 >= jmin[2]) & (q3 <= jmax[2])
            bad |= ~ok
        if rates is None:
            return q, bad, None
        a12 = add(q1, q2, num)
        c1, s1, c12 = np.cos(q1), np.sin(q1), np.cos(a12)
        s12 = np.sin(a12, a12)
        # M = [[m00, m01], [m10, m11]] = [[-l1 s1, -l2 s12], [l1 c1, l2 c12]], n10 = -m10
        m00, m01, m10, m11, n10 = (
            mul(s1, -l1), mul(s12, -l2), mul(c1, l1), mul(c12, l2), mul(c1, -l1)
        )
        det = m00 * m11
        det -= mul(m01, m10, tmp)  # = l1 l2 sin(q2)
        m = rates.shape[1]
        out = np.empty(rates.shape)
        w1s, w12s = out[0], out[1]

        def solve(bx: np.ndarray, by: np.ndarray, o: int) -> tuple[np.ndarray, np.ndarray]:
            # joint_derivatives' (m11 bx - m01 by) / det and (-m10 bx + m00 by) / det;
            # w1 into joint row 0, w12 - w1 into row 1
            w1 = mul(m11, bx, w1s[o])
            w1 -= mul(m01, by, tmp)
            w1 /= det
            w12 = n10 * bx
            w12 += mul(m00, by, tmp)
            w12 /= det
            sub(w12, w1, w12s[o])
            return w1, w12

        def plus(acc: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
            acc += mul(a, b, tmp)

        def minus(acc: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
            acc -= mul(a, b, tmp)

        rx, ry = rates[0], rates[1]
        w1, w12 = solve(rx[0], ry[0], 0)
        if m > 1:
            # a = M dw - l1 w1^2 e1 - l2 w12^2 e12: b = a + t1 e1 + t12 e12
            t1 = mul(w1, l1)
            t1 *= w1
            t12 = mul(w12, l2)
            t12 *= w12
            bx = t1 * c1
            bx += rx[1]
            plus(bx, t12, c12)
            by = t1 * s1
            by += ry[1]
            plus(by, t12, s12)
            dw1, dw12 = solve(bx, by, 1)
            if m > 2:
                # j = M d2w - 3 l w dw e - l w^3 n per link, n = (-sin, cos)
                k1a = mul(w1, 3.0 * l1, t1)
                k1a *= dw1
                k12a = mul(w12, 3.0 * l2, t12)
                k12a *= dw12
                k1b = w1**3
                k1b *= l1
                k12b = w12**3
                k12b *= l2
                # x + k (-s) is x - k s exactly
                mul(k1a, c1, bx)
                bx += rx[2]
                plus(bx, k12a, c12)
                minus(bx, k1b, s1)
                minus(bx, k12b, s12)
                mul(k1a, s1, by)
                by += ry[2]
                plus(by, k12a, s12)
                plus(by, k1b, c1)
                plus(by, k12b, c12)
                solve(bx, by, 2)
        out[2] = rates[2]
        return q, bad, out

    # ---------------------------------------------------------------- derivatives
    def joint_derivatives(
        self,
        q: np.ndarray,
        velocity: np.ndarray,
        acceleration: np.ndarray,
        jerk: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint velocity, acceleration and jerk ``(N, 3)`` at joint positions ``q`` ``(N, 3)``
        for the tool point's Cartesian velocity, acceleration and jerk ``(N, 3)``.

        Exact (no finite differences): with ``w1 = dq1/dt``, ``w12 = d(q1 + q2)/dt``, unit
        vectors ``e(a) = (cos a, sin a)`` and ``n(a) = (-sin a, cos a)``, the planar motion is
        ``v = l1 w1 n1 + l2 w12 n12``, ``a = M (dw1, dw12) - l1 w1^2 e1 - l2 w12^2 e12`` and
        ``j = M (d2w1, d2w12) - 3 l1 w1 dw1 e1 - l1 w1^3 n1 - (same for link 2)``, where
        ``M = [l1 n1, l2 n12]`` (determinant ``l1 l2 sin q2``); each is a 2x2 solve.
        """
        q = np.asarray(q, dtype=float)
        v = np.asarray(velocity, dtype=float)
        a = np.asarray(acceleration, dtype=float)
        j = np.asarray(jerk, dtype=float)
        a1 = q[:, 0]
        a12 = a1 + q[:, 1]
        c1, s1, c12, s12 = np.cos(a1), np.sin(a1), np.cos(a12), np.sin(a12)
        l1, l2 = self.l1, self.l2
        # M = [[-l1 s1, -l2 s12], [l1 c1, l2 c12]]
        m00, m01, m10, m11 = -l1 * s1, -l2 * s12, l1 * c1, l2 * c12
        det = m00 * m11 - m01 * m10  # = l1 l2 sin(q2)

        def solve(bx: np.ndarray, by: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return (m11 * bx - m01 * by) / det, (-m10 * bx + m00 * by) / det

        w1, w12 = solve(v[:, 0], v[:, 1])
        # acceleration: a = M dw - l1 w1^2 e1 - l2 w12^2 e12
        bx = a[:, 0] + l1 * w1 * w1 * c1 + l2 * w12 * w12 * c12
        by = a[:, 1] + l1 * w1 * w1 * s1 + l2 * w12 * w12 * s12
        dw1, dw12 = solve(bx, by)
        # jerk: j = M d2w - 3 l w dw e - l w^3 n, per link
        k1a, k12a = 3.0 * l1 * w1 * dw1, 3.0 * l2 * w12 * dw12
        k1b, k12b = l1 * w1**3, l2 * w12**3
        bx = j[:, 0] + k1a * c1 + k12a * c12 + k1b * (-s1) + k12b * (-s12)
        by = j[:, 1] + k1a * s1 + k12a * s12 + k1b * c1 + k12b * c12
        d2w1, d2w12 = solve(bx, by)
        qd = np.stack((w1, w12 - w1, v[:, 2]), axis=1)
        qdd = np.stack((dw1, dw12 - dw1, a[:, 2]), axis=1)
        qddd = np.stack((d2w1, d2w12 - d2w1, j[:, 2]), axis=1)
        return qd, qdd, qddd
