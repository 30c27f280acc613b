"""De-projection against known geometry; bad frames give clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from harvester.hardware import CameraIntrinsics
from harvester.perception.deproject import FrameError, deproject, project

K = CameraIntrinsics(width=64, height=48, fx=50.0, fy=55.0, cx=31.5, cy=23.5)


def test_plane_at_known_distance():
    depth = np.full((48, 64), 0.8, dtype=np.float32)
    pts, pix = deproject(depth, K)
    assert pts.shape == (48 * 64, 3) and pts.dtype == np.float32
    np.testing.assert_allclose(pts[:, 2], 0.8)
    # Pixel (u=63, v=0): right edge, top row.
    i = int(np.flatnonzero(pix == 63)[0])
    np.testing.assert_allclose(
        pts[i], [(63 - 31.5) * 0.8 / 50, (0 - 23.5) * 0.8 / 55, 0.8], rtol=1e-6
    )


def test_invalid_depth_is_skipped_and_mask_applies():
    depth = np.full((48, 64), 0.5, dtype=np.float32)
    depth[0, 0] = 0.0
    depth[0, 1] = np.nan
    depth[0, 2] = np.inf
    depth[0, 3] = -1.0
    pts, pix = deproject(depth, K)
    assert len(pts) == 48 * 64 - 4 and 0 not in pix and 3 not in pix
    mask = np.zeros((48, 64), dtype=bool)
    mask[10, 20:25] = True
    pts, pix = deproject(depth, K, mask)
    assert pix.tolist() == [10 * 64 + u for u in range(20, 25)]
    assert len(deproject(np.zeros((48, 64), np.float32), K)[0]) == 0


def test_bad_frames_give_clear_errors():
    with pytest.raises(FrameError, match=r"depth image is \(48, 63\).*\(48, 64\)"):
        deproject(np.zeros((48, 63), np.float32), K)
    with pytest.raises(FrameError, match="floating-point"):
        deproject(np.zeros((48, 64), np.uint16), K)
    with pytest.raises(FrameError, match="mask"):
        deproject(np.zeros((48, 64), np.float32), K, np.zeros((4, 4), bool))


@given(st.integers(0, 63), st.integers(0, 47), st.floats(0.1, 3.0))
def test_project_inverts_deproject(u, v, d):
    depth = np.zeros((48, 64), dtype=np.float32)
    depth[v, u] = d
    pts, pix = deproject(depth, K)
    assert pix.tolist() == [v * 64 + u]
    np.testing.assert_allclose(project(pts, K)[0], [u, v], atol=1e-3)
