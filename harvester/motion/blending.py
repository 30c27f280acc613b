"""Corner blending: overlapping consecutive straight segments in time (step 4 of
:mod:`harvester.motion.trajectory`).

While both segments of a corner run, the tool moves on the superposition of the two
straight motions, which rounds the corner inside the angle; the overlap is the largest that
keeps within the blend tolerance of the corner and the polyline and within every limit.

The search evaluates the profiles through :class:`_Table`, the per-phase coefficients of
all segments flattened once per call of :func:`blend`: the same formulas, in the same
floating-point order, as :meth:`Profiles.evaluate`, with fewer array operations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from harvester.motion.limits import MotionLimits, worst_usage
from harvester.motion.profiles import Profiles
from harvester.motion.scara import Elbow, ScaraKinematics

_BLEND_SAMPLES = 16  # uniform time samples per overlap window in the blend search
_BLEND_CANDIDATES = 2.0 ** (-np.arange(12) / 2.0)  # overlap candidates, fractions of the max
_BLEND_ITERATIONS = 4  # bisection steps refining the best geometric candidate
_BLEND_LIMIT_ITERATIONS = 4  # bisection steps when a blend exceeds a limit
_BLEND_TINY = 0.02  # fraction of the geometric overlap that must be within limits to blend
# bisection levels evaluated per call of the predicate (all 2^depth - 1 midpoints of the
# subtree at once, so fewer, larger calls; the midpoints walked are the sequential ones)
_GEOMETRY_DEPTH = 2
_LIMIT_DEPTH = 2
_SWITCH_EPS = 1e-9  # s: limit samples on both sides of every phase switch
# uniform window fractions for the ladder, the bisection and the closest approach
_FRACTIONS = {m: np.linspace(0.0, 1.0, m) for m in (_BLEND_SAMPLES // 2, _BLEND_SAMPLES,
                                                    8 * _BLEND_SAMPLES)}


@dataclass(frozen=True, eq=False)
class _Table:
    """Profiles flattened for fast evaluation: per phase (row ``7 k + i``) its start time,
    position, velocity, acceleration and jerk; per segment the six inner switch times
    (``inner[i]``, ``(6, n)``), duration and length; per corner ``cos`` and ``sin`` of its
    turn."""

    start: np.ndarray
    p0: np.ndarray
    v0: np.ndarray
    a0: np.ndarray
    jerk: np.ndarray
    inner: np.ndarray
    duration: np.ndarray
    length: np.ndarray
    bounds: np.ndarray
    cos: np.ndarray
    sin: np.ndarray


def _table(profiles: Profiles, u: np.ndarray) -> _Table:
    cos = np.clip(np.sum(u[:-1] * u[1:], axis=1), -1.0, 1.0)
    return _Table(
        start=np.ascontiguousarray(profiles.bounds[:, :7]).reshape(-1),
        p0=np.ascontiguousarray(profiles.p0).reshape(-1),
        v0=np.ascontiguousarray(profiles.v0).reshape(-1),
        a0=np.ascontiguousarray(profiles.a0).reshape(-1),
        jerk=np.ascontiguousarray(profiles.jerk).reshape(-1),
        inner=np.ascontiguousarray(profiles.bounds[:, 1:7].T),
        duration=profiles.duration,
        length=profiles.length,
        bounds=profiles.bounds,
        cos=cos,
        sin=np.sqrt(1.0 - cos * cos),
    )


def _phase(tab: _Table, rows: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clamped local times ``tc`` and flat phase rows of segments ``rows`` at ``tau``."""
    tc = np.clip(tau, 0.0, tab.duration[rows])
    idx = (tc >= tab.inner[0][rows]).astype(np.intp)
    for col in tab.inner[1:]:
        idx += tc >= col[rows]
    return tc, rows * 7 + idx


