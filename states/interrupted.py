"""``interrupted``: a requested stop (the daemon's SIGTERM or SIGINT, its control socket's
``stop``, the debug mode's ``quit``).

The motion under way has already braked to rest (the stop-request check in
:func:`states.actions.move_through`). Open the fingers and retreat straight down to the
travel height, as ``abort`` does, record the attempt in progress as ``interrupted`` with
the stage it was in, and end the run. The retreat itself is not interrupted again
(``ctx.stopping``); a retreat the engineer refuses in the debug mode, or one that cannot be
planned, is skipped and logged: the arm then stays where it braked.
"""

from __future__ import annotations

import numpy as np

from harvester.records import FailureReason, Outcome
from states.actions import StageAbort, StopRequested, move_through
from states.context import Context
from states.retreat import finish
from states.separate import STAGE_OF


def _stage(ctx: Context) -> str:
    """The stage the attempt was in when the stop came (``before`` for alignment)."""
    previous = [s for s in ctx.history if s != "interrupted"]
    return STAGE_OF.get(previous[-1], "before") if previous else "before"


def run(ctx: Context) -> str:
    ctx.stopping = True
    attempt = ctx.attempt
    ctx.log.warning(
        "run_interrupted",
        attempt=None if attempt is None else attempt.record_id,
        state=ctx.history[-2] if len(ctx.history) > 1 else None,
    )
    if attempt is not None:
        ctx.devices.gripper.open()
        here = ctx.tool_point()
        safe = ctx.config.harvest.safe_z
        try:
            if here[2] > safe:
                move_through(ctx, np.array([[here[0], here[1], safe]]))
        except StopRequested as exc:
            ctx.log.warning("retreat_refused", attempt=attempt.record_id, detail=str(exc))
        except StageAbort as exc:
            ctx.log.error("retreat_failed", attempt=attempt.record_id, detail=exc.message)
        if ctx.failure is not None:  # it had failed already: the stop came during its abort
            finish(ctx, success=False)
            return "stopped"
        stage = _stage(ctx)
        elapsed = ctx.devices.clock() - attempt.started
        ctx.store.finish_attempt(
            attempt.record_id, Outcome.INTERRUPTED, FailureReason.INTERRUPTED, stage, elapsed
        )
        ctx.store.record_stage(attempt.record_id, "whole", Outcome.INTERRUPTED)
        ctx.log.warning("attempt_interrupted", attempt=attempt.record_id, stage=stage)
        ctx.attempt = None
        ctx.failure = None
    return "stopped"
