"""Depth images to 3D points (pinhole model), vectorised.

Camera frame: the optical frame of the colour camera, ``x`` to the right in the image,
``y`` down, ``z`` along the optical axis (forwards), metres. A pixel ``(u, v)`` with depth
``d`` is at ``((u - cx) d / fx, (v - cy) d / fy, d)``.
"""

from __future__ import annotations

import numpy as np

from harvester.errors import FrameError
from harvester.geometry import Transform
from harvester.hardware import CameraIntrinsics

__all__ = [
    "FrameError", "check_depth", "deproject", "deproject_to", "project", "valid_depth",
]


def check_depth(depth: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """The depth image as an array, after checking it matches the intrinsics."""
    d = np.asarray(depth)
    expected = (intrinsics.height, intrinsics.width)
    if d.shape != expected:
        raise FrameError(f"depth image is {d.shape}, the intrinsics say {expected} (H, W)")
    if not np.issubdtype(d.dtype, np.floating):
        raise FrameError(f"depth must be floating-point metres, got {d.dtype}")
    return d


def deproject(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    mask: np.ndarray | None = None,
    min_depth: float = 0.0,
    max_depth: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Points of the valid pixels (optionally only those in ``mask``), camera frame.

    Returns ``(points, pixels)``: ``points`` is ``(M, 3)`` ``float32``; ``pixels`` the flat
    indices ``v * W + u`` of those pixels (to look up colours or instance ids). Pixels with
    zero, negative, non-finite or out-of-range depth are skipped.
    """
    d = check_depth(depth, intrinsics)
    valid = np.isfinite(d) & (d > min_depth) & (d > 0) & (d <= max_depth)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != d.shape:
            raise FrameError(f"mask is {m.shape}, the depth image is {d.shape}")
        valid &= m
    pixels = np.flatnonzero(valid)
    v, u = np.divmod(pixels, intrinsics.width)
    z = d.reshape(-1)[pixels].astype(np.float32)
    points = np.empty((len(pixels), 3), dtype=np.float32)
    points[:, 0] = (
        (u.astype(np.float32) - np.float32(intrinsics.cx)) * z / np.float32(intrinsics.fx)
    )
    points[:, 1] = (
        (v.astype(np.float32) - np.float32(intrinsics.cy)) * z / np.float32(intrinsics.fy)
    )
    points[:, 2] = z
    return points, pixels


def project(points: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Pixel coordinates ``(N, 2)`` (``u, v``, floats) of camera-frame points in front of the
    camera; the inverse of :func:`deproject`."""
    p = np.asarray(points, dtype=float)
    z = p[:, 2]
    return np.stack(
        [p[:, 0] * intrinsics.fx / z + intrinsics.cx, p[:, 1] * intrinsics.fy / z + intrinsics.cy],
        axis=1,
    )


def valid_depth(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    min_depth: float = 0.0,
    max_depth: float = np.inf,
) -> np.ndarray:
    """Boolean image of the pixels with a usable depth (finite, positive, in range)."""
    d = check_depth(depth, intrinsics)
    return np.isfinite(d) & (d > min_depth) & (d > 0) & (d <= max_depth)


def deproject_to(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    camera_to_frame: Transform,
    mask: np.ndarray | None = None,
    min_depth: float = 0.0,
    max_depth: float = np.inf,
    pixels: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`deproject`, but the points come out directly in another frame (the arm
    frame, usually): ``p = t + depth * (R @ ray)``. ``float32`` points and their flat
    pixel indices. ``pixels`` (flat indices, all with valid depth) replaces the search for
    valid pixels when the caller already has them."""
    d = check_depth(depth, intrinsics)
    if pixels is None:
        valid = valid_depth(d, intrinsics, min_depth, max_depth)
        if mask is not None:
            m = np.asarray(mask, dtype=bool)
            if m.shape != d.shape:
                raise FrameError(f"mask is {m.shape}, the depth image is {d.shape}")
            valid &= m
        pixels = np.flatnonzero(valid)
    z = d.reshape(-1)[pixels].astype(np.float32)
    k = intrinsics
    v, u = np.divmod(pixels, k.width)
    xr = ((u - k.cx) / k.fx).astype(np.float32)
    yr = ((v - k.cy) / k.fy).astype(np.float32)
    rot = camera_to_frame.rotation.astype(np.float32)
    t = camera_to_frame.translation.astype(np.float32)
    points = np.empty((len(pixels), 3), dtype=np.float32)
    for j in range(3):
        points[:, j] = (rot[j, 0] * xr + rot[j, 1] * yr + rot[j, 2]) * z + t[j]
    return points, pixels
