"""Where an attempt's time goes: a stopwatch over the phases of :data:`harvester.stages.PHASES`.

The machine (:mod:`states.machine`) starts each state's phase before the state's work
(:data:`PHASE_OF`; a state with no phase, ``idle`` or ``done``, stops the clock and forgets
what was counted since the last attempt, which belongs to none),
:func:`states.actions.wait_for` takes its polling out into ``sensor_wait``, and
:func:`states.retreat.finish` takes the totals with the attempt's record. Time spent in the
machine's ``on_enter`` hook (the debug mode's step, a daemon's pause) counts in the state's
phase, as it counts in the manipulation time: the phases after ``detect`` add up to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: The phase of each state of the machine that has one.
PHASE_OF: dict[str, str] = {
    "detect": "detect",
    "align": "align",
    "separate.bottom_push": "bottom",
    "separate.upward_zigzag": "central",
    "separate.drag": "top",
    "cut": "cut",
    "retreat": "retreat",
    "abort": "retreat",
    "interrupted": "retreat",
    "fault": "retreat",  # braking to rest: the end of an attempt that a fault ends
}


@dataclass
class PhaseClock:
    """Seconds per phase since the last :meth:`take`; at most one phase runs at a time."""

    totals: dict[str, float] = field(default_factory=dict)
    current: str | None = None
    since: float = 0.0

    def enter(self, phase: str | None, now: float) -> str | None:
        """Stop the running phase at ``now`` and start ``phase`` (``None``: none); the
        phase that was running."""
        was = self.current
        if was is not None:
            self.totals[was] = self.totals.get(was, 0.0) + max(0.0, now - self.since)
        self.current, self.since = phase, now
        return was

    def reset(self) -> None:
        """Stop, and forget what was counted (time that belongs to no attempt)."""
        self.totals, self.current = {}, None

    def take(self, now: float) -> dict[str, float]:
        """The totals up to ``now`` (the running phase's share included); counting starts
        again from zero, the running phase still running."""
        self.enter(self.current, now)
        out, self.totals = self.totals, {}
        return out
