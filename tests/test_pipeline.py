"""perceive() on a ray-cast synthetic frame with known geometry."""

from __future__ import annotations

import numpy as np
import pytest

from harvester.config import Config
from harvester.geometry import Transform
from harvester.hardware import CameraIntrinsics, RGBDFrame
from harvester.perception.deproject import FrameError
from harvester.perception.pipeline import perceive
from harvester.perception.roi import occupied_blocks

K = CameraIntrinsics(1280, 720, 915.0, 915.0, 640.0, 360.0)
# Camera optical frame (x right, y down, z forward) to the arm frame (x right, y to the
# table, z up), camera at the arm base 0.30 m up, looking at the plants.
CAM_TO_ARM = Transform.from_rotation_translation(
    np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]), np.array([0.0, 0.0, 0.30])
)
RED, GREEN, SILVER, BLACK = (200, 30, 40), (60, 140, 50), (180, 180, 185), (20, 20, 22)


def render(spheres, table_y=0.55):
    """Ray-cast spheres ``(centre_arm, radius, colour)`` in front of a silver table."""
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    d_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    o = CAM_TO_ARM.translation
    d = CAM_TO_ARM.apply_vectors(d_cam)  # ray directions in the arm frame, unit depth
    t_best = (table_y - o[1]) / d[:, 1]
    colour = np.tile(np.array(SILVER, np.uint8), (len(d), 1))
    colour[np.abs(o[2] + t_best * d[:, 2] - 0.12) < 0.01] = BLACK  # irrigation tube
    for c, r, col in spheres:
        oc = o - np.asarray(c)
        a = np.einsum("ij,ij->i", d, d)
        b = d @ oc
        disc = b * b - a * (oc @ oc - r * r)
        hit = disc > 0
        t = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0.0))) / a, np.inf)
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        colour[closer] = col
    depth = t_best.reshape(K.height, K.width).astype(np.float32)  # unit-z rays: t is depth
    return RGBDFrame(colour.reshape(K.height, K.width, 3), depth, K, 0.0)


def test_isolated_berry_with_an_obstacle_below():
    berry = np.array([0.02, 0.40, 0.30])
    frame = render([(berry, 0.015, RED), (berry + [0, 0.008, -0.045], 0.015, GREEN)])
    (target,) = perceive(frame, CAM_TO_ARM, Config())
    assert np.linalg.norm(target.centre - berry) < 0.003
    np.testing.assert_allclose(target.box.size, [0.03, 0.03, 0.03], atol=0.003)
    assert occupied_blocks(target.occupancy[3]) == {"C_C"}
    for layer in range(3):
        assert occupied_blocks(target.occupancy[layer]) == frozenset()
    # The target's own points are not obstacles.
    assert target.counts[1:3, 1, 1].max() < 50


def test_obstacle_beside_and_background_removed():
    berry = np.array([-0.03, 0.42, 0.32])
    frame = render([(berry, 0.016, RED), (berry + [0.034, 0, 0.0], 0.016, GREEN)])
    (target,) = perceive(frame, CAM_TO_ARM, Config())
    assert np.linalg.norm(target.centre - berry) < 0.003
    assert "R_C" in occupied_blocks(target.occupancy[2])
    assert "R_C" in occupied_blocks(target.occupancy[1])
    # The silver table behind is filtered out: nothing behind the rear row.
    assert target.counts[:, 2, :].sum() < 50


def test_frames_without_depth_or_with_wrong_sizes():
    frame = render([])
    empty = RGBDFrame(frame.rgb, np.zeros_like(frame.depth), K, 0.0)
    assert perceive(empty, CAM_TO_ARM, Config()) == []
    nan = RGBDFrame(frame.rgb, np.full_like(frame.depth, np.nan), K, 0.0)
    assert perceive(nan, CAM_TO_ARM, Config()) == []
    with pytest.raises(FrameError, match="RGB image"):
        perceive(RGBDFrame(frame.rgb[:10], frame.depth, K, 0.0), CAM_TO_ARM, Config())
    with pytest.raises(FrameError, match="depth image"):
        perceive(RGBDFrame(frame.rgb, frame.depth[:, :10], K, 0.0), CAM_TO_ARM, Config())
