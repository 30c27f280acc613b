"""HSI colour thresholding: PCL PackedHSIComparison semantics, hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from harvester.perception.hsi import HSILimits, hsi_filter, hsi_mask, rgb_to_packed_hsi


def hsi(r, g, b):
    h, s, i = rgb_to_packed_hsi(np.array([[r, g, b]], dtype=np.uint8))
    return int(h[0]), int(s[0]), int(i[0])


@pytest.mark.parametrize(
    ("rgb", "expected"),
    [
        ((255, 0, 0), (0, 255, 85)),  # red: hx = 127.5, hy = 0
        ((0, 255, 0), (85, 255, 85)),  # atan2(111, -63.75) * 128 / pi = 85.23
        ((0, 0, 255), (-85, 255, 85)),  # truncation towards zero: -85.23 -> -85
        ((0, 255, 255), (-128, 255, 170)),  # atan2 = pi: defined as -128
        ((0, 0, 0), (0, 0, 0)),  # i == 0 -> s = 0; atan2(0, 0) = 0
        ((128, 128, 128), (0, 0, 128)),  # grey: no saturation
        ((200, 100, 50), (13, 146, 116)),  # 13.64; s = 255 - 12750 // 116
        ((10, 20, 30), (-106, 128, 20)),  # atan2(-4.35, -7.5) -> -106.58; s = 255 - 2550 // 20
        ((255, 255, 255), (0, 0, 255)),
    ],
)
def test_hand_computed_values(rgb, expected):
    assert hsi(*rgb) == expected


@given(st.tuples(*[st.integers(0, 255)] * 3))
def test_ranges_and_a_scalar_reference(rgb):
    r, g, b = rgb
    h, s, i = hsi(r, g, b)
    assert -128 <= h <= 127 and 0 <= s <= 255 and 0 <= i <= 255
    assert i == (r + g + b) // 3
    assert s == (0 if i == 0 else 255 - (min(rgb) * 255) // i)


def test_filter_bounds_are_inclusive_and_swapped():
    colours = np.array([[200, 100, 50], [128, 128, 128], [10, 10, 10]], dtype=np.uint8)
    # (13, 146, 116), (0, 0, 128), (0, 0, 10)
    assert hsi_mask(colours, HSILimits(h_min=13, h_max=13, s_min=146, s_max=146)).tolist() == [
        True,
        False,
        False,
    ]
    swapped = HSILimits(h_min=13, h_max=0, s_min=255, s_max=0, i_min=255, i_max=11)
    assert hsi_mask(colours, swapped).tolist() == [True, True, False]


def test_default_limits_drop_silver_and_black_keep_berries_and_leaves():
    colours = np.array(
        [
            [180, 180, 185],  # silver table
            [20, 20, 22],  # black irrigation tube
            [200, 30, 40],  # ripe berry
            [60, 140, 50],  # leaf
        ],
        dtype=np.uint8,
    )
    assert hsi_mask(colours).tolist() == [False, False, True, True]


def test_filter_drops_non_finite_points_and_checks_shapes():
    pts = np.array([[0, 0, 1], [np.nan, 0, 1], [0, np.inf, 1]], dtype=float)
    colours = np.full((3, 3), [200, 30, 40], dtype=np.uint8)
    assert hsi_filter(pts, colours).tolist() == [True, False, False]
    with pytest.raises(ValueError, match="match"):
        hsi_filter(pts, colours[:2])
    with pytest.raises(ValueError, match="uint8"):
        rgb_to_packed_hsi(np.zeros((2, 3), dtype=float))


def test_vectorised_over_a_frame():
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (72, 128, 3), dtype=np.uint8)
    h, s, i = rgb_to_packed_hsi(frame)
    assert h.shape == (72, 128) and h.dtype == np.int8
    y, x = 17, 99
    assert (h[y, x], s[y, x], i[y, x]) == hsi(*frame[y, x])


def test_lookup_tables_match_the_direct_formulas_on_every_colour():
    from harvester.perception.hsi import rgb_to_packed_hsi_reference

    v = np.arange(0, 256, dtype=np.uint8)
    r, g, b = np.meshgrid(v, v, v, indexing="ij")
    every = np.stack([r, g, b], axis=-1).reshape(-1, 3)  # all 16.7 million colours
    for chunk in np.array_split(every, 16):
        fast, ref = rgb_to_packed_hsi(chunk), rgb_to_packed_hsi_reference(chunk)
        for a, e in zip(fast, ref, strict=True):
            np.testing.assert_array_equal(a, e)
