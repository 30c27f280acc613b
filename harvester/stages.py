"""The stage vocabulary: the one definition of the names every layer uses for the parts of
an attempt (paper sec. 2 and Fig. 12).

* :data:`SEPARATION_STAGES`: the paper's three separation stages, by the layer the
  obstacles are in: ``bottom`` (layer 4, pushed), ``central`` (layers 2-3, zig-zag),
  ``top`` (layer 1, drag / push-back; the cut closes it);
* :data:`RECORDED_STAGES`: the stages with a recorded outcome: closed-loop ``align``, the
  three above, and the ``whole`` attempt (retreat and delivery included);
* :data:`FAILURE_STAGES`: where a failure can happen: ``before`` manipulation (detection,
  alignment), one of the three stages, or the ``whole`` process.
"""

from __future__ import annotations

from typing import Literal, get_args

#: A separation stage of the paper.
Stage = Literal["bottom", "central", "top"]

SEPARATION_STAGES: tuple[Stage, ...] = get_args(Stage)
RECORDED_STAGES: tuple[str, ...] = ("align", *SEPARATION_STAGES, "whole")
FAILURE_STAGES: tuple[str, ...] = ("before", *SEPARATION_STAGES, "whole")

__all__ = ["FAILURE_STAGES", "RECORDED_STAGES", "SEPARATION_STAGES", "Stage"]