def _position(tab: _Table, rows: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """``s`` of :meth:`Profiles.evaluate`, bit for bit."""
    tc, flat = _phase(tab, rows, tau)
    dt = tc - tab.start[flat]
    s = tab.p0[flat] + dt * (tab.v0[flat] + dt * (tab.a0[flat] / 2.0 + dt * tab.jerk[flat] / 6.0))
    return np.where(tau >= tab.duration[rows], tab.length[rows], s)


def _state(
    tab: _Table, rows: np.ndarray, tau: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``s, ds, d2s, d3s`` of :meth:`Profiles.evaluate`, bit for bit."""
    tc, flat = _phase(tab, rows, tau)
    dt = tc - tab.start[flat]
    j, a, v = tab.jerk[flat], tab.a0[flat], tab.v0[flat]
    s = tab.p0[flat] + dt * (v + dt * (a / 2.0 + dt * j / 6.0))
    sd = v + dt * (a + dt * j / 2.0)
    sdd = a + dt * j
    dur = tab.duration[rows]
    done = tau >= dur
    moving = ~(done | (tau <= 0.0))
    s = np.where(done, tab.length[rows], s)
    return s, np.where(moving, sd, 0.0), np.where(moving, sdd, 0.0), np.where(moving, j, 0.0)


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
    tab = _table(profiles, u)
    # corners with bit-identical profiles and turn have identical geometric overlaps (as
    # zig-zags often do): search once per class
    rep, same = _geometry_classes(profiles, tab)
    overlap = _geometric_overlap(tab, tolerance, rep)[same]
    pending = np.flatnonzero(overlap > 0)
    if len(pending):
        # the geometric overlap, and a tiny one: a blend that exceeds a limit even when
        # barely overlapping (e.g. two jerk phases adding up) stops instead
        m = len(pending)
        both = np.concatenate((overlap[pending], _BLEND_TINY * overlap[pending]))
        good = _within_limits(
            kinematics, tab, corners, u, side, lim, np.concatenate((pending, pending)), both
        )
        ok_full, ok_tiny = good[:m], good[m:]
        overlap[pending[~ok_tiny]] = 0.0
        failed = pending[ok_tiny & ~ok_full]
        # bisection between the tiny overlap (within limits) and the failed one
        overlap[failed] = _bisect(
            lambda i, x: _within_limits(kinematics, tab, corners, u, side, lim, failed[i], x),
            _BLEND_TINY * overlap[failed], overlap[failed], _BLEND_LIMIT_ITERATIONS,
            _LIMIT_DEPTH,
        )
    return overlap, _closest(tab, same, overlap, 8 * _BLEND_SAMPLES)


def _geometry_classes(profiles: Profiles, tab: _Table) -> tuple[np.ndarray, np.ndarray]:
    """A representative corner per class of corners whose two profiles and turn are
    bit-identical, and the class of every corner."""
    seg = np.concatenate(
        (profiles.bounds, profiles.p0, profiles.v0, profiles.a0, profiles.jerk,
         profiles.length[:, None], profiles.duration[:, None]),
        axis=1,
    )
    key = np.concatenate((seg[:-1], seg[1:], tab.cos[:, None], tab.sin[:, None]), axis=1)
    return _classes([row.tobytes() for row in key])


def _classes(keys: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """The first index of every distinct key and the class (index into those) of each."""
    seen: dict[bytes, int] = {}
    first: list[int] = []
    same = np.empty(len(keys), dtype=np.intp)
    for i, key in enumerate(keys):
        if key not in seen:
            seen[key] = len(first)
            first.append(i)
        same[i] = seen[key]
    return np.array(first, dtype=np.intp), same


def _geometric_overlap(tab: _Table, tolerance: float, k: np.ndarray) -> np.ndarray:
    """The largest overlap of corners ``k`` within the tolerance of the corner and the
    polyline: the first candidate of the ladder that is, refined by bisection towards the
    next larger one (0 where none is)."""
    c = len(k)
    rows = np.arange(c)
    hi = 0.5 * np.minimum(tab.duration[k], tab.duration[k + 1])
    g = len(_BLEND_CANDIDATES)
    cand = hi[:, None] * _BLEND_CANDIDATES[None, :]  # (c, g), descending
    ok, _ = _geometry(tab, tolerance, np.repeat(k, g), cand.reshape(-1), _BLEND_SAMPLES // 2)
    ok = ok.reshape(c, g)
    first = np.argmax(ok, axis=1)
    found = ok[rows, first]
    lo = np.where(found, cand[rows, first], 0.0)
    up = np.where(found & (first > 0), cand[rows, np.maximum(first - 1, 0)], cand[:, -1])
    refine = np.flatnonzero(~(found & (first == 0)))
    lo[refine] = _bisect(
        lambda i, x: _geometry(tab, tolerance, k[refine][i], x, _BLEND_SAMPLES)[0],
        lo[refine], up[refine], _BLEND_ITERATIONS, _GEOMETRY_DEPTH,
    )
    return lo


def _bisect(
    predicate: Callable[[np.ndarray, np.ndarray], np.ndarray],
    lo: np.ndarray,
    hi: np.ndarray,
    steps: int,
    depth: int,
) -> np.ndarray:
    """``lo`` after ``steps`` bisection steps per item (``mid = (lo + hi) / 2`` becomes
    ``lo`` where ``predicate(items, mid)`` holds, else ``hi``), bit for bit as one step at a
    time, but evaluating ``depth`` levels of every item's bisection tree per call."""
    n = len(lo)
    if n == 0:
        return lo.copy()
    rows = np.arange(n)
    done = 0
    while done < steps:
        d = min(depth, steps - done)
        lows, highs, mids = lo[:, None], hi[:, None], []
        for level in range(d):  # node i of a level has children 2 i (fails), 2 i + 1 (holds)
            mid = 0.5 * (lows + highs)
            mids.append(mid)
            if level + 1 < d:
                lows = np.stack((lows, mid), axis=2).reshape(n, -1)
                highs = np.stack((mid, highs), axis=2).reshape(n, -1)
        every = np.concatenate(mids, axis=1)  # (n, 2^d - 1)
        good = predicate(np.repeat(rows, every.shape[1]), every.reshape(-1)).reshape(n, -1)
        node = np.zeros(n, dtype=np.intp)
        first = 0
        for level in range(d):
            holds = good[rows, first + node]
            mid = mids[level][rows, node]
            lo = np.where(holds, mid, lo)
            hi = np.where(holds, hi, mid)
            node = 2 * node + holds
            first += 1 << level
        done += d
    return lo


def _distances(
    tab: _Table, k: np.ndarray, overlap: np.ndarray, m: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Window times ``sigma`` ``(len(k), m)`` and, at them, the distances ``ra`` that
    segment ``k`` still has to go and ``rb`` that ``k + 1`` has gone."""
    sigma = overlap[:, None] * _FRACTIONS[m][None, :]
    ka = np.repeat(k, m)
    sig = sigma.reshape(-1)
    sa = _position(tab, ka, np.repeat(tab.duration[k] - overlap, m) + sig)
    sb = _position(tab, ka + 1, sig)
    ra = (tab.length[ka] - sa).reshape(len(k), m)
    return sigma, ra, sb.reshape(len(k), m)


def _to_corner(ra: np.ndarray, rb: np.ndarray, cos: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(ra * ra + rb * rb - 2.0 * ra * rb * cos, 0.0))


def _geometry(
    tab: _Table,
    tolerance: float,
    k: np.ndarray,
    overlap: np.ndarray,
    m: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Whether each blend keeps within the tolerance of its corner and the polyline, and
    its ``(len(k), m)`` window samples' distances to the corner.

    In the window ``p - C = -ra u_k + rb u_{k+1}`` with ``ra`` the distance segment
    ``k`` still has to go and ``rb`` the distance ``k + 1`` has gone, so distances follow
    from ``ra``, ``rb`` and ``cos = u_k . u_{k+1}`` alone.
    """
    _, ra, rb = _distances(tab, k, overlap, m)
    cos, sin = tab.cos[k][:, None], tab.sin[k][:, None]
    to_corner = _to_corner(ra, rb, cos)
    # distance to segment k (points C - t u_k, t >= 0) and to segment k + 1
    d_a = np.where(ra - rb * cos >= 0.0, rb * sin, to_corner)
    d_b = np.where(rb - ra * cos >= 0.0, ra * sin, to_corner)
    dev = np.minimum(d_a, d_b)
    ok = (np.min(to_corner, axis=1) <= tolerance) & (np.max(dev, axis=1) <= tolerance)
    return ok, to_corner


def _closest(tab: _Table, same: np.ndarray, overlap: np.ndarray, m: int) -> np.ndarray:
    """The window time of each blend's closest approach to its corner (first of ``m``
    uniform samples), once per class ``same`` of corners with identical geometry and
    overlap."""
    closest = np.zeros(len(same))  # a stop's window is all at 0
    blended = np.flatnonzero(overlap > 0.0)
    pairs = np.stack((same[blended].astype(float), overlap[blended]), axis=1)
    first, which = _classes([row.tobytes() for row in pairs])
    k = blended[first]
    sigma, ra, rb = _distances(tab, k, overlap[k], m)
    to_corner = _to_corner(ra, rb, tab.cos[k][:, None])
    closest[blended] = sigma[np.arange(len(k)), np.argmin(to_corner, axis=1)][which]
    return closest


def _within_limits(
    kinematics: ScaraKinematics,
    tab: _Table,
    corners: np.ndarray,
    u: np.ndarray,
    side: Elbow,
    lim: MotionLimits,
    k: np.ndarray,
    overlap: np.ndarray,
) -> np.ndarray:
    """Whether the blends of corners ``k`` with overlaps ``overlap`` stay reachable and
    within every limit."""
    offset = tab.duration[k] - overlap  # local time of segment k at the window start
    # uniform samples plus both sides of every phase switch of either profile inside the
    # window: the 1-D jerks are constant between switches, so no short piece is missed
    switches = np.concatenate((tab.bounds[k] - offset[:, None], tab.bounds[k + 1]), axis=1)
    extra = np.concatenate((switches - _SWITCH_EPS, switches + _SWITCH_EPS), axis=1)
    inside = (extra > 0.0) & (extra < overlap[:, None])
    e_row = np.nonzero(inside)[0]
    n_u = len(_FRACTIONS[_BLEND_SAMPLES])
    row = np.concatenate((np.repeat(np.arange(len(k)), n_u), e_row))  # sample -> blend
    sig = np.concatenate(((overlap[:, None] * _FRACTIONS[_BLEND_SAMPLES][None, :]).reshape(-1),
                          extra[inside]))
    ka = k[row]
    kb = ka + 1
    n_s = len(row)
    s, sd, sdd, sddd = _state(
        tab, np.concatenate((ka, kb)), np.concatenate((offset[row] + sig, sig))
    )
    ua, ub = u[ka], u[kb]

    def superposed(x: np.ndarray) -> np.ndarray:
        return ua * x[:n_s, None] + ub * x[n_s:, None]

    p = corners[kb] + ua * (s[:n_s] - tab.length[ka])[:, None] + ub * s[n_s:, None]
    pd, pdd, pddd = superposed(sd), superposed(sdd), superposed(sddd)
    sgn = 1.0 if side == "right" else -1.0
    q, bad = kinematics._ik_many_unchecked(p, sgn)
    qd, qdd, qddd = kinematics.joint_derivatives(q, pd, pdd, pddd)
    worst = worst_usage(lim, qd, qdd, qddd, pd, pdd, pddd)
    worst = np.where(bad, np.inf, worst)
    out = np.full(len(k), -np.inf)
    np.maximum.at(out, row, worst)
    return out <= 1.0
