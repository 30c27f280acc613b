"""The coordinator's rules as pure functions of plain data (no I/O, no clock).

Positions are in the row frame (arm 0's arm frame: ``x`` along the row), metres. An arm's
*reservation* is the interval along the row its tool may sweep: while it works on a target,
the hull of where its tool is, the target and its punnet (where it goes afterwards),
widened by ``margin`` each side (the separation motions reach about 0.055 m off the
target's axis: push 0.050 m plus the zig-zag's 0.020 m sideways); while it is idle, where
its tool is, widened the same. The coordinator gives an arm a target only when the
reservation it would take keeps at least ``clearance`` to every other arm's reservation,
so two tool points are never closer than the clearance along the row as long as each tool
stays inside its reservation (which the simulation checks every control cycle).

Choice for an arm, among its own candidates (reachable, not yet tried by it) that nobody
picked and no other arm is working on:

1. a target another arm aborted on first (the hand-over);
2. then its share (:func:`share`): what only it detected, and its part of the berries both
   arms detected, split at one point along the row so that the arms' loads come out even;
3. then, rather than wait, a berry of another arm's share (the one furthest from the
   other arms first);
4. within each, slice by slice from left to right (``column`` wide, so the arms, both
   working the same way, keep apart; working from each end inwards, tried, made the arms
   meet in the middle at the end and wait for each other: README, "Two arms on one
   row"), the lowest first within a slice (the controller's own rule: the lowest berries
   are the obstacles below the others).

When every such candidate is blocked by the clearance, or another arm works on a berry
this arm could take over if that attempt aborts, the arm waits (and moves out of the way
first when it is an idle arm's place that blocks it, so two idle arms never block each
other); otherwise it is done. A candidate blocked by an arm that has *left* (it finished
and stays parked where it is, out of the way at its end of the row) is blocked for good:
it is no reason to wait.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType

Vec3 = tuple[float, float, float]
Interval = tuple[float, float]

TARGET, WAIT, DONE = "target", "wait", "done"


@dataclass(frozen=True)
class Rules:
    """``clearance`` [m]: the least distance along the row between two arms'
    reservations; ``margin`` [m]: how far a tool may move off the hull of its path;
    ``match_radius`` [m]: two detections this close are the same berry; ``column`` [m]:
    the width of the slices of the row an arm works through from left to right."""

    clearance: float = 0.25
    margin: float = 0.06
    match_radius: float = 0.03
    column: float = 0.10

    def __post_init__(self) -> None:
        if not (self.clearance >= 0 and self.margin >= 0 and self.match_radius > 0
                and self.column > 0):
            raise ValueError(f"bad coordinator rules {self}")


@dataclass(frozen=True)
class Candidate:
    """A berry an arm can pick: its centre (row frame) and the bottom of its box (the
    height the lowest-first rule compares)."""

    position: Vec3
    low: float


@dataclass(frozen=True)
class Claim:
    """An arm working on a target: where it is and the interval it reserved."""

    position: Vec3
    reserved: Interval
    handed_over: bool = False


@dataclass(frozen=True)
class Section:
    """What the coordinator knows of the section: every arm's latest candidates, who
    works on what, where the idle arms are (their reserved intervals), what was picked,
    the aborted attempts (arm, position), and the arms that have left (finished; parked
    for good)."""

    detections: Mapping[int, tuple[Candidate, ...]] = field(
        default_factory=lambda: MappingProxyType({}))
    working: Mapping[int, Claim] = field(default_factory=lambda: MappingProxyType({}))
    parked: Mapping[int, Interval] = field(default_factory=lambda: MappingProxyType({}))
    picked: tuple[Vec3, ...] = ()
    aborted: tuple[tuple[int, Vec3], ...] = ()
    left: frozenset[int] = frozenset()


@dataclass(frozen=True)
class Choice:
    """``kind`` is :data:`TARGET` (``index`` into the arm's candidates, the interval it
    reserves, whether it is a hand-over), :data:`WAIT` or :data:`DONE`."""

    kind: str
    index: int | None = None
    reserved: Interval | None = None
    handed_over: bool = False
    move: bool = False  # WAIT: an idle arm's place blocks it (idle arms move away)


def _with(mapping: Mapping, key: int, value: object | None) -> Mapping:
    new = dict(mapping)
    if value is None:
        new.pop(key, None)
    else:
        new[key] = value
    return MappingProxyType(new)


def near(a: Vec3, b: Vec3, radius: float) -> bool:
    """Whether two positions are closer than ``radius`` (the same berry)."""
    return math.dist(a, b) < radius


def swept(xs: Iterable[float], margin: float) -> Interval:
    """The interval along the row covering ``xs``, widened by ``margin`` each side."""
    values = list(xs)
    return (min(values) - margin, max(values) + margin)


def gap(a: Interval, b: Interval) -> float:
    """Distance between two intervals (negative when they overlap)."""
    return max(a[0] - b[1], b[0] - a[1])


def reservation(section: Section, arm: int) -> Interval | None:
    """The interval arm ``arm`` holds now (its claim's, else where it is parked)."""
    claim = section.working.get(arm)
    if claim is not None:
        return claim.reserved
    return section.parked.get(arm)


def others(section: Section, arm: int) -> list[Interval]:
    """Every other arm's reservation."""
    arms = set(section.working) | set(section.parked)
    out = []
    for k in sorted(arms - {arm}):
        r = reservation(section, k)
        if r is not None:
            out.append(r)
    return out


def compatible(interval: Interval, held: Iterable[Interval], clearance: float) -> bool:
    """Whether ``interval`` keeps ``clearance`` to every interval in ``held``."""
    return all(gap(interval, h) >= clearance for h in held)


def park(section: Section, arm: int, tool_x: float, rules: Rules) -> Section:
    """Arm ``arm`` is idle with its tool at ``tool_x``."""
    return replace(section, parked=_with(section.parked, arm, swept([tool_x], rules.margin)))


def detected(section: Section, arm: int, candidates: Sequence[Candidate]) -> Section:
    """Arm ``arm``'s latest candidates (they replace its earlier ones)."""
    return replace(section, detections=_with(section.detections, arm, tuple(candidates)))


def _same(p: Vec3, ps: Iterable[Vec3], radius: float) -> bool:
    return any(near(p, q, radius) for q in ps)


def share(section: Section, arm: int, rules: Rules) -> dict[int, int]:
    """Who should pick each of arm ``arm``'s open candidates (index -> arm): a candidate
    no other arm detected is its own; the candidates two arms detected (shared) are split
    at one point along the row, the left ones to the lower arm, so that the two arms'
    loads (their own open candidates, plus one for an attempt under way) come out as even
    as they can. With more than two arms, a shared candidate goes to the least loaded of
    the arms that detected it."""
    r = rules.match_radius
    gone = list(section.picked) + [c.position for c in section.working.values()]
    tried = {k: [p for a, p in section.aborted if a == k] for k in section.detections}
    open_: dict[int, list[Vec3]] = {
        k: [c.position for c in cs if not _same(c.position, gone, r)
            and not _same(c.position, tried.get(k, ()), r)]
        for k, cs in section.detections.items()}
    mine = section.detections.get(arm, ())
    owners: dict[int, list[int]] = {}
    for i, c in enumerate(mine):
        if _same(c.position, gone, r) or _same(c.position, tried.get(arm, ()), r):
            continue
        owners[i] = [arm] + [k for k, ps in open_.items() if k != arm and _same(c.position, ps, r)]
    load = {k: sum(1 for p in ps
                   if not any(_same(p, open_[j], r) for j in open_ if j != k))
            + (1 if k in section.working else 0)
            for k, ps in open_.items()}
    load.setdefault(arm, 0)
    out = {i: arm for i, ks in owners.items() if len(ks) == 1}
    shared = sorted((i for i, ks in owners.items() if len(ks) > 1),
                    key=lambda i: (mine[i].position[0], i))
    pairs = {tuple(sorted(owners[i])) for i in shared}
    if len(pairs) == 1 and len(next(iter(pairs))) == 2:
        a, b = next(iter(pairs))
        n = len(shared)
        # k shared ones (the leftmost) to a, the rest to b
        k = min(range(n + 1), key=lambda k: (max(load[a] + k, load[b] + n - k),
                                             abs(load[a] + k - load[b] - n + k), k))
        for j, i in enumerate(shared):
            out[i] = a if j < k else b
    else:
        for i in shared:
            k = min(owners[i], key=lambda k: (load.get(k, 0), k))
            out[i] = k
            load[k] = load.get(k, 0) + 1
    return out


def choose(section: Section, arm: int, tool_x: float, punnet_x: float,
           rules: Rules) -> Choice:
    """The next target for arm ``arm`` (tool at ``tool_x``, punnet at ``punnet_x``),
    by the rules of this module's docstring."""
    mine = section.detections.get(arm, ())
    r = rules.match_radius
    held = others(section, arm)
    # the places of arms that have left: they will not move (a candidate they block is
    # blocked for good)
    settled = [section.parked[k] for k in sorted(section.left - {arm})
               if k in section.parked and k not in section.working]
    held_working = [c.reserved for k, c in section.working.items() if k != arm]
    busy = [c.position for k, c in section.working.items() if k != arm]
    theirs_aborted = [p for k, p in section.aborted if k != arm]
    owner = share(section, arm, rules)
    best: tuple[tuple[int, int, float, float, int], Interval, bool] | None = None
    waiting = moving = False
    for i, c in enumerate(mine):
        p = c.position
        if i not in owner:  # picked, being picked by another arm, or tried by this one
            if _same(p, busy, r):
                waiting = True  # that attempt may abort and hand it over
            continue
        reserved = swept([tool_x, p[0], punnet_x], rules.margin)
        if not compatible(reserved, held, rules.clearance):
            if not compatible(reserved, settled, rules.clearance):
                continue  # blocked by an arm that has left: for good
            waiting = True
            moving = moving or compatible(reserved, held_working, rules.clearance)
            continue
        handed = _same(p, theirs_aborted, r)
        own = owner[i] == arm
        # hand-overs, then its own share slice by slice, then (rather than wait) another
        # arm's share, the berry furthest from the other arms first
        where = (float(math.floor(p[0] / rules.column)) if own
                 else -min((gap(reserved, h) for h in held), default=0.0))
        rank = (0 if handed else 1, 0 if own else 1, where, c.low, i)
        if best is None or rank < best[0]:
            best = (rank, reserved, handed)
    if best is not None:
        return Choice(TARGET, best[0][4], best[1], best[2])
    return Choice(WAIT if waiting else DONE, move=moving)


def claim(section: Section, arm: int, candidate: Candidate, choice: Choice) -> Section:
    """Arm ``arm`` takes ``candidate`` as ``choice`` said."""
    assert choice.kind == TARGET and choice.reserved is not None
    c = Claim(candidate.position, choice.reserved, choice.handed_over)
    return replace(section, working=_with(section.working, arm, c),
                   parked=_with(section.parked, arm, None))


def finish(section: Section, arm: int, success: bool) -> Section:
    """Arm ``arm``'s attempt ended: picked, or aborted (then its target is handed to the
    other arms: :func:`choose` ranks it first for them and never gives it to ``arm``
    again)."""
    c = section.working.get(arm)
    if c is None:
        return section
    # it keeps the claim's interval until it says where it is (park)
    done = replace(section, working=_with(section.working, arm, None),
                   parked=_with(section.parked, arm, c.reserved))
    if success:
        return replace(done, picked=(*section.picked, c.position))
    return replace(done, aborted=(*section.aborted, (arm, c.position)))


def depart(section: Section, arm: int) -> Section:
    """Arm ``arm`` has left the row: it holds no interval any more."""
    return replace(section, parked=_with(section.parked, arm, None))


def leave(section: Section, arm: int, tool_x: float, rules: Rules) -> Section:
    """Arm ``arm`` has finished and stays parked with its tool at ``tool_x`` (it will not
    move again unless it asks for a target again: :func:`back`)."""
    return replace(park(section, arm, tool_x, rules), left=section.left | {arm})


def back(section: Section, arm: int) -> Section:
    """Arm ``arm`` asks again: it has not left (any more)."""
    return replace(section, left=section.left - {arm}) if arm in section.left else section


def arrived(section: Section, arm: int, tool_x: float, punnet_x: float,
            rules: Rules) -> Section:
    """Arm ``arm`` is at its target (tool at ``tool_x``): from here it only works around
    the target and then goes to its punnet, so its claim shrinks to that (never grows)."""
    c = section.working.get(arm)
    if c is None:
        return section
    lo, hi = swept([c.position[0], tool_x, punnet_x], rules.margin)
    reserved = (max(lo, c.reserved[0]), min(hi, c.reserved[1]))
    if reserved[0] > reserved[1]:
        return section
    return replace(section, working=_with(section.working, arm, replace(c, reserved=reserved)))
