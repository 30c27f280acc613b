"""The coordinator: one :class:`~harvester.app.coordinator.core.Section` and the messages
that change it.

Messages are JSON objects (what a transport carries):

* ``{"kind": "choose", "arm": k, "finished": null | true | false, "tool_x": x,
  "punnet_x": x, "candidates": [[x, y, z, low], ...]}``: arm ``k`` (its last attempt
  ended with ``finished``: picked or not; ``null`` if it had none since it last asked) is
  idle with its tool at ``tool_x`` and can pick ``candidates`` (row frame, metres;
  ``[x, y, z, bottom of the box]``; an optional ``"time"`` is only logged);
  the reply is ``{"kind": "target", "index": i, "handed_over": bool, ...}`` (candidate
  ``i`` is its next target), ``{"kind": "wait", "move": bool, ...}`` (``move``: out of
  the way first) or ``{"kind": "done", ...}``;
* ``{"kind": "leave", "arm": k, "finished": null | true | false, "tool_x": x,
  "away": bool}``: arm ``k`` stops (its run ended); a target it was still working on is
  handed over; it stays parked at ``tool_x`` unless it is ``away`` (gone from the row).
  Reply ``{"kind": "ok"}``.

* ``{"kind": "arrived", "arm": k, "tool_x": x, "punnet_x": x}``: arm ``k`` is at its
  target (it starts the separation): its claim shrinks to the target and its punnet.
  Reply ``{"kind": "ok"}``.

* ``{"kind": "ping"}``: changes nothing; reply ``{"kind": "ok"}``.

Sections. ``choose`` and ``leave`` may carry ``"section": n`` (an arm daemon's section
index). The first one seen is the current section; a ``choose`` for another section is
answered ``wait`` until every arm the coordinator knows of (the expected ones, and any
other that told it something) has left the current one ``away``; then the coordinator
starts afresh on that section (nothing picked, claimed or aborted). A ``leave`` for a
section other than the current one changes nothing. Messages without ``"section"`` are all
one section (``harvester evaluate --arms 2``).

Anything else is answered ``{"kind": "error", "message": ...}``.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Iterable
from typing import Any

from harvester.app.coordinator import core


class Coordinator:
    """The coordinator of one section (thread-safe: one message at a time)."""

    def __init__(self, rules: core.Rules | None = None, expect: Iterable[int] = (),
                 trace: bool = False) -> None:
        self.rules = rules or core.Rules()
        #: The arms on the row: no target is given before each of them has told what it
        #: can pick (or left), so the first arm to ask does not take the other's share.
        self.expect = set(expect)
        self.section = core.Section()
        #: The current section's id (``None``: none seen yet) and the arms gone from it.
        self.section_id: Any = None
        self.gone: set[int] = set()
        self.counts: Counter[str] = Counter()  # targets, hand-overs, waits, dones
        #: Every message and its reply, in order (kept only with ``trace=True``).
        self.trace: list[tuple[dict[str, Any], dict[str, Any]]] | None = [] if trace else None
        self._lock = threading.Lock()

    def handle(self, message: dict[str, Any]) -> dict[str, Any]:
        reply = self._handle(message)
        if self.trace is not None:
            self.trace.append((message, reply))
        return reply

    def _handle(self, message: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            try:
                kind = message["kind"]
                if kind == "choose":
                    return self._choose(message)
                if kind == "leave":
                    return self._leave(message)
                if kind == "arrived":
                    return self._arrived(message)
                if kind == "ping":
                    return {"kind": "ok"}
                return {"kind": "error", "message": f"unknown message kind {kind!r}"}
            except (KeyError, TypeError, ValueError, IndexError) as exc:
                return {"kind": "error", "message": f"bad message: {exc!r}"}

    def _ended(self, arm: int, finished: Any) -> None:
        if finished is not None:
            self.section = core.finish(self.section, arm, bool(finished))

    def _next_section(self, arm: int, section: Any) -> bool:
        """Whether arm ``arm``'s message for ``section`` may go on (a fresh section is
        started when every other known arm has left the current one)."""
        if section is None or section == self.section_id:
            return True
        if self.section_id is None:
            self.section_id = section
            return True
        known = self.expect | set(self.section.detections) | set(self.section.working) \
            | set(self.section.parked)
        if known - self.gone - {arm}:
            return False
        self.section, self.section_id, self.gone = core.Section(), section, set()
        self.counts["sections"] += 1
        return True

    def _choose(self, m: dict[str, Any]) -> dict[str, Any]:
        arm = int(m["arm"])
        tool_x = float(m["tool_x"])
        if not self._next_section(arm, m.get("section")):
            self.counts["waits"] += 1  # the other arms are still on the last section
            return {"kind": core.WAIT, "index": None, "handed_over": False, "move": False}
        self.gone.discard(arm)  # back on the row
        self._ended(arm, m.get("finished"))
        if arm in self.section.working:  # it asks again without having finished: give up
            self.section = core.finish(self.section, arm, False)
        candidates = [core.Candidate((float(c[0]), float(c[1]), float(c[2])), float(c[3]))
                      for c in m["candidates"]]
        s = core.park(core.back(self.section, arm), arm, tool_x, self.rules)
        s = core.detected(s, arm, candidates)
        if any(k not in s.detections for k in self.expect):
            choice = core.Choice(core.WAIT)  # not everybody has told what it sees yet
        else:
            choice = core.choose(s, arm, tool_x, float(m["punnet_x"]), self.rules)
        if choice.kind == core.TARGET:
            assert choice.index is not None
            s = core.claim(s, arm, candidates[choice.index], choice)
            self.counts["targets"] += 1
            self.counts["hand_overs"] += choice.handed_over
        else:
            self.counts[f"{choice.kind}s"] += 1
        self.section = s
        return {"kind": choice.kind, "index": choice.index, "handed_over": choice.handed_over,
                "move": choice.move}

    def _arrived(self, m: dict[str, Any]) -> dict[str, Any]:
        self.section = core.arrived(self.section, int(m["arm"]), float(m["tool_x"]),
                                    float(m["punnet_x"]), self.rules)
        return {"kind": "ok"}

    def _leave(self, m: dict[str, Any]) -> dict[str, Any]:
        arm = int(m["arm"])
        section = m.get("section")
        if section is not None and self.section_id is not None and section != self.section_id:
            return {"kind": "ok"}  # an arm behind (or ahead): nothing of this section
        if section is not None and self.section_id is None:
            self.section_id = section
        if m.get("away"):
            self.gone.add(arm)
        self._ended(arm, m.get("finished"))
        self.section = core.finish(self.section, arm, False)
        if m.get("away"):  # the arm left the row (one arm moved to its next base)
            self.section = core.depart(self.section, arm)
        else:
            self.section = core.leave(self.section, arm, float(m["tool_x"]), self.rules)
        self.section = core.detected(self.section, arm, ())
        return {"kind": "ok"}
