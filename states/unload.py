"""``unload``: the section is done; berries left in the gripper's store go to the punnet.

Nothing moves when the store is empty (or the gripper has none). The time is no
attempt's: it counts in the section's time, not in any pick's manipulation time.
"""

from __future__ import annotations

from states.context import Context
from states.retreat import deliver


def run(ctx: Context) -> str:
    stored = ctx.devices.gripper.read().stored
    if stored > 0:
        ctx.log.info("unload", stored=stored)
        deliver(ctx, in_cup=False)
    return "unloaded"
