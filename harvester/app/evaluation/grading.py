"""Scoring an attempt from the simulator's ground truth, the way the field's observers
scored theirs (Xiong, Ge, From 2020, sec. 3.3).

The controller records what its own sensors told it: a pick "succeeded" when the fingers
closed, the cutter reported done and the IR sensors saw the berry all the way to the
punnet; a failure belongs to the stage in which the controller noticed it. The field's
figures were not scored that way. Observers watched each attempt and put every failure in
the stage whose obstacle caused it (Table 2): "swallowed small obstacles" and "obstacles
captured together with the target" are failures of the central layers, "swallowing
obstacles" after a bad bottom estimate is a bottom-layer failure, "swallowed obstacles in
other blocks; did not drag" a top-layer one, even though the gripper itself can only notice
any of them when its fingers fail to close at the cut. And an attempt that cut a green berry
or a flower together with the target is no success ("the success in the whole process means
that in all the stages the separation is successful").

So the evaluation grades each attempt from the ground truth (:func:`grade`):

* a **success** is the controller's success with the target among the bodies cut and no
  other body cut; an attempt that also cut a neighbour fails with :data:`OBSTACLE_CUT`, in
  the stage of the layer that neighbour started in (the earliest, if several);
* a failure the controller noticed at the **top** stage (the cut: fingers that did not
  close, a berry lost, a cutter that failed) while other bodies were **caught** in the cup
  (their centres inside it when the fingers began to close) belongs to the earliest layer
  those bodies started in; the reason stays the controller's;
* a body's layer is where its centre was, at alignment, against the target's detected box
  (the RoI's layers, paper Fig. 2): above the box's top, ``top`` (layer 1); within its
  height, ``central`` (layers 2-3); below its bottom, ``bottom`` (layer 4, and anything
  lower that the rising gripper met on its way up);
* every other attempt keeps the controller's grade.

Stages after the graded failure stage were not reached (the paper's independent stages);
the stages before it succeeded.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from harvester.stages import SEPARATION_STAGES, Stage

#: The grading's version, in every ``results.json`` beside the simulator's: bump it with
#: any change to these rules (a figure graded by other rules is not comparable). Before
#: version 1 the evaluation took the controller's own records as the grade.
GRADING_VERSION = 1

#: The grading, in one phrase for the printed tables.
GRADING_TEXT = (f"attempts graded from the ground truth as the field's observers did "
                f"(grading {GRADING_VERSION})")

#: The failure reason of an attempt that cut another body together with the target.
OBSTACLE_CUT = "obstacle_cut"

#: The failure reason of a controller "success" whose cut missed the target.
TARGET_NOT_CUT = "target_not_cut"


def origin_layer(z: float, box_bottom: float, box_top: float) -> Stage:
    """The RoI layer a body's centre height ``z`` [m] is in, against a target box whose
    bottom and top are at ``box_bottom`` and ``box_top``."""
    if z >= box_top:
        return "top"
    if z >= box_bottom:
        return "central"
    return "bottom"


@dataclass(frozen=True)
class Truth:
    """What the ground truth says about one attempt: the target's id, the ids cut during
    it, the ids caught in the cup when the fingers began to close (empty if they never
    did), and the layer each of those bodies started in."""

    target: int
    cut: tuple[int, ...] = ()
    caught: tuple[int, ...] = ()
    origin: Mapping[int, Stage] = field(default_factory=dict)

    def neighbours_cut(self) -> tuple[int, ...]:
        return tuple(i for i in self.cut if i != self.target)

    def neighbours_caught(self) -> tuple[int, ...]:
        return tuple(i for i in self.caught if i != self.target)


@dataclass(frozen=True)
class Grade:
    """An attempt's grade: success, the failure's reason and stage, and the outcome of
    every stage it reached."""

    success: bool
    failure_reason: str | None
    failure_stage: str | None
    stage_success: dict[str, bool]


def _earliest(ids: Iterable[int], origin: Mapping[int, Stage]) -> Stage | None:
    layers = {origin[i] for i in ids if i in origin}
    return min(layers, key=SEPARATION_STAGES.index) if layers else None


def _failed_at(stage: Stage, reached: Mapping[str, bool]) -> dict[str, bool]:
    """The stage outcomes of an attempt that failed at ``stage``: those before it (that it
    reached) succeeded, those after it were not reached."""
    i = SEPARATION_STAGES.index(stage)
    out = {s: True for s in SEPARATION_STAGES[:i] if s in reached}
    out[stage] = False
    return out


def grade(
    success: bool,
    failure_reason: str | None,
    failure_stage: str | None,
    stage_success: Mapping[str, bool],
    truth: Truth | None,
) -> Grade:
    """The grade of one attempt: the controller's (its success, failure reason and stage,
    its stage outcomes) corrected by the ground truth as the module's rules say. Without a
    ``truth`` the controller's grade stands."""
    mine = Grade(success, failure_reason, failure_stage, dict(stage_success))
    if truth is None:
        return mine
    if success:
        cut = truth.neighbours_cut()
        if cut:
            stage = _earliest(cut, truth.origin) or "top"
            return Grade(False, OBSTACLE_CUT, stage, _failed_at(stage, stage_success))
        if truth.target not in truth.cut:
            return Grade(False, TARGET_NOT_CUT, "whole", dict(stage_success))
        return mine
    if failure_stage == "top":
        stage = _earliest(truth.neighbours_caught(), truth.origin)
        if stage is not None and stage != "top":
            return Grade(False, failure_reason, stage, _failed_at(stage, stage_success))
    return mine
