"""The perception pipeline: frame in, localised targets with their obstacle grids out.

Steps (paper sec. 3.1, Fig. 9):

1. de-project every valid depth pixel and transform it to the arm frame;
2. remove the background (silver table, black irrigation tubes) with the HSI filter;
3. detect ripe berries in the RGB image (a :class:`~harvester.perception.detector.Detector`);
4. localise each detection: its eroded mask's points, depth outliers (flying pixels at the
   silhouette) rejected, give the berry's visible extent; the hidden back half is completed
   along the viewing ray assuming the berry is as deep as it is wide;
5. count the obstacle points (the filtered cloud minus the target's own mask) in the
   target's 36 RoI blocks and threshold them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from harvester.config import Config, PerceptionConfig
from harvester.geometry import Box, Transform
from harvester.hardware import CameraIntrinsics, RGBDFrame
from harvester.perception.deproject import FrameError, deproject
from harvester.perception.detector import (
    ColourDetector,
    ColourDetectorParams,
    Detection,
    Detector,
    mask_pixels,
)
from harvester.perception.hsi import HSILimits, hsi_mask
from harvester.perception.roi import count_blocks, occupancy, scaled_thresholds

#: Fewest valid points a detection needs to be localised.
MIN_TARGET_POINTS = 20

#: The target's own points: its mask grown by this many pixels (the silhouette's rim and
#: the depth-edge lines the detector cut out are the target's too, not obstacles).
OWN_MARGIN_PX = 2


def _grown_pixels(det: Detection, margin: int, width: int, height: int) -> np.ndarray:
    """Flat pixel indices of a detection's mask grown by ``margin`` pixels."""
    if margin <= 0:
        return det.pixels(width)
    u0, v0, u1, v1 = det.bbox
    a, b = max(0, u0 - margin), max(0, v0 - margin)
    c, d = min(width, u1 + margin), min(height, v1 + margin)
    crop = np.zeros((d - b, c - a), dtype=np.uint8)
    crop[v0 - b : v1 - b, u0 - a : u1 - a] = det.mask
    size = 2 * margin + 1
    grown = cv2.dilate(crop, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    return mask_pixels(grown.astype(bool), (a, b, c, d), width)


@dataclass(frozen=True, eq=False)
class Target:
    """A localised ripe berry (arm frame, metres)."""

    id: int
    centre: np.ndarray
    box: Box
    counts: np.ndarray
    occupancy: np.ndarray
    score: float
    n_points: int
    pixel_centre: tuple[float, float]
    detection: Detection = field(repr=False)


def limits(lo: tuple[int, int, int], hi: tuple[int, int, int]) -> HSILimits:
    return HSILimits(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])


def make_detector(config: PerceptionConfig) -> Detector:
    """The detector named in the configuration."""
    if config.detector == "colour":
        return ColourDetector(
            ColourDetectorParams(
                ripe=limits(config.ripe_hsi_min, config.ripe_hsi_max),
                min_area_px=config.min_area_px,
                split_touching=config.split_touching,
                depth_jump=config.depth_jump,
            )
        )
    raise ValueError(f"perception.detector: unknown detector {config.detector!r}")


def _to_arm(points: np.ndarray, camera_to_arm: Transform) -> np.ndarray:
    r = camera_to_arm.rotation.astype(np.float32)
    t = camera_to_arm.translation.astype(np.float32)
    return points @ r.T + t


def _check_frame(frame: RGBDFrame) -> None:
    rgb = np.asarray(frame.rgb)
    k = frame.intrinsics
    if rgb.shape != (k.height, k.width, 3) or rgb.dtype != np.uint8:
        raise FrameError(
            f"RGB image is {rgb.shape} {rgb.dtype}, expected ({k.height}, {k.width}, 3) uint8"
        )


