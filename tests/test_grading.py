"""Grading an attempt from the ground truth the way the field's observers did
(harvester/app/evaluation/grading.py)."""

from __future__ import annotations

import pytest

from harvester.app.evaluation.grading import (
    OBSTACLE_CUT,
    TARGET_NOT_CUT,
    Grade,
    Truth,
    grade,
    origin_layer,
)

ALL_OK = {"bottom": True, "central": True, "top": True}
TOP_FAILED = {"bottom": True, "central": True, "top": False}


@pytest.mark.parametrize(("z", "layer"), [
    (0.31, "top"), (0.30, "top"), (0.2999, "central"), (0.27, "central"),
    (0.26, "central"), (0.2599, "bottom"), (0.10, "bottom"),
])
def test_a_body_is_in_the_layer_of_its_centre_against_the_target_box(z, layer):
    assert origin_layer(z, box_bottom=0.26, box_top=0.30) == layer


def test_without_a_truth_the_controllers_grade_stands():
    assert grade(True, None, None, ALL_OK, None) == Grade(True, None, None, ALL_OK)


def test_a_clean_pick_stays_a_success():
    truth = Truth(target=7, cut=(7,), caught=(7, 9), origin={7: "central", 9: "top"})
    assert grade(True, None, None, ALL_OK, truth) == Grade(True, None, None, ALL_OK)


def test_a_pick_that_also_cut_a_neighbour_fails_in_the_neighbours_layer():
    truth = Truth(target=7, cut=(7, 9), caught=(7, 9), origin={7: "central", 9: "central"})
    assert grade(True, None, None, ALL_OK, truth) == Grade(
        False, OBSTACLE_CUT, "central", {"bottom": True, "central": False})


def test_of_several_neighbours_cut_the_earliest_layer_is_the_failure():
    truth = Truth(target=7, cut=(9, 7, 11), origin={7: "central", 9: "top", 11: "bottom"})
    assert grade(True, None, None, ALL_OK, truth) == Grade(
        False, OBSTACLE_CUT, "bottom", {"bottom": False})


def test_a_success_whose_cut_missed_the_target_is_a_failure_of_the_whole():
    truth = Truth(target=7, cut=(), origin={7: "central"})
    assert grade(True, None, None, ALL_OK, truth) == Grade(
        False, TARGET_NOT_CUT, "whole", ALL_OK)


def test_fingers_stopped_by_a_body_swallowed_from_below_fail_the_bottom_layer():
    truth = Truth(target=7, caught=(7, 9, 11), origin={7: "central", 9: "top", 11: "bottom"})
    assert grade(False, "fingers_not_closed", "top", TOP_FAILED, truth) == Grade(
        False, "fingers_not_closed", "bottom", {"bottom": False})


def test_fingers_stopped_with_only_a_top_layer_body_caught_stay_a_top_failure():
    truth = Truth(target=7, caught=(7, 9), origin={7: "central", 9: "top"})
    assert grade(False, "fingers_not_closed", "top", TOP_FAILED, truth) == Grade(
        False, "fingers_not_closed", "top", TOP_FAILED)


def test_fingers_stopped_with_nothing_else_in_the_cup_stay_a_top_failure():
    truth = Truth(target=7, caught=(7,), origin={7: "central", 9: "central"})
    assert grade(False, "fingers_not_closed", "top", TOP_FAILED, truth).failure_stage == "top"


def test_a_failure_noticed_before_the_cut_keeps_its_stage():
    reached = {"bottom": True, "central": False}
    truth = Truth(target=7, caught=(), origin={7: "central", 9: "bottom"})
    assert grade(False, "berry_not_entered", "central", reached, truth) == Grade(
        False, "berry_not_entered", "central", reached)


def test_a_swallowed_side_neighbour_makes_a_cut_failure_a_central_one():
    truth = Truth(target=7, caught=(9, 7), origin={7: "central", 9: "central"})
    assert grade(False, "berry_lost", "top", TOP_FAILED, truth) == Grade(
        False, "berry_lost", "central", {"bottom": True, "central": False})


def test_a_bottom_stage_the_attempt_never_recorded_is_not_invented():
    truth = Truth(target=7, cut=(7, 9), origin={9: "central"})
    assert grade(True, None, None, {"central": True, "top": True}, truth).stage_success == {
        "central": False}
