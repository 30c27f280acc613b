"""``cut``: close the fingers, check the berry is inside and the fingers closed fully, cut.

Fingers that stop short of closed mean an obstacle is caught between them
(``fingers_not_closed``), known as soon as they stop moving
(:func:`~states.actions.closed_or_stalled`) rather than at the sensor timeout; a berry the
IR sensors should see and do not (:func:`~states.separate.presence_expected`) has been
lost (``berry_lost``); a cutter that does not report done, or jams, is ``cut_failed``.
"""

from __future__ import annotations

from harvester.hardware import CutterState
from harvester.records import FailureReason, Outcome
from states.actions import StageAbort, closed_or_stalled, wait_for
from states.context import Context
from states.separate import presence_expected, record


def run(ctx: Context) -> str:
    g = ctx.config.gripper
    timeout = ctx.config.harvest.sensor_timeout_s
    gripper = ctx.devices.gripper
    gripper.close()
    # fingers that stop on something end the wait at once (gripper.stall_window_s)
    reading = wait_for(ctx, closed_or_stalled(ctx, g.closed_tolerance), timeout)
    if reading.finger_opening > g.closed_tolerance:
        raise StageAbort(
            FailureReason.FINGERS_NOT_CLOSED,
            f"fingers stopped at {reading.finger_opening:.2f} open",
        )
    if not reading.berry_present and presence_expected(ctx):
        raise StageAbort(FailureReason.BERRY_LOST, "the berry left the gripper before the cut")
    gripper.cut()
    reading = wait_for(ctx, lambda r: r.cutter in (CutterState.DONE, CutterState.JAMMED), timeout)
    if reading.cutter is not CutterState.DONE:
        raise StageAbort(FailureReason.CUT_FAILED, f"cutter {reading.cutter.value}")
    assert ctx.attempt is not None and ctx.attempt.plan is not None
    top = ctx.attempt.plan.top
    record(ctx, "top", Outcome.SUCCESS, drag=None if top is None else top.direction)
    return "cut"
