"""The RoI overlay on the camera image (paper Fig. 9(d)): exact pixels on a tiny camera."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from harvester.geometry import Transform
from harvester.hardware import CameraIntrinsics
from harvester.perception.deproject import project
from harvester.perception.overlay import (
    LAYER_COLOURS,
    TARGET_COLOUR,
    attempt_picture,
    downscale,
    draw_overlay,
)
from harvester.perception.roi import block_bounds, count_blocks

# A 64x48 camera: a point at depth 1 m projects 40 px per metre off the centre (32, 24).
K = CameraIntrinsics(width=64, height=48, fx=40.0, fy=40.0, cx=32.0, cy=24.0)
GREY = 100
# The camera looks along the arm's +y from (0, -0.5, 0.3): camera x = arm x, camera y (down)
# = arm -z, camera z = arm y + 0.5.
CAMERA_TO_ARM = Transform.from_rotation_translation(
    np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]), np.array([0.0, -0.5, 0.3])
)
# The target: x in [-0.1, 0.1], 1.0 to 1.2 m in front of the camera, 0.1 m above and below
# its axis. Front face (1.0 m) -> u, v in [28, 36] x [20, 28]; back face (1.2 m) ->
# 32 +- 3.33 and 24 +- 3.33 -> [29, 35] x [21, 27].
LO = np.array([-0.1, 0.5, 0.2])
HI = np.array([0.1, 0.7, 0.4])
FRONT = [(28, 20), (36, 20), (36, 28), (28, 28)]
BACK = [(29, 21), (35, 21), (35, 27), (29, 27)]


def grey() -> np.ndarray:
    return np.full((48, 64, 3), GREY, np.uint8)


def expected_box(image: np.ndarray, colour) -> np.ndarray:
    """The 12 edges of the box with the hand-computed corners above, drawn with cv2."""
    out = image.copy()
    for face in (FRONT, BACK):
        for i in range(4):
            cv2.line(out, face[i], face[(i + 1) % 4], colour, 1)
    for f, b in zip(FRONT, BACK, strict=True):
        cv2.line(out, f, b, colour, 1)
    return out


def test_the_target_box_lands_on_its_hand_computed_pixels_and_the_input_is_kept():
    image = grey()
    out = draw_overlay(image, K, CAMERA_TO_ARM, LO, HI)
    assert out.shape == image.shape and out.dtype == np.uint8
    assert np.array_equal(out, expected_box(image, TARGET_COLOUR))
    assert tuple(out[20, 28]) == TARGET_COLOUR and tuple(out[24, 32]) == (GREY,) * 3
    assert np.all(image == GREY)  # a new image: the frame is not drawn on


def test_an_occupied_block_is_filled_in_its_layers_colour_and_free_blocks_are_not_drawn():
    occ = np.zeros((4, 3, 3), dtype=bool)
    occ[3, 1, 1] = True  # layer 4, C_C: z in [0.2 - 0.4, 0.2] -> v in [28, 44] at 1 m
    out = draw_overlay(grey(), K, CAMERA_TO_ARM, LO, HI, occ, alpha=0.3)
    colour = LAYER_COLOURS[3]
    blend = tuple(int(np.rint(GREY * 0.7 + c * 0.3)) for c in colour)
    assert tuple(out[36, 32]) == blend  # inside the block's projection
    assert tuple(out[44, 32]) == colour  # its front bottom edge, outlined
    assert tuple(out[28, 32]) == TARGET_COLOUR  # the shared edge: the target is on top
    assert tuple(out[36, 24]) == (GREY,) * 3  # layer 4's L_C is free: not drawn
    assert tuple(out[24, 32]) == (GREY,) * 3  # the target box itself is not filled
    # With nothing occupied the picture is the target's outline alone.
    none = draw_overlay(grey(), K, CAMERA_TO_ARM, LO, HI, np.zeros((4, 3, 3), bool))
    assert np.array_equal(none, expected_box(grey(), TARGET_COLOUR))


def test_segments_behind_the_camera_are_clipped_not_mirrored():
    # Camera frame = arm frame; the box reaches from 1 m in front to 0.5 m behind.
    out = draw_overlay(grey(), K, Transform.identity(), [-0.1, -0.1, -0.5], [0.1, 0.1, 1.0])
    red = np.all(out == TARGET_COLOUR, axis=2)
    # The front face is drawn where it should be ...
    assert red[20, 28:37].all() and red[28, 28:37].all() and red[20:29, 28].all()
    # ... the side edges run from its corners out of the image at 45 degrees ...
    assert red[32, 40] and red[47, 55] and red[16, 24]
    # ... and the face behind the camera, which would project (mirrored) to the square
    # (24, 16)-(40, 32), is not drawn.
    assert not red[16, 32] and not red[32, 32] and not red[24, 40]
    everything_behind = draw_overlay(grey(), K, Transform.identity(), [-1, -1, -2], [1, 1, -1])
    assert np.all(everything_behind == GREY)


def test_block_bounds_are_those_count_blocks_bins():
    lo, hi = np.array([0.10, 0.40, 0.30]), np.array([0.13, 0.43, 0.34])
    bounds = block_bounds(lo, hi)
    assert bounds.shape == (4, 3, 3, 2, 3)
    for index in np.ndindex(4, 3, 3):
        a, b = bounds[index]
        expected = np.zeros((4, 3, 3), dtype=np.int64)
        expected[index] = 2
        # The centre and the min corner (bins are half-open) are in the block ...
        inside = np.array([(a + b) / 2, a + 1e-9])
        assert np.array_equal(count_blocks(inside, lo, hi), expected), index
        # ... a point just short of its max corner too, the max corner itself not here.
        assert count_blocks((b - 1e-9)[None], lo, hi)[index] == 1
        assert count_blocks(b[None], lo, hi)[index] == 0
    assert bounds[0, 1, 1, 0, 2] == pytest.approx(0.34 + 0.2 * 0.04)  # the calyx blank


def test_downscale_keeps_the_projection():
    k = CameraIntrinsics(width=1280, height=720, fx=915.0, fy=915.0, cx=640.0, cy=360.0)
    image = np.zeros((720, 1280, 3), np.uint8)
    small, ks = downscale(image, k, 960)
    assert small.shape == (540, 960, 3) and (ks.width, ks.height) == (960, 540)
    p = np.array([[0.05, -0.02, 0.4]])
    # Pixel centres: u' = (u + 0.5) * s - 0.5.
    np.testing.assert_allclose(project(p, ks), (project(p, k) + 0.5) * 0.75 - 0.5)
    same, k_same = downscale(image, k, 1280)
    assert same is image and k_same == k


def test_attempt_picture_is_at_most_960_wide_and_draws_only_with_a_box():
    k = CameraIntrinsics(width=1280, height=720, fx=640.0, fy=640.0, cx=640.0, cy=360.0)
    image = np.full((720, 1280, 3), GREY, np.uint8)
    plain = attempt_picture(image, k, CAMERA_TO_ARM, None, None)
    assert plain.shape == (540, 960, 3) and np.all(plain == GREY)
    drawn = attempt_picture(image, k, CAMERA_TO_ARM, (LO, HI), np.ones((4, 3, 3), bool))
    assert drawn.shape == (540, 960, 3) and np.any(np.all(drawn == TARGET_COLOUR, axis=2))
    small = grey()
    assert attempt_picture(small, K, CAMERA_TO_ARM, None, None) is not small


def test_a_wrong_image_is_refused():
    with pytest.raises(ValueError, match=r"expected \(48, 64, 3\) uint8"):
        draw_overlay(np.zeros((48, 63, 3), np.uint8), K, CAMERA_TO_ARM, LO, HI)
    with pytest.raises(ValueError, match="uint8"):
        draw_overlay(np.zeros((48, 64, 3)), K, CAMERA_TO_ARM, LO, HI)
