"""Finding the calibration marker (a ball of known diameter) in an RGB-D frame (pure).

The marker is painted a saturated blue (:data:`MARKER_RGB`), a colour nothing else on the
bench has (red, white and green berries, green leaves, the silver table, black tubes):
its pixels are those whose blue channel clearly dominates. They are de-projected with
:func:`harvester.perception.deproject` and a sphere of the known radius is fitted to the
surface points by :func:`calibration.fit.fit_sphere_known_radius` (RANSAC, then a
geometric refinement), which drops flying pixels at the silhouette and stray pixels.

A frame is refused (:class:`MarkerNotFound`, with the reason) when too few marker pixels
have depth, when less than ``min_visible`` of the ball's expected disc is seen (an
occluded marker: a fit on a sliver is poorly conditioned), or when too few of the points
lie on the fitted sphere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.fit import fit_sphere_known_radius
from harvester.hardware import RGBDFrame
from harvester.perception.deproject import deproject

#: The marker's material colour (linear RGB in [0, 1]) in the simulator.
MARKER_RGB = (0.05, 0.30, 0.95)


class MarkerNotFound(ValueError):
    """The marker could not be localised in a frame; the message says why."""


@dataclass(frozen=True, eq=False)
class MarkerObservation:
    """The marker's centre in the camera frame [m] and how it was found."""

    centre: np.ndarray
    pixels: int  # marker-coloured pixels with depth
    inliers: int  # points on the fitted sphere
    rms: float  # radial RMS of the inliers [m]
    visible: float  # pixels / expected pixels of the whole disc


def marker_mask(rgb: np.ndarray, min_blue: int = 40) -> np.ndarray:
    """Pixels of the marker's colour: blue above ``min_blue`` and at least 1.6 times red
    and 1.25 times green."""
    c = np.asarray(rgb)
    if c.ndim != 3 or c.shape[2] != 3:
        raise ValueError(f"rgb must have shape (H, W, 3), got {c.shape}")
    r = c[..., 0].astype(np.int32)
    g = c[..., 1].astype(np.int32)
    b = c[..., 2].astype(np.int32)
    return (b >= min_blue) & (5 * b >= 8 * r) & (4 * b >= 5 * g)


def locate_marker(
    frame: RGBDFrame,
    diameter: float,
    *,
    min_pixels: int = 200,
    min_visible: float = 0.4,
    min_inlier_fraction: float = 0.5,
    seed: int = 0,
) -> MarkerObservation:
    """The centre (camera frame) of the ball of ``diameter`` [m] seen in ``frame``."""
    if not diameter > 0:
        raise ValueError(f"marker diameter must be > 0, got {diameter}")
    mask = marker_mask(frame.rgb)
    points, _ = deproject(frame.depth, frame.intrinsics, mask)
    n = len(points)
    if n < min_pixels:
        raise MarkerNotFound(f"only {n} marker pixels with depth (need {min_pixels})")
    pts = points.astype(float)
    radius = diameter / 2
    try:
        fit = fit_sphere_known_radius(pts, radius, seed=seed)
    except ValueError as exc:
        raise MarkerNotFound(f"no sphere fit: {exc}") from None
    frac = fit.n_inliers / n
    if frac < min_inlier_fraction:
        raise MarkerNotFound(
            f"only {100 * frac:.0f} % of the marker points lie on one sphere"
        )
    z = float(fit.centre[2])
    if z <= radius:
        raise MarkerNotFound(f"implausible marker depth {z:.3f} m")
    k = frame.intrinsics
    expected = np.pi * (k.fx * radius / z) * (k.fy * radius / z)
    visible = n / expected
    if visible < min_visible:
        raise MarkerNotFound(
            f"marker mostly hidden: {n} pixels of the {expected:.0f} expected "
            f"({100 * visible:.0f} % visible, need {100 * min_visible:.0f} %)"
        )
    return MarkerObservation(fit.centre, n, fit.n_inliers, fit.rms, float(visible))
