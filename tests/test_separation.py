"""Exact expected values for the separation policies (paper figures and DESIGN.md sec. 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from harvester.config import SeparationParams
from harvester.perception.roi import layer_from_blocks
from harvester.planning.separation import (
    DRAG_CHAIN,
    RING,
    bottom_push,
    drag,
    find_groups,
    largest_group,
    plan_separation,
    upward_push,
)

#: The worked examples close the fingers 20 mm above the target (the default is lower:
#: test_the_default_cutting_height_is_the_drags_climb_above_the_top).
P = SeparationParams(swallow_rise=0.020)
S = 1 / math.sqrt(2)
C22, S22 = math.cos(math.pi / 8), math.sin(math.pi / 8)  # 0.92388, 0.38268


def close(a, b, atol=1e-12):
    np.testing.assert_allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), atol=atol)


# ------------------------------------------------------------------ groups


def test_ring_is_counter_clockwise_seen_from_above():
    from harvester.planning.separation import BLOCK_VECTORS

    # Block positions are minus the block-to-centre vectors; their angles must increase.
    angles = [math.atan2(-BLOCK_VECTORS[b][1], -BLOCK_VECTORS[b][0]) for b in RING]
    unwrapped = np.unwrap(angles)
    assert np.all(np.diff(unwrapped) > 0)
    close(BLOCK_VECTORS["L_C"], [1, 0])
    close(BLOCK_VECTORS["C_F"], [0, 1])
    close(BLOCK_VECTORS["R_R"], [-S, -S])


def test_groups_wrap_around_the_ring():
    groups = find_groups({"L_F", "C_F", "R_F"})
    occupied = [g for g in groups if g.occupied]
    free = [g for g in groups if not g.occupied]
    assert [set(g.blocks) for g in occupied] == [{"L_F", "C_F", "R_F"}]
    assert [g.blocks for g in free] == [("R_C", "R_R", "C_R", "L_R", "L_C")]


def test_groups_all_free_and_all_occupied():
    assert find_groups(set()) == find_groups({"C_C"})
    (g,) = find_groups(set())
    assert g.size == 8 and not g.occupied
    (g,) = find_groups(set(RING))
    assert g.size == 8 and g.occupied


def test_tie_goes_to_first_block_in_ring_order():
    # Free runs {R_C, R_R} and {L_C, L_F}: equal size and norm -> the one holding R_C.
    g = largest_group({"C_F", "R_F", "C_R", "L_R"}, want_occupied=False)
    assert g.blocks == ("R_C", "R_R")
    # A wrapped run that holds C_F (ring position 0) wins a tie.
    g = largest_group({"R_C", "R_R", "L_R", "L_C"}, want_occupied=False)
    assert set(g.blocks) == {"L_F", "C_F", "R_F"}


def test_bad_block_names_are_rejected():
    with pytest.raises(ValueError, match="X_Y"):
        bottom_push({"X_Y"})
    with pytest.raises(ValueError, match="LR"):
        upward_push({"LR"})


# ------------------------------------------------------------------ bottom push


def test_fig4a_single_push_towards_the_occupied_group():
    # Five free blocks (n_h = 5 >= t_h = 4); the occupied group is the three rear blocks.
    p = bottom_push({"L_R", "C_R", "R_R"})
    assert p.kind == "single" and p.n_free == 5
    close(p.direction, [0.0, 0.050])  # towards the obstacles (rear)
    close(p.path, [[0.0, -0.050], [0.0, 0.050], [0.0, 0.0]])


def test_fig11b_zigzag_from_left_rear_to_right_front():
    occupied = {"C_C", "C_F", "R_F", "R_C", "R_R", "L_C", "L_F"}  # only L_R, C_R free
    p = bottom_push(occupied)
    assert p.kind == "zigzag" and p.n_free == 2
    d = 0.050 * np.array([S22, -C22])
    close(p.direction, d)
    assert p.path[0][0] < 0 < p.path[0][1]  # enters at the left rear
    # Vertices: n_hp = 5, evenly spaced along D, alternately +/- a_h off the line.
    normal = np.array([C22, S22])  # D rotated +90 degrees
    expected = [-d]
    for k in range(1, 6):
        expected.append(-d + k / 6 * d + (1 if k % 2 else -1) * 0.020 * normal)
    expected.append([0.0, 0.0])
    close(p.path, expected)
    assert p.path.shape == (7, 2)


def test_zigzag_vertex_layout_hand_computed():
    # Free run {R_C, R_R} (tie with {L_C, L_F}, first in ring order), n_h = 2.
    p = bottom_push({"C_F", "R_F", "C_R", "L_R"}, SeparationParams(n_hp=3, a_h=0.01, r=0.06))
    d = 0.06 * np.array([-C22, -S22])
    close(p.direction, d)
    n = np.array([S22, -C22])
    close(
        p.path,
        [-d, -d + d / 4 + 0.01 * n, -d + d / 2 - 0.01 * n, -d + 3 * d / 4 + 0.01 * n, [0, 0]],
    )


def test_empty_layer_has_no_push():
    p = bottom_push(set())
    assert p.kind == "none"
    close(p.direction, [0, 0])
    close(p.path, [[0, 0]])


def test_only_centre_occupied_pushes_along_the_gripper_path():
    p = bottom_push({"C_C"}, P, gripper_xy=(0.3, 0.4))
    assert p.kind == "single"
    close(p.direction, [-0.030, -0.040])  # -r g/|g|
    close(p.path, [[0.030, 0.040], [-0.030, -0.040], [0, 0]])
    # Default gripper in front of the target; gripper on the axis counts as in front.
    close(bottom_push({"C_C"}).direction, [0, 0.050])
    close(bottom_push({"C_C"}, P, gripper_xy=(0.0, 0.0)).direction, [0, 0.050])


def test_all_outer_blocks_occupied_zigzags_along_the_gripper_path():
    p = bottom_push(set(RING), P, gripper_xy=(-1.0, 0.0))
    assert p.kind == "zigzag" and p.n_free == 0
    close(p.direction, [0.050, 0.0])
    close(p.path[0], [-0.050, 0.0])
    close(p.path[-1], [0, 0])


def test_wrapping_occupied_group_gives_single_push_to_the_front():
    p = bottom_push({"L_F", "C_F", "R_F"})
    assert p.kind == "single" and p.n_free == 5
    close(p.direction, [0, -0.050])


def test_single_push_tie_goes_to_ring_order():
    # Occupied {C_F} and {R_R} (size 1 each), n_h = 4 -> single towards C_F.
    p = bottom_push({"C_F", "R_R"})
    assert p.kind == "single" and p.n_free == 4
    close(p.direction, [0, -0.050])


def test_threshold_t_h_switches_the_kind():
    occupied = {"L_R", "C_R", "R_R", "R_C"}  # largest free group: 4
    assert bottom_push(occupied).kind == "single"
    assert bottom_push(occupied, SeparationParams(t_h=5)).kind == "zigzag"


# ------------------------------------------------------------------ upward zig-zag


def test_upward_none_when_only_the_target_is_there():
    for occ in (set(), {"C_C"}):
        u = upward_push(occ)
        assert u.kind == "none" and u.offsets.shape == (0, 2)
        close(u.direction, [0, 0])


def test_upward_along_obstacles():
    u = upward_push({"C_C", "R_C"})
    assert u.kind == "along_obstacles" and u.n_free == 7
    close(u.direction, [0.005, 0])
    close(u.offsets, [[0.005, 0], [-0.005, 0]] * 2 + [[0.005, 0]])


def test_upward_across_free():
    # Free runs {R_F, R_C, R_R} and {L_R, L_C, L_F}: tie, first in ring order.
    u = upward_push({"C_F", "C_R"})
    assert u.kind == "across_free" and u.n_free == 3
    close(u.direction, [0, -0.005])  # perpendicular to M = (-2.414, 0)
    assert np.dot(u.direction, [-1 - math.sqrt(2), 0]) == pytest.approx(0)


def test_upward_all_occupied():
    u = upward_push(set(RING) | {"C_C"}, SeparationParams(n_up=3))
    assert u.kind == "across_free"
    close(u.offsets, [[0.005, 0], [-0.005, 0], [0.005, 0]])


# ------------------------------------------------------------------ drag


def test_fig11a_drag_to_the_front_right():
    d = drag({"C_C", "L_C", "L_F", "C_F"})
    assert d is not None and d.towards == ("R_F", "R_C")
    close(d.direction, 0.050 * np.array([C22, -S22]))
    assert d.direction[0] > 0 > d.direction[1]  # +x, -y


def test_no_drag_without_centre_obstacle():
    assert drag({"L_C", "L_F", "C_F", "R_R"}) is None


def test_drag_all_chain_occupied_goes_front():
    d = drag({"C_C", *DRAG_CHAIN})
    close(d.direction, [0, -0.050])


def test_drag_ignores_rear_blocks_and_breaks_ties_in_chain_order():
    d = drag({"C_C", "C_F", "L_R", "C_R", "R_R"})
    assert d.towards == ("L_C", "L_F")
    close(d.direction, 0.050 * np.array([-C22, -S22]))


# ------------------------------------------------------------------ properties

blocks = st.frozensets(st.sampled_from((*RING, "C_C")))
ROT90 = np.array([[0.0, -1.0], [1.0, 0.0]])
MIRROR = np.diag([-1.0, 1.0])


def _map_blocks(names, matrix):
    cols, rows = "LCR", "FCR"
    out = set()
    for name in names:
        c, r = name.split("_")
        x, y = matrix @ np.array([cols.index(c) - 1, rows.index(r) - 1])
        out.add(f"{cols[round(x) + 1]}_{rows[round(y) + 1]}")
    return frozenset(out)


def _unique_largest(names, occupied, order=RING, ring=True):
    groups = [g for g in find_groups(names, order, ring=ring) if g.occupied == occupied]
    if not groups:
        return True
    top = max(g.size for g in groups)
    return sum(g.size == top for g in groups) == 1


@given(blocks, st.sampled_from([ROT90, MIRROR]))
def test_bottom_push_is_equivariant(names, matrix):
    assume(_unique_largest(names, True) and _unique_largest(names, False))
    g = np.array([0.2, -0.7])
    a = bottom_push(names, P, g)
    b = bottom_push(_map_blocks(names, matrix), P, matrix @ g)
    assert a.kind == b.kind
    close(b.direction, matrix @ a.direction, atol=1e-12)
    close(b.path[0], matrix @ a.path[0], atol=1e-12)
    if matrix is ROT90:
        close(b.path, a.path @ matrix.T, atol=1e-12)


@given(blocks, st.sampled_from([ROT90, MIRROR]))
def test_upward_push_is_equivariant(names, matrix):
    outer = names - {"C_C"}
    assume(_unique_largest(outer, True) and _unique_largest(outer, False))
    assume(outer != set(RING))  # no free group: D_u = (a_u, 0) is a fixed convention
    a = upward_push(names)
    b = upward_push(_map_blocks(names, matrix))
    assert a.kind == b.kind
    expected = matrix @ a.direction
    if a.kind == "across_free" and matrix is MIRROR:
        expected = -expected  # the perpendicular flips sign under a reflection
    close(b.direction, expected, atol=1e-12)


@given(blocks)
def test_drag_is_mirror_symmetric(names):
    assume(_unique_largest(names, False, DRAG_CHAIN, ring=False))
    a = drag(names)
    b = drag(_map_blocks(names, MIRROR))
    assert (a is None) == (b is None)
    if a is not None:
        close(b.direction, MIRROR @ a.direction, atol=1e-12)


@given(blocks, st.floats(-1, 1), st.floats(-1, 1))
def test_push_norms_and_path_ends(names, gx, gy):
    p = bottom_push(names, P, (gx, gy))
    close(p.path[-1], [0, 0])
    if p.kind != "none":
        assert np.linalg.norm(p.direction) == pytest.approx(P.r)
        close(p.path[0], -p.direction)
    u = upward_push(names)
    if u.kind != "none":
        assert np.linalg.norm(u.direction) == pytest.approx(P.a_u)
        assert u.offsets.shape == (P.n_up, 2)
    d = drag(names)
    if d is not None:
        assert np.linalg.norm(d.direction) == pytest.approx(P.l)


# ------------------------------------------------------------------ whole plan


def test_plan_separation_waypoints_fig11a():
    lo, hi = np.array([0.0, 0.40, 0.30]), np.array([0.03, 0.43, 0.34])  # h = 40 mm
    occupancy = np.zeros((4, 3, 3), dtype=bool)
    occupancy[0] = layer_from_blocks({"C_C", "L_C", "L_F", "C_F"})
    plan = plan_separation(occupancy, lo, hi, P)
    cx, cy = 0.015, 0.415
    dx, dy = 0.050 * C22, -0.050 * S22
    close(
        plan.waypoints,
        [
            [cx, cy, 0.30 - 0.08 - 0.02],  # below the entry point, under layer 4
            [cx, cy, 0.30 - 0.004],  # push height: z0 - push_depth * h
            [cx, cy, 0.30],  # layer 3 bottom
            [cx, cy, 0.32],  # layer 3 top
            [cx, cy, 0.34],  # layer 2 top = target top
            [cx, cy, 0.35],  # swallow: 2 dz below the cutting height z1 + swallow_rise
            [cx + dx, cy + dy, 0.355],  # drag, rising dz
            [cx, cy, 0.36],  # push back, rising dz again, to the cutting height
        ],
        atol=1e-12,
    )
    assert plan.stages == ("bottom",) * 2 + ("central",) * 4 + ("top",) * 2
    assert plan.labels[-2:] == ("drag", "push back")
    assert plan.stage("top").shape == (2, 3)
    # without a drag the fingers close where they swallowed, at the same cutting height
    straight = plan_separation(np.zeros((4, 3, 3), dtype=bool), lo, hi, P)
    assert straight.waypoints[-1][2] == pytest.approx(0.34 + P.swallow_rise)
    # a cutting height below 2 dz: the drag starts at the top of layer 2 and ends higher
    low = plan_separation(occupancy, lo, hi, SeparationParams(swallow_rise=0.005, dz=0.01))
    close(low.waypoints[-3:, 2], [0.34, 0.35, 0.36], atol=1e-12)


def test_the_default_cutting_height_is_the_drags_climb_above_the_top():
    # 8 mm above the top, below the drag's 2 dz = 10 mm: with a drag the central stage ends
    # at the target's top (no swallow waypoint) and the drag climbs to 10 mm above it
    lo, hi = np.array([0.0, 0.40, 0.30]), np.array([0.03, 0.43, 0.34])
    occupancy = np.zeros((4, 3, 3), dtype=bool)
    occupancy[0] = layer_from_blocks({"C_C", "L_C", "L_F", "C_F"})
    d = SeparationParams()
    assert d.swallow_rise == 0.008
    dragged = plan_separation(occupancy, lo, hi, d)
    assert "swallow" not in dragged.labels
    close(dragged.waypoints[-3:, 2], [0.34, 0.345, 0.35], atol=1e-12)
    straight = plan_separation(np.zeros((4, 3, 3), dtype=bool), lo, hi, d)
    assert straight.labels[-1] == "swallow"
    assert straight.waypoints[-1][2] == pytest.approx(0.348)


def test_plan_separation_bottom_and_central_zigzag():
    lo, hi = np.array([0.0, 0.40, 0.30]), np.array([0.03, 0.43, 0.34])
    layers = [set(), {"C_C", "R_C"}, {"C_F", "C_R"}, {"L_R", "C_R", "R_R"}]
    plan = plan_separation(layers, lo, hi, SeparationParams(n_up=2, swallow_rise=0.020))
    no_swallow = plan_separation(layers, lo, hi, SeparationParams(n_up=2, swallow_rise=0.0))
    assert "swallow" not in no_swallow.labels and "swallow" in plan.labels
    c = np.array([0.015, 0.415])
    bottom = plan.stage("bottom")
    close(bottom[:, :2], c + np.array([[0, -0.05], [0, -0.05], [0, 0.05], [0, 0]]))
    close(bottom[:, 2], [0.20, 0.296, 0.296, 0.296])
    central = plan.stage("central")
    # layer 3 across the free run {R_F, R_C, R_R}: D_u = (0, -a_u); layer 2 along R_C.
    expected = [
        [0, 0, 0.30],
        [0, -0.005, 0.30 + 0.02 / 3],
        [0, 0.005, 0.30 + 0.04 / 3],
        [0, 0, 0.32],
        [0.005, 0, 0.32 + 0.02 / 3],
        [-0.005, 0, 0.32 + 0.04 / 3],
        [0, 0, 0.34],
        [0, 0, 0.34 + 0.02],  # swallow
    ]
    close(central - np.array([*c, 0.0]), expected, atol=1e-12)
    assert plan.top is None and plan.stage("top").shape == (0, 3)


def test_plan_separation_rejects_bad_input():
    with pytest.raises(ValueError, match="hi > lo"):
        plan_separation([set()] * 4, np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="4 layers"):
        plan_separation([set()] * 3, np.zeros(3), np.ones(3))
