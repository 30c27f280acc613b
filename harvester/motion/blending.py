"""Corner blending: overlapping consecutive straight segments in time (step 4 of
:mod:`harvester.motion.trajectory`).

While both segments of a corner run, the tool moves on the superposition of the two
straight motions, which rounds the corner inside the angle; the overlap is the largest that
keeps within the blend tolerance of the corner and the polyline and within every limit.

The search evaluates the profiles through :class:`~harvester.motion.profiles.FlatProfiles`,
the per-phase coefficients of all segments flattened once per call of :func:`blend`, and
the joints through :meth:`ScaraKinematics._ik_rates`, inverse kinematics and joint rates in
one pass over coordinate rows: the same formulas, in the same floating-point order, as
:meth:`Profiles.evaluate`, :meth:`ScaraKinematics._ik_many_unchecked` and
:meth:`ScaraKinematics.joint_derivatives`, with fewer array operations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from harvester.motion.limits import MotionLimits, order_usage
from harvester.motion.profiles import FlatProfiles, Profiles
from harvester.motion.scara import Elbow, ScaraKinematics

_BLEND_SAMPLES = 16  # uniform time samples per overlap window in the blend search
_BLEND_CANDIDATES = 2.0 ** (-np.arange(12) / 2.0)  # overlap candidates, fractions of the max
_LADDER_PARTS = (slice(0, 6), slice(6, None))  # candidates evaluated per geometric call
_BLEND_ITERATIONS = 4  # bisection steps refining the best geometric candidate
_BLEND_LIMIT_ITERATIONS = 4  # bisection steps when a blend exceeds a limit
_BLEND_TINY = 0.02  # fraction of the geometric overlap that must be within limits to blend
# bisection levels evaluated per call of the predicate (all 2^depth - 1 midpoints of the
# subtree at once, so fewer, larger calls; the midpoints walked are the sequential ones)
_GEOMETRY_DEPTH = 2
_LIMIT_DEPTH = 2
_SWITCH_EPS = 1e-9  # s: limit samples on both sides of every phase switch
_PLUS_MINUS_EPS = np.array([[-_SWITCH_EPS], [_SWITCH_EPS]])  # x - eps is x + (-eps) exactly
# uniform window fractions for the ladder, the bisection and the closest approach
_FRACTIONS = {m: np.linspace(0.0, 1.0, m) for m in (_BLEND_SAMPLES // 2, _BLEND_SAMPLES,
                                                    8 * _BLEND_SAMPLES)}


@dataclass(frozen=True, eq=False)
class _Table:
    """What the search needs of the segments, laid out once per call of :func:`blend`: the
    flattened profiles, durations and lengths, per corner the phase starts of both its
    segments ``pairs`` ``(n - 1, 16)``, the corner points ``ct`` ``(3, n + 1)`` and
    directions ``ut`` ``(3, n)`` as coordinate rows, and per corner ``cos`` and ``sin`` of
    its turn."""

    prof: FlatProfiles
    duration: np.ndarray
    length: np.ndarray
    pairs: np.ndarray
    ct: np.ndarray
    ut: np.ndarray
    cos: np.ndarray
    sin: np.ndarray


def _table(profiles: Profiles, corners: np.ndarray, u: np.ndarray) -> _Table:
    cos = np.clip(np.sum(u[:-1] * u[1:], axis=1), -1.0, 1.0)
    return _Table(
        prof=FlatProfiles.of(profiles),
        duration=profiles.duration,
        length=profiles.length,
        pairs=np.concatenate((profiles.bounds[:-1], profiles.bounds[1:]), axis=1),
        ct=np.ascontiguousarray(corners.T),
        ut=np.ascontiguousarray(u.T),
        cos=cos,
        sin=np.sqrt(1.0 - cos * cos),
    )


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
    tab = _table(profiles, corners, u)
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
        good = _within_limits(kinematics, tab, side, lim, np.concatenate((pending, pending)), both)
        ok_full, ok_tiny = good[:m], good[m:]
        overlap[pending[~ok_tiny]] = 0.0
        failed = pending[ok_tiny & ~ok_full]
        # bisection between the tiny overlap (within limits) and the failed one
        overlap[failed] = _bisect(
            lambda i, x: _within_limits(kinematics, tab, side, lim, failed[i], x),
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
    cand = hi[:, None] * _BLEND_CANDIDATES[None, :]  # (c, g), descending
    # the ladder in two halves, the larger candidates first: the smaller ones only for
    # the corners where none of those is within the tolerance (only the first one that
    # is counts, and most corners have one there)
    ok = np.zeros(cand.shape, dtype=bool)
    todo = rows
    for part in _LADDER_PARTS:
        if len(todo) == 0:
            break
        sub = cand[todo, part]
        good, _ = _geometry(tab, tolerance, k[todo].repeat(sub.shape[1]), sub.reshape(-1),
                            _BLEND_SAMPLES // 2)
        ok[todo, part] = good.reshape(sub.shape)
        todo = todo[~ok[todo].any(axis=1)]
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
    done = 0
    while done < steps:
        d = min(depth, steps - done)
        mids = _tree(lo, hi, d)
        every = np.concatenate(mids, axis=1)  # (n, 2^d - 1)
        good = predicate(np.arange(n).repeat(every.shape[1]), every.reshape(-1))
        lo, hi = _descend(lo, hi, mids, good.reshape(n, -1))
        done += d
    return lo


def _tree(lo: np.ndarray, hi: np.ndarray, d: int) -> list[np.ndarray]:
    """The midpoints of the first ``d`` levels of every item's bisection tree between
    ``lo`` and ``hi``, ``(n, 2^level)`` per level: node ``i`` of a level has the children
    ``2 i`` (where its midpoint fails) and ``2 i + 1`` (where it holds)."""
    n = len(lo)
    lows, highs, mids = lo[:, None], hi[:, None], []
    for level in range(d):
        mid = 0.5 * (lows + highs)
        mids.append(mid)
        if level + 1 < d:
            lows = np.stack((lows, mid), axis=2).reshape(n, -1)
            highs = np.stack((mid, highs), axis=2).reshape(n, -1)
    return mids


def _descend(
    lo: np.ndarray, hi: np.ndarray, mids: list[np.ndarray], good: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``lo`` and ``hi`` after walking down the tree of midpoints ``mids`` (:func:`_tree`)
    by what the predicate says at them, ``good`` ``(n, 2^d - 1)``, level by level."""
    rows = np.arange(len(lo))
    node = np.zeros(len(lo), dtype=np.intp)
    first = 0
    for level, level_mids in enumerate(mids):
        holds = good[rows, first + node]
        mid = level_mids[rows, node]
        lo = np.where(holds, mid, lo)
        hi = np.where(holds, hi, mid)
        node = 2 * node + holds
        first += 1 << level
    return lo, hi


