"""``retreat`` (the cycle's return): down out of the canopy, deliver to the punnet, next."""

from __future__ import annotations

import numpy as np

from harvester.perception.roi import stage_obstacles
from harvester.records import Outcome
from states.actions import berry_kept, gripper_monitor, move_through, wait_for
from states.context import AttemptSummary, Context
from states.separate import record

#: How long the IR sensors must miss the berry on the way to the punnet to call it lost, s.
LOST_AFTER_S = 0.3


def down_and_away(ctx: Context) -> np.ndarray:
    """Straight down to the travel height, then across to the punnet."""
    here = ctx.tool_point()
    safe = ctx.config.harvest.safe_z
    punnet = np.array(ctx.config.harvest.punnet)
    return np.array([[here[0], here[1], safe], [punnet[0], punnet[1], safe], punnet])


def finish(ctx: Context, success: bool) -> None:
    """Close the attempt's record and add it to the run summary."""
    attempt = ctx.attempt
    assert attempt is not None
    elapsed = ctx.devices.clock() - attempt.started
    reason, stage = (None, None)
    if not success and ctx.failure is not None:
        reason, stage, _ = ctx.failure
    ctx.store.finish_attempt(
        attempt.record_id,
        Outcome.SUCCESS if success else Outcome.FAILURE,
        reason,
        stage,
        elapsed,
    )
    if stage in ("bottom", "central", "top"):
        record(ctx, stage, Outcome.FAILURE, reason=reason.value if reason else None)
    # where the attempt's time went (``states.phases``): detect and the manipulation time
    record(ctx, "whole", Outcome.SUCCESS if success else Outcome.FAILURE,
           phases=ctx.phases.take(ctx.devices.clock()))
    ctx.results.append(
        AttemptSummary(
            record_id=attempt.record_id,
            target_centre=attempt.target.centre,
            success=success,
            failure_reason=reason,
            failure_stage=stage,
            manipulation_time_s=elapsed,
            stages=dict(attempt.stages),
            obstacles=stage_obstacles(attempt.target.occupancy),
        )
    )
    ctx.attempt = None
    ctx.failure = None


def run(ctx: Context) -> str:
    # The cut berry rolls in the closed cup on the way; it counts as lost only when the IR
    # sensors stay blind to it for a while.
    move_through(ctx, down_and_away(ctx), gripper_monitor(ctx, berry_kept, LOST_AFTER_S))
    ctx.devices.gripper.open()
    wait_for(ctx, lambda r: not r.berry_present, ctx.config.harvest.sensor_timeout_s)
    finish(ctx, success=True)
    return "delivered"
