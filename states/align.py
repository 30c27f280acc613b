"""``align``: closed-loop alignment below the target.

Move below the target at the plan's entry height, capture again, re-localise the same berry
(it may have swung after earlier picks), and repeat until two estimates agree within
``harvest.align_tolerance``; then plan the separation from the settled estimate. A berry
that cannot be found again, or does not settle, aborts with ``target_moved``.

The attempt's ``aligned`` picture is the last alignment frame with the settled target box
and the occupied blocks its plan was made from drawn over it (no extra capture); a picture
that cannot be stored is logged and the attempt goes on.
"""

from __future__ import annotations

import time

import numpy as np

from harvester.perception.overlay import attempt_picture
from harvester.perception.pipeline import Target
from harvester.records import FailureReason, Outcome
from states.actions import StageAbort, move_joint, move_through
from states.context import Context
from states.detect import locate


def rise_on_the_way(entry_z: float, lowest_entry: float | None, approach_clearance: float,
                    margin: float = 0.005) -> bool:
    """Whether the travel to a target's entry point (height ``entry_z``) may rise on the
    way: its arc stays between the travel height and ``entry_z``, and every detected
    target's bottom RoI layer begins ``approach_clearance`` above its entry point, the
    lowest of which is ``lowest_entry``; so rising on the way is clear of them all when
    ``entry_z`` is at least ``margin`` below ``lowest_entry + approach_clearance``."""
    if lowest_entry is None:
        return False
    return entry_z <= lowest_entry + approach_clearance - margin


def approach(ctx: Context, target: Target) -> None:
    """Travel from the tool to straight below the target's entry point: straight down to
    the travel height (:meth:`~states.context.Context.travel_height`) if above it, across
    below the plants by a joint-interpolated move (the fastest; its arc stays between the
    two heights, below every detected target's entry point), and straight up to the entry
    height (below the target's bottom RoI layer). With ``harvest.rise_on_the_way`` the
    joint move ends at the entry point itself where that stays below every detected
    target's bottom layer (:func:`rise_on_the_way`): no stop below it."""
    plan = ctx.plan(target)
    entry = plan.waypoints[0]
    here = ctx.tool_point()
    safe = min(ctx.travel_height(), float(entry[2]))
    if here[2] > safe + 1e-6:
        move_through(ctx, np.array([[here[0], here[1], safe]]))
    if ctx.config.harvest.rise_on_the_way and rise_on_the_way(
            float(entry[2]), ctx.lowest_entry, ctx.config.separation.approach_clearance):
        move_joint(ctx, entry)
        return
    move_joint(ctx, np.array([entry[0], entry[1], safe]))
    if entry[2] > safe + 1e-6:
        move_through(ctx, entry[None, :])


def relocate(ctx: Context, estimate: Target) -> Target:
    """The same berry in a fresh frame: the detection nearest ``estimate`` within
    ``harvest.match_radius``; ``target_moved`` when there is none."""
    radius = ctx.config.harvest.match_radius
    found = [t for t in locate(ctx) if np.linalg.norm(t.centre - estimate.centre) <= radius]
    if not found:
        raise StageAbort(FailureReason.TARGET_MOVED, "the target was not found again")
    return min(found, key=lambda t: float(np.linalg.norm(t.centre - estimate.centre)))


def run(ctx: Context) -> str:
    attempt = ctx.attempt
    assert attempt is not None
    h = ctx.config.harvest
    estimate = attempt.target
    approach(ctx, estimate)
    for _ in range(h.align_max_iterations):
        new = relocate(ctx, estimate)
        error = float(np.linalg.norm(new.centre - estimate.centre))
        ctx.log.info("align", attempt=attempt.record_id, error_mm=round(error * 1000, 2))
        attempt.align_errors.append(error)
        estimate = new
        if error <= h.align_tolerance:
            ctx.store.record_stage(
                attempt.record_id, "align", Outcome.SUCCESS, 0,
                {"corrections_mm": [round(e * 1000, 2) for e in attempt.align_errors]},
            )
            attempt.target = estimate
            attempt.plan = ctx.plan(estimate)
            ctx.store.set_plan(attempt.record_id, plan_record(attempt.plan))
            save_picture(ctx, estimate)
            move_through(ctx, attempt.plan.waypoints[:1])
            return "aligned"
        approach(ctx, estimate)
    raise StageAbort(FailureReason.TARGET_MOVED, "the target did not settle")


def save_picture(ctx: Context, target: Target) -> None:
    """Store the ``aligned`` picture of the attempt: ``ctx.frame`` (the frame ``target``
    was found in) with its box and occupied blocks. Never raises: a failure is logged."""
    attempt, frame = ctx.attempt, ctx.frame
    if attempt is None or frame is None:
        return
    start = time.perf_counter()
    try:
        rgb = attempt_picture(
            frame.rgb, frame.intrinsics, ctx.devices.camera_to_arm,
            (target.box.lo, target.box.hi), target.occupancy,
        )
        ctx.store.save_image(attempt.record_id, "aligned", rgb)
    except Exception as exc:  # a picture is never worth an attempt
        ctx.log.warning("picture_not_saved", attempt=attempt.record_id, error=repr(exc))
        return
    ctx.log.debug("picture_saved", attempt=attempt.record_id,
                  ms=round(1000 * (time.perf_counter() - start), 1))


def plan_record(plan) -> dict:
    return {
        "bottom": {"kind": plan.bottom.kind, "direction": plan.bottom.direction},
        "central": [{"kind": u.kind, "direction": u.direction} for u in plan.central],
        "top": None if plan.top is None else {"direction": plan.top.direction},
        "waypoints": plan.waypoints,
        "stages": list(plan.stages),
    }