def _distances(
    tab: _Table, k: np.ndarray, overlap: np.ndarray, m: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Window times ``sigma`` ``(len(k), m)`` and, at them (flat, ``len(k) m``), the
    distances ``ra`` that segment ``k`` still has to go and ``rb`` that ``k + 1`` has
    gone."""
    sigma = np.multiply.outer(overlap, _FRACTIONS[m])
    ka = k.repeat(m)
    sig = sigma.reshape(-1)
    n_s = len(sig)
    start = (tab.duration.take(k) - overlap).repeat(m)
    start += sig
    s = tab.prof.position(np.concatenate((ka, ka + 1)), np.concatenate((start, sig)))
    ra = tab.length.take(ka)
    ra -= s[:n_s]
    return sigma, ra, s[n_s:]


def _to_corner(ra: np.ndarray, rb: np.ndarray, cos: np.ndarray) -> np.ndarray:
    """``sqrt(max(ra^2 + rb^2 - 2 ra rb cos, 0))``, same-shape operands, in place."""
    d = ra * ra
    d += rb * rb
    t = ra * 2.0
    t *= rb
    t *= cos
    d -= t
    np.maximum(d, 0.0, out=d)
    return np.sqrt(d, d)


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
    cos, sin = tab.cos.take(k).repeat(m), tab.sin.take(k).repeat(m)
    to_corner = _to_corner(ra, rb, cos)
    # distance to segment k (points C - t u_k, t >= 0) and to segment k + 1
    d_a = np.where(ra - rb * cos >= 0.0, rb * sin, to_corner)
    d_b = np.where(rb - ra * cos >= 0.0, ra * sin, to_corner)
    dev = np.minimum(d_a, d_b, out=d_a).reshape(len(k), m)
    to_corner = to_corner.reshape(len(k), m)
    ok = (to_corner.min(axis=1) <= tolerance) & (dev.max(axis=1) <= tolerance)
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
    to_corner = _to_corner(ra, rb, tab.cos.take(k).repeat(m)).reshape(len(k), m)
    closest[blended] = sigma[np.arange(len(k)), np.argmin(to_corner, axis=1)][which]
    return closest


def _within_limits(
    kinematics: ScaraKinematics,
    tab: _Table,
    side: Elbow,
    lim: MotionLimits,
    k: np.ndarray,
    overlap: np.ndarray,
) -> np.ndarray:
    """Whether the blends of corners ``k`` with overlaps ``overlap`` stay reachable and
    within every limit: sampled uniformly plus on both sides of every phase switch of
    either profile inside the window (the 1-D jerks are constant between switches, so no
    short piece is missed)."""
    m = len(k)
    offset = tab.duration.take(k) - overlap  # local time of segment k at the window start
    switches = tab.pairs.take(k, axis=0)  # phase starts of segments k and k + 1
    switches[:, :8] -= offset[:, None]
    extra = (switches[:, None, :] + _PLUS_MINUS_EPS).reshape(m, -1)  # (s - eps, s + eps)
    at = np.flatnonzero((extra > 0.0) & (extra < overlap[:, None]))
    uniform = _FRACTIONS[_BLEND_SAMPLES]
    row = np.concatenate((np.arange(m).repeat(len(uniform)), at // extra.shape[1]))
    sig = np.concatenate((np.multiply.outer(overlap, uniform).reshape(-1), extra.take(at)))
    fails = _fails(kinematics, tab, lim, 1.0 if side == "right" else -1.0, k.take(row),
                   offset.take(row), sig)
    failed = np.zeros(m, dtype=bool)
    failed[row[fails]] = True
    return ~failed


def _fails(
    kinematics: ScaraKinematics,
    tab: _Table,
    lim: MotionLimits,
    sgn: float,
    ka: np.ndarray,
    offset: np.ndarray,
    sig: np.ndarray,
) -> np.ndarray:
    """Per sample, at window time ``sig`` of the blend of corner ``ka`` whose window starts
    at local time ``offset`` of segment ``ka``: whether the tool is unreachable there or
    beyond a limit (or the numbers are not)."""
    n = len(ka)
    kb = ka + 1
    s, rates = tab.prof.state(np.concatenate((ka, kb)), np.concatenate((offset + sig, sig)))
    # p = P_{k+1} + u_k (s_k - L_k) + u_{k+1} s_{k+1}, and its rates (per coordinate and
    # order, (3, 3, n)) superposed the same way, row by row (no broadcasting)
    sa, sb = s[:n] - tab.length.take(ka), s[n:]
    ua, ub = tab.ut.take(ka, axis=1), tab.ut.take(kb, axis=1)
    p = tab.ct.take(kb, axis=1)
    pr = np.empty((3, 3, n))
    for c in range(3):
        p[c] += ua[c] * sa
        p[c] += ub[c] * sb
        for o in range(3):
            x = np.multiply(ua[c], rates[o, :n], out=pr[c, o])
            x += ub[c] * rates[o, n:]
    _, bad, qr = kinematics._ik_rates(p, pr, sgn)
    assert qr is not None
    pr *= pr
    tool = pr[0] + pr[1]
    tool += pr[2]
    use = order_usage(lim, qr, np.sqrt(tool, out=tool))
    bad |= ~(np.maximum(np.maximum(use[0], use[1]), use[2]) <= 1.0)
    return bad