def localise(
    points_cam: np.ndarray,
    pixels: np.ndarray,
    intrinsics: CameraIntrinsics,
    camera_to_arm: Transform,
    erode_px: float = 0.0,
) -> tuple[np.ndarray, Box] | None:
    """Centre and box (arm frame) of one berry from its visible points (camera frame) and
    their flat pixel indices.

    * Depth outliers (flying pixels at the silhouette) are dropped (median +/- 4 MAD).
    * The berry's centre lies on the ray through the middle of its silhouette, one radius
      behind the visible front surface on that ray; the radius is half the silhouette's
      width (the berry is taken to be round in cross-section).
    * The box is axis-aligned in the arm frame: the visible extent in ``x`` and ``z``, and
      as deep (``y``) as it is wide.

    ``erode_px`` is how far (pixels) the mask was eroded: the extents are widened by that
    much again. Returns ``None`` when too few points survive.
    """
    if len(points_cam) < MIN_TARGET_POINTS:
        return None
    z = points_cam[:, 2].astype(np.float64)
    med = float(np.median(z))
    mad = float(np.median(np.abs(z - med)))
    keep = np.abs(z - med) <= max(4.0 * 1.4826 * mad, 0.004)
    p = points_cam[keep].astype(np.float64)
    if len(p) < MIN_TARGET_POINTS:
        return None
    k = intrinsics
    v, u = np.divmod(pixels[keep], k.width)
    u_lo, u_hi = np.percentile(u, [0.5, 99.5])
    v_lo, v_hi = np.percentile(v, [0.5, 99.5])
    ray = np.array([((u_lo + u_hi) / 2 - k.cx) / k.fx, ((v_lo + v_hi) / 2 - k.cy) / k.fy, 1.0])
    ray /= np.linalg.norm(ray)

    arm = camera_to_arm.apply(p)
    pad = erode_px * med / k.fx
    x_lo, x_hi = np.percentile(arm[:, 0], [0.5, 99.5])
    z_lo, z_hi = np.percentile(arm[:, 2], [0.5, 99.5])
    width = x_hi - x_lo + 2.0 * pad
    height = z_hi - z_lo + 2.0 * pad
    radius = max(width / 2.0, 1e-3)

    # The front surface on the centre ray: the range of the points seen close to that ray.
    rng = np.linalg.norm(p, axis=1)
    off_ray = np.linalg.norm(p - np.outer(p @ ray, ray), axis=1)
    near = off_ray <= 0.4 * radius
    front = float(np.median(rng[near])) if np.any(near) else float(rng.min())
    centre = camera_to_arm.apply(ray * (front + radius))
    return centre, Box.from_centre_size(centre, np.array([width, width, height]))


def perceive(
    frame: RGBDFrame,
    camera_to_arm: Transform,
    config: Config,
    detector: Detector | None = None,
) -> list[Target]:
    """Detected, localised ripe berries with their RoI block counts and occupancy.

    A frame with no valid depth gives no targets; a frame whose images disagree in size with
    its intrinsics raises :class:`FrameError`.
    """
    _check_frame(frame)
    pc = config.perception
    k = frame.intrinsics
    cam = config.camera
    points_cam, pixels = deproject(frame.depth, k, min_depth=cam.min_depth, max_depth=cam.max_depth)
    if len(pixels) == 0:
        return []
    colours = np.asarray(frame.rgb).reshape(-1, 3)[pixels]
    keep = hsi_mask(colours, limits(pc.background_hsi_min, pc.background_hsi_max))
    cloud_arm = _to_arm(points_cam, camera_to_arm)
    # Where each valid pixel sits in the point arrays (-1: no valid depth).
    where = np.full(k.width * k.height, -1, dtype=np.int64)
    where[pixels] = np.arange(len(pixels))

    thresholds = config.roi.thresholds
    if config.roi.scale_with_resolution:
        thresholds = scaled_thresholds(
            thresholds, (k.width, k.height), config.roi.reference_resolution
        )
    erode = cv2.getStructuringElement(
        cv2.MORPH_ELLIPSE, (2 * pc.mask_erode_px + 1, 2 * pc.mask_erode_px + 1)
    )

    # Counting is additive: count the whole filtered cloud, then take off the target's own
    # mask points, instead of building a cloud per target.
    background_free = cloud_arm[keep]
    detections = (detector or make_detector(pc)).detect(frame)
    targets: list[Target] = []
    for det in detections:
        own = where[_grown_pixels(det, OWN_MARGIN_PX, k.width, k.height)]
        own = own[own >= 0]
        inner = det.mask
        if pc.mask_erode_px > 0:
            inner = cv2.erode(det.mask.astype(np.uint8), erode).astype(bool)
        inner_idx = where[mask_pixels(inner, det.bbox, k.width)]
        inner_idx = inner_idx[inner_idx >= 0]
        if len(inner_idx) < MIN_TARGET_POINTS:
            inner_idx = own
        eroded = pc.mask_erode_px if len(inner_idx) < len(own) else 0
        located = localise(points_cam[inner_idx], pixels[inner_idx], k, camera_to_arm, eroded)
        if located is None:
            continue
        centre, box = located
        counts = count_blocks(background_free, box.lo, box.hi)
        counts -= count_blocks(cloud_arm[own[keep[own]]], box.lo, box.hi)
        vs, us = np.nonzero(det.mask)
        targets.append(
            Target(
                id=len(targets),
                centre=centre,
                box=box,
                counts=counts,
                occupancy=occupancy(counts, thresholds),
                score=det.score,
                n_points=len(inner_idx),
                pixel_centre=(float(us.mean() + det.bbox[0]), float(vs.mean() + det.bbox[1])),
                detection=det,
            )
        )
    return targets
