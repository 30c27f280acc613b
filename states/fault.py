"""``fault``: an e-stop, a driver fault, or a controller error (an unexpected exception, a
bug). Stop, record, and stay until an explicit reset."""

from __future__ import annotations

from harvester.records import FailureReason
from states.context import Context
from states.retreat import finish


def run(ctx: Context) -> str | None:
    ctx.log.error("fault", reason=ctx.fault)
    arm = ctx.devices.arm
    try:
        estop = arm.read_state().estop
    except Exception as exc:  # the link itself may be the fault: stop all the same
        ctx.log.error("state_unreadable", error=str(exc), type=type(exc).__name__)
        estop = False
    if not estop:
        try:
            arm.stop()
        except Exception as exc:  # nothing more to do from here; the record comes first
            ctx.log.error("stop_failed", error=str(exc), type=type(exc).__name__)
    if ctx.attempt is not None:
        reason = ctx.fault_reason or (
            FailureReason.EMERGENCY_STOP
            if ctx.fault and "emergency" in ctx.fault
            else FailureReason.DRIVER_FAULT
        )
        ctx.failure = (reason, "whole", ctx.fault or "")
        finish(ctx, success=False)
    return None  # stays here: only reset() leaves
