"""An arm's side of the coordinator: the ``detect`` stage's target chooser
(:attr:`states.context.Context.chooser`).

Each time ``detect`` has its candidates, the client tells the coordinator how the arm's
last attempt ended, where its tool is and what it can pick (row frame: the arm frame
moved by the arm's base along the row), and does what the reply says: pick candidate
``i``; wait (first out of the way, to its punnet, when the coordinator says so; then
``wait_s`` of simulated or real time; then ``detect`` looks again); or finish (out of
the way too, so the idle arm blocks nobody).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from harvester.app.coordinator.transport import Transport
from harvester.hardware import HardwareError
from harvester.perception.pipeline import Target
from states.actions import StageAbort
from states.context import AGAIN, Context
from states.retreat import to_punnet

#: How close [m] the tool must be to the punnet to count as out of the way there.
AT_PUNNET = 0.01


class ArmClient:
    """Arm ``arm`` (base ``base_x`` [m] along the row) asking the coordinator through
    ``transport``; waits ``wait_s`` [s] between looks, at most ``max_wait_s`` in all.
    ``section``: which section of the row this is (the daemon's section index, sent with
    ``choose`` and ``leave``: the coordinator starts a fresh section when the arms move
    on); ``None`` sends none (one section, as in ``harvester evaluate --arms 2``)."""

    def __init__(self, arm: int, base_x: float, transport: Transport, wait_s: float = 0.5,
                 max_wait_s: float = 120.0, section: int | None = None) -> None:
        self.arm = arm
        self.section = section
        self.base_x = float(base_x)
        self.transport = transport
        self.wait_s = wait_s
        self.max_wait_s = max_wait_s
        self.waited_s = 0.0
        self.hand_overs = 0
        self._seen = 0  # ctx.results already reported
        self._working = False  # a target given, its arrival not yet told

    def _finished(self, ctx: Context) -> bool | None:
        new = ctx.results[self._seen:]
        self._seen = len(ctx.results)
        return None if not new else bool(new[-1].success)

    def _tool_x(self, ctx: Context) -> float:
        return float(ctx.tool_point()[0]) + self.base_x

    def _out_of_the_way(self, ctx: Context) -> None:
        punnet = np.array(ctx.config.harvest.punnet, dtype=float)
        if np.linalg.norm(ctx.tool_point() - punnet) > AT_PUNNET:
            try:
                to_punnet(ctx, straight=True)
            except (StageAbort, HardwareError) as exc:  # it stays where it is (and says so)
                ctx.log.warning("coordinator_move_failed", arm=self.arm, error=str(exc))

    def __call__(self, ctx: Context, candidates: list[Target]) -> Target | str | None:
        msg: dict[str, Any] = {
            "kind": "choose", "arm": self.arm, "time": ctx.devices.clock(),
            "finished": self._finished(ctx),
            "tool_x": self._tool_x(ctx),
            "punnet_x": float(ctx.config.harvest.punnet[0]) + self.base_x,
            "candidates": [[float(t.centre[0]) + self.base_x, float(t.centre[1]),
                            float(t.centre[2]), float(t.box.lo[2])] for t in candidates],
        }
        if self.section is not None:
            msg["section"] = self.section
        reply = self.transport.request(msg)
        kind = reply.get("kind")
        if kind == "target":
            self.hand_overs += bool(reply.get("handed_over"))
            ctx.log.info("coordinator_target", arm=self.arm, index=reply["index"],
                         handed_over=bool(reply.get("handed_over")))
            self._working = True
            return candidates[int(reply["index"])]
        if kind == "wait" and self.waited_s < self.max_wait_s:
            if reply.get("move"):
                self._out_of_the_way(ctx)
            ctx.devices.sleep(self.wait_s)
            self.waited_s += self.wait_s
            return AGAIN
        if kind not in ("wait", "done"):
            raise RuntimeError(f"coordinator: {reply}")
        ctx.log.info("coordinator_done", arm=self.arm, reply=kind)
        self.leave(ctx, move=True)
        return None

    def on_enter(self, state: str, ctx: Context) -> None:
        """The machine's state hook: entering the separation, the arm is at its target."""
        if self._working and state.startswith("separate"):
            self._working = False
            self.transport.request({
                "kind": "arrived", "arm": self.arm, "tool_x": self._tool_x(ctx),
                "punnet_x": float(ctx.config.harvest.punnet[0]) + self.base_x})

    def leave(self, ctx: Context, move: bool = False, away: bool = False) -> None:
        """Tell the coordinator this arm stops (moving out of the way first if ``move``;
        ``away``: it leaves the row)."""
        if move:
            self._out_of_the_way(ctx)
        msg: dict[str, Any] = {"kind": "leave", "arm": self.arm,
                               "finished": self._finished(ctx), "tool_x": self._tool_x(ctx),
                               "away": away}
        if self.section is not None:
            msg["section"] = self.section
        self.transport.request(msg)
