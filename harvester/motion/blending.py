"""Corner blending: overlapping consecutive straight segments in time (step 4 of
:mod:`harvester.motion.trajectory`).

While both segments of a corner run, the tool moves on the superposition of the two
straight motions, which rounds the corner inside the angle; the overlap is the largest that
keeps within the blend tolerance of the corner and the polyline and within every limit.
"""

from __future__ import annotations

import numpy as np

from harvester.motion.limits import MotionLimits, usage_rows
from harvester.motion.profiles import Profiles
from harvester.motion.scara import Elbow, ScaraKinematics

_BLEND_SAMPLES = 16  # uniform time samples per overlap window in the blend search
_BLEND_CANDIDATES = 2.0 ** (-np.arange(12) / 2.0)  # overlap candidates, fractions of the max
_BLEND_ITERATIONS = 4  # bisection steps refining the best geometric candidate
_BLEND_LIMIT_ITERATIONS = 4  # bisection steps when a blend exceeds a limit
_BLEND_TINY = 0.02  # fraction of the geometric overlap that must be within limits to blend


def blend(
    kinematics: ScaraKinematics,
    tolerance: float,
    corners: np.ndarray,
    u: np.ndarray,
    profiles: Profiles,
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
    ok, _ = _geometry(
        tolerance, corners, u, profiles, np.repeat(kk, g), cand.reshape(-1), _BLEND_SAMPLES // 2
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
        good, _ = _geometry(tolerance, corners, u, profiles, kk[refine], mid, _BLEND_SAMPLES)
        lo[refine[good]] = mid[good]
        up[refine[~good]] = mid[~good]
    overlap = lo
    pending = np.flatnonzero(overlap > 0)
    if len(pending):
        # the geometric overlap, and a tiny one: a blend that exceeds a limit even when
        # barely overlapping (e.g. two jerk phases adding up) stops instead
        m = len(pending)
        both = np.concatenate((overlap[pending], _BLEND_TINY * overlap[pending]))
        good = _within_limits(
            kinematics, corners, u, profiles, side, lim, np.concatenate((pending, pending)), both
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
            good = _within_limits(kinematics, corners, u, profiles, side, lim, failed, mid)
            lo_l = np.where(good, mid, lo_l)
            hi_l = np.where(good, hi_l, mid)
        overlap[failed] = lo_l
    _, closest = _geometry(tolerance, corners, u, profiles, kk, overlap, 8 * _BLEND_SAMPLES)
    return overlap, closest


def _geometry(
    tolerance: float,
    corners: np.ndarray,
    u: np.ndarray,
    profiles: Profiles,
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
    tol = tolerance
    ok = (np.min(to_corner, axis=1) <= tol) & (np.max(dev, axis=1) <= tol)
    closest = sigma[np.arange(len(k)), np.argmin(to_corner, axis=1)]
    return ok, closest


def _within_limits(
    kinematics: ScaraKinematics,
    corners: np.ndarray,
    u: np.ndarray,
    profiles: Profiles,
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
    q, bad = kinematics._ik_many_unchecked(p, sgn)
    qd, qdd, qddd = kinematics.joint_derivatives(q, pd, pdd, pddd)
    worst = np.max(usage_rows(lim, qd, qdd, qddd, pd, pdd, pddd), axis=1)
    worst = np.where(bad, np.inf, worst)
    starts = np.flatnonzero(np.concatenate(([True], row[1:] != row[:-1])))
    return np.maximum.reduceat(worst, starts) <= 1.0
