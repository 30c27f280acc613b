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
    step = np.linalg.norm(np.diff(w, axis=0), axis=1)
    keep = np.concatenate(([True], step > DUP_EPS))
    kept_idx = np.flatnonzero(keep)
    pts = w[kept_idx]
    if len(pts) == 1:
        return pts, np.zeros(len(w), dtype=int), np.zeros(len(w))
    d = np.diff(pts, axis=0)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    cross = np.linalg.norm(np.cross(u[:-1], u[1:]), axis=1)
    straight = (cross < _COLLINEAR_EPS) & (np.sum(u[:-1] * u[1:], axis=1) > 0)
    is_corner = np.concatenate(([True], ~straight, [True]))
    corners = np.flatnonzero(is_corner)  # indices into pts
    corner_pts = pts[corners]
    n_seg = len(corners) - 1
    j = np.cumsum(keep) - 1  # for every input waypoint: index of its kept point in pts
    seg_of = np.clip(np.searchsorted(corners, j, side="right") - 1, 0, n_seg - 1)
    along = np.linalg.norm(pts[j] - corner_pts[seg_of], axis=1)
    return corner_pts, seg_of, along
