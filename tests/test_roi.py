"""RoI block counting (DESIGN.md sec. 4): exact geometry, one count per point."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from harvester.perception.roi import (
    block_index,
    block_name,
    count_blocks,
    layer_from_blocks,
    occupancy,
    occupied_blocks,
    scaled_thresholds,
)

LO = np.array([0.10, 0.40, 0.30])
HI = np.array([0.13, 0.43, 0.34])  # w = d = 30 mm, h = 40 mm


def block_bounds(lo, hi):
    """Every block's [min, max) bounds written straight from DESIGN.md sec. 4."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    w, d, h = x1 - x0, y1 - y0, z1 - z0
    xs = [(x0 - w, x0), (x0, x1), (x1, x1 + w)]
    ys = [(y0 - d, y0), (y0, y1), (y1, y1 + d)]
    zs = [(z1, z1 + h), (z0 + h / 2, z1), (z0, z0 + h / 2), (z0 - 2 * h, z0)]
    out = {}
    for layer in range(4):
        for row in range(3):
            for col in range(3):
                zlo, zhi = zs[layer]
                if layer == 0 and row == 1 and col == 1:
                    zlo = z1 + 0.2 * h
                out[(layer, row, col)] = (
                    np.array([xs[col][0], ys[row][0], zlo]),
                    np.array([xs[col][1], ys[row][1], zhi]),
                )
    return out


def brute_force(points, lo, hi):
    counts = np.zeros((4, 3, 3), dtype=np.int64)
    hits = np.zeros(len(points), dtype=np.int64)
    for key, (blo, bhi) in block_bounds(lo, hi).items():
        inside = np.all((points >= blo) & (points < bhi), axis=1)
        counts[key] = inside.sum()
        hits += inside
    return counts, hits


def test_block_names_and_indices():
    assert block_name(0, 2) == "R_F"
    assert block_index("L_R") == (2, 0)
    with pytest.raises(ValueError, match="not a block name"):
        block_index("Q_R")
    layer = layer_from_blocks({"L_R", "C_C"})
    assert occupied_blocks(layer) == {"L_R", "C_C"}


def test_one_point_per_block_lands_in_its_block():
    bounds = block_bounds(LO, HI)
    centres = np.array([(b[0] + b[1]) / 2 for b in bounds.values()])
    counts = count_blocks(centres, LO, HI)
    assert counts.shape == (4, 3, 3) and counts.dtype == np.int64
    assert np.all(counts == 1)
    # counts[3, 0, 2] is block R_F of layer 4: right (+x), front (-y), below the target.
    p = np.array([[0.14, 0.39, 0.25]])
    c = count_blocks(p, LO, HI)
    assert c[3, 0, 2] == 1 and c.sum() == 1


def test_half_open_bins_and_calyx_blank():
    z1, h = HI[2], HI[2] - LO[2]
    pts = np.array(
        [
            [0.10, 0.40, 0.30],  # lo corner: layer 3, C_C
            [0.13, 0.40, 0.30],  # x = x1 belongs to column R
            [0.115, 0.415, 0.34],  # z = z1: layer 1 but the calyx blank -> nowhere
            [0.115, 0.415, z1 + 0.2 * h],  # first height of layer 1's central block
            [LO[0] - (HI[0] - LO[0]), 0.40, 0.30],  # x = x0 - w: column L (closed below)
            [HI[0] + (HI[0] - LO[0]), 0.40, 0.30],  # x = x1 + w: outside (open above)
            [0.115, 0.415, LO[2] - 2 * h],  # z = z0 - 2h: layer 4
            [0.115, 0.415, z1 + h],  # z = z1 + h: outside
            [0.10, 0.40, 0.32],  # z0 + h/2: layer 2
            [0.09, 0.415, 0.35],  # layer 1, L_C: no blank outside the centre
        ]
    )
    c = count_blocks(pts, LO, HI)
    assert c[2, 1, 1] == 1
    assert c[2, 1, 2] == 1
    assert c[0, 1, 1] == 1
    assert c[2, 1, 0] == 1
    assert c[3, 1, 1] == 1
    assert c[1, 1, 1] == 1
    assert c[0, 1, 0] == 1
    assert c.sum() == 7


def test_non_finite_points_are_ignored():
    pts = np.array(
        [
            [0.115, 0.415, 0.31],
            [np.nan, 0.415, 0.31],
            [0.115, np.inf, 0.31],
            [0.115, 0.415, -np.inf],
        ]
    )
    assert count_blocks(pts, LO, HI).sum() == 1
    assert count_blocks(pts.astype(np.float32), LO, HI).sum() == 1


