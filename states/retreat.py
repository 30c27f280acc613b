"""``retreat`` (the cycle's return): store the berry or deliver it, leave the canopy, next.

With a berry store in the gripper (``gripper.store_capacity`` > 0, as on Xiong's gripper)
the cut berry drops from the closed cup into the store while the arm goes straight down
out of the canopy to the travel height; the fingers open on the way once the berry is in
the store and the tool is below the target's entry point, ready for the next target.
Where a neighbour may be caught in the cup with the target
(``harvest.release_before_descent``, :func:`release_first`), the arm first waits at the
cut for the store and opens the fingers there, so that the neighbour is let go instead of
pulled down. The
arm goes to the punnet only when the store is full (and at the end of the section:
``unload``). A berry the store does not take (a full or missing store, a second body in
the cup) goes to the punnet in the cup as without a store: across from the travel
height, open, and the store is emptied there too.
"""

from __future__ import annotations

import numpy as np

from harvester.motion.executor import CycleInfo, Monitor
from harvester.perception.roi import stage_obstacles
from harvester.records import Outcome
from states.actions import berry_kept, gripper_monitor, move_joint, move_through, wait_for
from states.context import AttemptSummary, Context
from states.separate import record

#: How long the IR sensors must miss the berry on the way to the punnet to call it lost, s.
LOST_AFTER_S = 0.3


def to_punnet(ctx: Context, monitor: Monitor | None = None, straight: bool = False) -> None:
    """Straight down to the travel height (when above it), then to the punnet by a
    joint-interpolated move below the plants (``straight``: along straight lines, across
    at the travel height and down, as a coordinator that reserves the straight way
    needs)."""
    here = ctx.tool_point()
    safe = ctx.travel_height()
    punnet = np.array(ctx.config.harvest.punnet, dtype=float)
    if straight:
        low = min(safe, float(here[2]))
        move_through(ctx, np.array([[here[0], here[1], low], [punnet[0], punnet[1], low],
                                    punnet]), monitor)
        return
    if here[2] > safe + 1e-6:
        move_through(ctx, np.array([[here[0], here[1], safe]]), monitor)
    move_joint(ctx, punnet, monitor)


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
    # where the attempt's time went (``states.phases``): detect and the manipulation time;
    # for a failure also what the gripper read when it went wrong (Attempt.evidence)
    evidence = {} if success else {"evidence": attempt.evidence}
    record(ctx, "whole", Outcome.SUCCESS if success else Outcome.FAILURE,
           phases=ctx.phases.take(ctx.devices.clock()), **evidence)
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


def store_room(ctx: Context) -> int | None:
    """How many berries the gripper's store holds now, when it has room for one more;
    ``None`` when it has none (full, or ``gripper.store_capacity`` 0)."""
    capacity = ctx.config.gripper.store_capacity
    stored = ctx.devices.gripper.read().stored
    return stored if 0 <= stored < capacity else None


def open_below(ctx: Context, z: float, before: int) -> Monitor:
    """A monitor that opens the fingers once, as soon as the tool is at or below ``z``
    (out of the target's layers) and the store holds more than ``before`` berries (the
    cut berry has left the cup), so that they are open for the next target."""
    opened = [False]

    def monitor(info: CycleInfo) -> str | None:
        if not opened[0] and float(info.state.position[2]) <= z:
            if ctx.devices.gripper.read().stored > before:
                ctx.devices.gripper.open()
                opened[0] = True
        return None

    return monitor


def leave_canopy(ctx: Context, before: int) -> None:
    """Straight down from the cut to the travel height while the berry drops into the
    store, opening the fingers on the way once it is there and the tool is below the
    target's entry point."""
    here = ctx.tool_point()
    attempt = ctx.attempt
    entry = float(here[2])
    if attempt is not None and attempt.plan is not None:
        entry = float(attempt.plan.waypoints[0][2])
    low = min(ctx.travel_height(), entry, float(here[2]))
    if here[2] > low:
        move_through(ctx, np.array([[here[0], here[1], low]]), open_below(ctx, entry, before))


def release_first(ctx: Context) -> bool:
    """Whether to open the fingers at the cut before going down
    (``harvest.release_before_descent``)."""
    mode = ctx.config.harvest.release_before_descent
    if mode != "when_obstacles":
        return mode == "always"
    attempt = ctx.attempt
    if attempt is None:
        return True
    seen = stage_obstacles(attempt.target.occupancy)
    return seen["bottom"] > 0 or seen["central"] > 0


def store_berry(ctx: Context, before: int) -> bool:
    """Move the cut berry into the gripper's store (holding ``before`` berries) on the way
    down out of the canopy (or, :func:`release_first`, at the cut, opening the fingers to
    ``harvest.release_opening`` there before going down); whether it went in (the store
    counts one more, the cup is empty). The fingers are open afterwards when it did."""
    gripper = ctx.devices.gripper
    gripper.store()
    h = ctx.config.harvest
    if release_first(ctx):
        reading = wait_for(ctx, lambda r: r.stored > before, h.sensor_timeout_s)
        if reading.stored > before:
            gripper.open()
            wait_for(ctx, lambda r: r.finger_opening >= h.release_opening,
                     ctx.config.gripper.open_time_s * h.release_opening + 0.2)
    leave_canopy(ctx, before)
    reading = wait_for(ctx, lambda r: r.stored > before and not r.berry_present,
                       h.sensor_timeout_s)
    if reading.stored > before and not reading.berry_present:
        gripper.open()  # (again, harmless, when it opened on the way)
        return True
    ctx.log.warning("berry_not_stored", stored=reading.stored,
                    capacity=ctx.config.gripper.store_capacity,
                    berry_present=reading.berry_present)
    return False


def deliver(ctx: Context, in_cup: bool) -> None:
    """To the punnet: release the berry in the cup (``in_cup``: it rolls in the closed cup
    on the way and counts as lost only when the IR sensors stay blind to it for
    :data:`LOST_AFTER_S`) and empty the store."""
    to_punnet(ctx, gripper_monitor(ctx, berry_kept, LOST_AFTER_S) if in_cup else None)
    gripper = ctx.devices.gripper
    if in_cup:
        gripper.open()
        wait_for(ctx, lambda r: not r.berry_present, ctx.config.harvest.sensor_timeout_s)
    unload_store(ctx)


def unload_store(ctx: Context) -> None:
    """Empty the gripper's store (the arm at the punnet) and wait until it reads empty;
    nothing to do when it is."""
    gripper = ctx.devices.gripper
    if gripper.read().stored <= 0:
        return
    gripper.unload()
    reading = wait_for(ctx, lambda r: r.stored == 0, ctx.config.harvest.sensor_timeout_s)
    if reading.stored:
        ctx.log.warning("store_not_emptied", stored=reading.stored)


def run(ctx: Context) -> str:
    before = store_room(ctx)
    if before is not None and store_berry(ctx, before):
        if store_room(ctx) is None:  # full now: empty it before the next target
            deliver(ctx, in_cup=False)
    else:
        deliver(ctx, in_cup=True)
    finish(ctx, success=True)
    return "delivered"
