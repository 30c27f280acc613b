"""Rigid transforms and boxes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from harvester.geometry import Box, Transform

finite = st.floats(-10, 10, allow_nan=False)


@st.composite
def transforms(draw):
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0, 0, 0])
    w, x, y, z = q / np.linalg.norm(q)
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    t = np.array([draw(finite) for _ in range(3)])
    return Transform.from_rotation_translation(r, t)


points = st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=20).map(np.array)


@given(transforms(), points)
def test_inverse_undoes_apply(tf, pts):
    np.testing.assert_allclose(tf.inverse().apply(tf.apply(pts)), pts, atol=1e-9)
    assert (tf @ tf.inverse()).allclose(Transform.identity(), atol=1e-9)


@given(transforms(), transforms(), points)
def test_compose_applies_right_first(a, b, pts):
    np.testing.assert_allclose((a @ b).apply(pts), a.apply(b.apply(pts)), atol=1e-9)


@given(transforms(), points)
def test_rigid_transforms_keep_distances(tf, pts):
    d0 = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    q = tf.apply(pts)
    np.testing.assert_allclose(np.linalg.norm(q[:, None] - q[None], axis=-1), d0, atol=1e-9)


def test_about_z_and_single_points():
    tf = Transform.about_z(np.pi / 2, (1.0, 0.0, 0.0))
    np.testing.assert_allclose(tf.apply(np.array([1.0, 0.0, 0.0])), [1.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(tf.apply_vectors(np.array([[1.0, 0, 0]])), [[0, 1, 0]], atol=1e-12)


def test_bad_transforms_are_rejected():
    with pytest.raises(ValueError, match="4x4"):
        Transform(np.eye(3))
    with pytest.raises(ValueError, match="proper rotation"):
        Transform(np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="proper rotation"):
        Transform(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="finite"):
        Transform(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        Transform.identity().apply(np.zeros((4, 2)))


def test_box():
    b = Box.from_points(np.array([[0, 1, 2], [1, 3, 2.5], [np.nan, 0, 0]]))
    np.testing.assert_array_equal(b.lo, [0, 1, 2])
    np.testing.assert_array_equal(b.size, [1, 2, 0.5])
    np.testing.assert_array_equal(b.centre, [0.5, 2, 2.25])
    assert b.contains(np.array([[0.5, 2, 2.2], [2, 2, 2.2]])).tolist() == [True, False]
    assert b == Box.from_centre_size(b.centre, b.size)
    with pytest.raises(ValueError, match="below lo"):
        Box(np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="no finite points"):
        Box.from_points(np.full((2, 3), np.nan))