def test_empty_and_bad_input():
    assert count_blocks(np.zeros((0, 3)), LO, HI).sum() == 0
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        count_blocks(np.zeros((5, 2)), LO, HI)
    with pytest.raises(ValueError, match="positive size"):
        count_blocks(np.zeros((5, 3)), LO, LO)
    with pytest.raises(ValueError, match="finite"):
        count_blocks(np.zeros((5, 3)), LO, np.array([np.nan, 1, 1]))


def test_occupancy_thresholds():
    counts = np.zeros((4, 3, 3), dtype=int)
    counts[0, 1, 1] = 200
    counts[1, 0, 0] = 99
    counts[2, 2, 2] = 100
    counts[3, 1, 0] = 299
    occ = occupancy(counts)
    assert occ[0, 1, 1] and not occ[1, 0, 0] and occ[2, 2, 2] and not occ[3, 1, 0]
    assert occ.sum() == 2
    assert occupancy(counts, (1, 1, 1, 1)).sum() == 4
    with pytest.raises(ValueError):
        occupancy(np.zeros((3, 3)))


def test_threshold_scaling_is_explicit():
    assert scaled_thresholds((200, 100, 100, 300), (1280, 720)) == (200, 100, 100, 300)
    assert scaled_thresholds((200, 100, 100, 300), (640, 360)) == (50, 25, 25, 75)


# Coordinates drawn from the exact bin edges (and their neighbours) as well as at random.
def _axis_values(a, b, edges):
    return st.one_of(
        st.floats(a, b, allow_nan=False),
        st.sampled_from(edges),
        st.sampled_from(edges).map(lambda e: float(np.nextafter(e, -np.inf))),
    )


def _edges(lo, hi):
    out = {}
    for key, (blo, bhi) in block_bounds(lo, hi).items():
        del key
        for axis in range(3):
            out.setdefault(axis, set()).update({float(blo[axis]), float(bhi[axis])})
    return {k: sorted(v) for k, v in out.items()}


@st.composite
def clouds(draw):
    x0 = draw(st.floats(-0.5, 0.5))
    y0 = draw(st.floats(0.1, 0.8))
    z0 = draw(st.floats(0.0, 0.5))
    size = draw(st.tuples(*[st.floats(0.005, 0.06)] * 3))
    lo = np.array([x0, y0, z0])
    hi = lo + np.array(size)
    edges = _edges(lo, hi)
    n = draw(st.integers(0, 60))
    cols = []
    for axis in range(3):
        a, b = edges[axis][0] - 0.02, edges[axis][-1] + 0.02
        cols.append(draw(st.lists(_axis_values(a, b, edges[axis]), min_size=n, max_size=n)))
    return np.array(cols, dtype=float).T.reshape(n, 3), lo, hi


@settings(max_examples=300, deadline=None)
@given(clouds())
def test_count_blocks_matches_brute_force(cloud):
    points, lo, hi = cloud
    expected, hits = brute_force(points, lo, hi)
    assert np.all(hits <= 1)  # the 36 blocks are disjoint: a point counts at most once
    np.testing.assert_array_equal(count_blocks(points, lo, hi), expected)


def test_count_blocks_matches_brute_force_on_a_large_random_cloud():
    rng = np.random.default_rng(7)
    pts = LO - 0.05 + rng.uniform(0, 1, (200_000, 3)) * np.array([0.13, 0.13, 0.22])
    expected, hits = brute_force(pts, LO, HI)
    assert hits.max() == 1 and expected.sum() == hits.sum()
    np.testing.assert_array_equal(count_blocks(pts, LO, HI), expected)
    # float32 clouds are counted with their exact float32 coordinates.
    p32 = pts.astype(np.float32)
    expected32, _ = brute_force(p32.astype(np.float64), LO, HI)
    np.testing.assert_array_equal(count_blocks(p32, LO, HI), expected32)


def test_stage_obstacles_counts_layer_4_the_outer_middle_blocks_and_layer_1():
    from harvester.perception.roi import stage_obstacles

    occ = np.zeros((4, 3, 3), dtype=bool)
    occ[3] = True  # all nine blocks of layer 4
    occ[1, 1, 1] = occ[2, 1, 1] = True  # the target's own column: not counted
    occ[1, 0, 0] = occ[2, 0, 1] = occ[2, 2, 2] = True
    occ[0, 1, 1] = occ[0, 2, 0] = True
    assert stage_obstacles(occ) == {"bottom": 9, "central": 3, "top": 2}
    assert stage_obstacles(np.zeros((4, 3, 3), dtype=bool)) == {
        "bottom": 0, "central": 0, "top": 0}
