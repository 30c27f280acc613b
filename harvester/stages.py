"""The stage vocabulary: the one definition of the names every layer uses for the parts of
an attempt (paper sec. 2 and Fig. 12).

* :data:`SEPARATION_STAGES`: the paper's three separation stages, by the layer the
  obstacles are in: ``bottom`` (layer 4, pushed), ``central`` (layers 2-3, zig-zag),
  ``top`` (layer 1, drag / push-back; the cut closes it);
* :data:`RECORDED_STAGES`: the stages with a recorded outcome: closed-loop ``align``, the
  three above, and the ``whole`` attempt (retreat and delivery included);
* :data:`FAILURE_STAGES`: where a failure can happen: ``before`` manipulation (detection,
  alignment), one of the three stages, or the ``whole`` process;
* :data:`PHASES`: the parts an attempt's time is split into (``harvester report`` and
  ``harvester evaluate`` give the mean of each for successes and failures).
"""

from __future__ import annotations

from typing import Literal, get_args

#: A separation stage of the paper.
Stage = Literal["bottom", "central", "top"]

SEPARATION_STAGES: tuple[Stage, ...] = get_args(Stage)
RECORDED_STAGES: tuple[str, ...] = ("align", *SEPARATION_STAGES, "whole")
FAILURE_STAGES: tuple[str, ...] = ("before", *SEPARATION_STAGES, "whole")

#: An attempt's time, split: ``detect`` (from the end of the attempt before: capture,
#: perception, choosing the target, a coordinator's waits), ``align`` (the closed-loop
#: approach), ``bottom``, ``central``, ``top`` (the drag and push-back), ``cut`` (closing
#: the fingers, cutting), ``retreat`` (down, to the punnet, release; or an abort's way out)
#: and ``sensor_wait``: polling the gripper's sensors until a condition holds or a timeout
#: passes (the fingers closed, the cutter done, the berry released), taken out of the
#: phase it happens in. Together they are the whole attempt: ``detect`` plus the
#: manipulation time.
PHASES: tuple[str, ...] = (
    "detect", "align", *SEPARATION_STAGES, "cut", "retreat", "sensor_wait",
)

__all__ = ["FAILURE_STAGES", "PHASES", "RECORDED_STAGES", "SEPARATION_STAGES", "Stage"]
