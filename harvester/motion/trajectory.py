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
The code is split by concern; this module re-exports the public names, so
``from harvester.motion.trajectory import ...`` keeps working:

* :mod:`harvester.motion.limits`: :class:`MotionLimits` and limit usage;
* :mod:`harvester.motion.path`: duplicate removal, collinear merging (step 1), distances;
* :mod:`harvester.motion.profiles`: the stacked 1-D ruckig profiles (steps 2 and 3);
* :mod:`harvester.motion.planner`: :class:`TrajectoryPlanner` (steps 1 to 3, 5);
* :mod:`harvester.motion.blending`: the corner overlaps (step 4);
* :mod:`harvester.motion.joint_trajectory`: :class:`JointTrajectory`, its samples and check.

Everything here is pure: numpy arrays and frozen dataclasses in and out, no I/O, no globals.
"""

from harvester.motion.joint_trajectory import JointTrajectory, TrajectoryCheck, TrajectorySample
from harvester.motion.limits import MotionLimits
from harvester.motion.path import point_segment_distance
from harvester.motion.planner import TrajectoryPlanner, plan_trajectory

__all__ = [
    "JointTrajectory",
    "MotionLimits",
    "TrajectoryCheck",
    "TrajectoryPlanner",
    "TrajectorySample",
    "plan_trajectory",
    "point_segment_distance",
]
