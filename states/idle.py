"""``idle``: bring the arm up (enable, home) before the first detection."""

from __future__ import annotations

from states.context import Context


def run(ctx: Context) -> str:
    arm = ctx.devices.arm
    state = arm.read_state()
    if not state.enabled:
        arm.enable()
    if not arm.read_state().homed:
        arm.home()
    ctx.devices.gripper.open()
    return "start"
