"""Waypoint paths: duplicate removal, collinear merging, point-to-segment distances."""

from __future__ import annotations

import numpy as np

DUP_EPS = 1e-9  # m: consecutive waypoints closer than this are the same point
_COLLINEAR_EPS = 1e-9  # |u_k x u_{k+1}| below this (and same direction) merges segments


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of ``points`` ``(N, 3)`` from the segments ``a``-``b`` (``(3,)`` or
    ``(N, 3)`` each)."""
    p = np.asarray(points, dtype=float)
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ab = b - a
    denom = np.sum(ab * ab, axis=-1)
    t = np.where(denom > 0, np.sum((p - a) * ab, axis=-1) / np.where(denom > 0, denom, 1), 0)
    t = np.clip(t, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1)


def clean_path(
    waypoints: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop duplicate waypoints and merge collinear segments.

    Returns the corner points ``(n + 1, 3)``, and for every input waypoint the segment it
    lies on and its distance along that segment (a corner belongs to the segment it
    starts, the last waypoint to the last segment).
    """
    w = waypoints
    # a waypoint is kept when it differs from the previous kept one; duplicates of a
    # point are contiguous, so comparing with the previous input point is enough
    keep = np.empty(len(w), dtype=bool)
    keep[0] = True
    keep[1:] = _norms(w[1:] - w[:-1]) > DUP_EPS
    pts = w[keep]
    if len(pts) == 1:
        return pts, np.zeros(len(w), dtype=int), np.zeros(len(w))
    d = pts[1:] - pts[:-1]
    u = d / _norms(d)[:, None]
    a, b = u[:-1], u[1:]
    a0, a1, a2, b0, b1, b2 = a[:, 0], a[:, 1], a[:, 2], b[:, 0], b[:, 1], b[:, 2]
    # |a x b| (np.cross's products and differences) and a . b (np.sum's order)
    cross = np.sqrt(_sq(a1 * b2 - a2 * b1) + _sq(a2 * b0 - a0 * b2) + _sq(a0 * b1 - a1 * b0))
    straight = (cross < _COLLINEAR_EPS) & (a0 * b0 + a1 * b1 + a2 * b2 > 0)
    is_corner = np.ones(len(pts), dtype=bool)
    is_corner[1:-1] = ~straight
    corners = np.flatnonzero(is_corner)  # indices into pts
    corner_pts = pts[corners]
    n_seg = len(corners) - 1
    j = np.cumsum(keep) - 1  # for every input waypoint: index of its kept point in pts
    seg_of = np.clip(np.searchsorted(corners, j, side="right") - 1, 0, n_seg - 1)
    along = _norms(pts[j] - corner_pts[seg_of])
    return corner_pts, seg_of, along


def _sq(x: np.ndarray) -> np.ndarray:
    return x * x


def _norms(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=1)`` of ``(N, 3)`` rows, bit for bit, without the
    reduction."""
    x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
    return np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
