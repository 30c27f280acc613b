"""``abort``: the arm has already braked to rest; open, retreat straight down to the travel
height, record the failure with its reason, and go on with the next target."""

from __future__ import annotations

import numpy as np

from states.actions import gripper_evidence, move_through
from states.context import Context
from states.retreat import finish


def run(ctx: Context) -> str:
    reason = ctx.failure
    ctx.log.warning(
        "attempt_aborted",
        attempt=None if ctx.attempt is None else ctx.attempt.record_id,
        reason=None if reason is None else reason[0].value,
        stage=None if reason is None else reason[1],
        detail=None if reason is None else reason[2],
    )
    if ctx.attempt is not None:
        ctx.attempt.evidence["abort"] = gripper_evidence(ctx)  # before the fingers open
    ctx.devices.gripper.open()
    here = ctx.tool_point()
    safe = ctx.travel_height()
    if here[2] > safe:
        move_through(ctx, np.array([[here[0], here[1], safe]]))
    if ctx.attempt is not None:
        finish(ctx, success=False)
    return "recovered"
