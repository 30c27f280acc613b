"""The colour detector on drawn frames: separate, touching and too-small berries."""

from __future__ import annotations

import cv2
import numpy as np

from harvester.hardware import CameraIntrinsics, RGBDFrame
from harvester.perception.detector import ColourDetector, Detection, Detector

RED = (200, 30, 40)
K = CameraIntrinsics(320, 240, 300.0, 300.0, 160.0, 120.0)


def frame_with(circles, size=(240, 320)):
    rgb = np.zeros((*size, 3), dtype=np.uint8)
    rgb[:] = (60, 140, 50)  # leaves
    rgb[:, :40] = (180, 180, 185)  # silver table
    for (cx, cy, r), colour in circles:
        cv2.circle(rgb, (cx, cy), r, colour, -1)
    depth = np.full(size, 0.5, dtype=np.float32)
    return RGBDFrame(rgb=rgb, depth=depth, intrinsics=K, timestamp=0.0)


def centre(d: Detection):
    vs, us = np.nonzero(d.mask)
    return us.mean() + d.bbox[0], vs.mean() + d.bbox[1]


def test_separate_berries_white_berry_and_specks():
    f = frame_with(
        [
            ((80, 60, 20), RED),
            ((220, 150, 25), (210, 40, 60)),
            ((150, 200, 20), (235, 230, 205)),  # white (unripe) berry: not ripe
            ((280, 40, 4), RED),  # a speck below min_area
        ]
    )
    det = ColourDetector()
    assert isinstance(det, Detector)
    found = det.detect(f)
    assert len(found) == 2
    centres = sorted(centre(d) for d in found)
    np.testing.assert_allclose(centres, [(80, 60), (220, 150)], atol=1.0)
    for d in found:
        assert 0.8 < d.score <= 1.0
        full = d.full_mask(240, 320)
        assert full.sum() == d.area == len(d.pixels(320))


def test_touching_berries_are_split():
    f = frame_with([((120, 120, 24), RED), ((160, 124, 22), RED)])
    found = ColourDetector().detect(f)
    assert len(found) == 2
    centres = sorted(centre(d) for d in found)
    assert abs(centres[0][0] - 118) < 5 and abs(centres[1][0] - 163) < 5
    # Together the parts cover the blob exactly once.
    total = sum(d.full_mask(240, 320).astype(int) for d in found)
    assert total.max() == 1


def test_one_elongated_berry_is_not_split():
    rgb_frame = frame_with([])
    cv2.ellipse(rgb_frame.rgb, (160, 120), (18, 26), 0, 0, 360, RED, -1)
    assert len(ColourDetector().detect(rgb_frame)) == 1


def test_empty_frame():
    assert ColourDetector().detect(frame_with([])) == []
