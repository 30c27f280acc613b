"""``fault``: an e-stop or a driver fault. Stop, record, and stay until an explicit reset."""

from __future__ import annotations

from harvester.hardware import HardwareError
from harvester.records import FailureReason
from states.context import Context
from states.retreat import finish


def run(ctx: Context) -> str | None:
    ctx.log.error("fault", reason=ctx.fault)
    try:
        state = ctx.devices.arm.read_state()
        if not state.estop:
            ctx.devices.arm.stop()
    except HardwareError as exc:  # the link itself may be the fault
        ctx.log.error("stop_failed", error=str(exc))
    if ctx.attempt is not None:
        reason = (
            FailureReason.EMERGENCY_STOP
            if ctx.fault and "emergency" in ctx.fault
            else FailureReason.DRIVER_FAULT
        )
        ctx.failure = (reason, "whole", ctx.fault or "")
        finish(ctx, success=False)
    return None  # stays here: only reset() leaves
