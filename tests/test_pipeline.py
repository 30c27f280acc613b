"""perceive() on a ray-cast synthetic frame with known geometry."""

from __future__ import annotations

import numpy as np
import pytest
from fakes.synthetic import CAM_TO_ARM, GREEN, RED, K, render

from harvester.config import Config
from harvester.hardware import RGBDFrame
from harvester.perception.deproject import FrameError
from harvester.perception.pipeline import perceive
from harvester.perception.roi import occupied_blocks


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
