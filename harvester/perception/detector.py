"""Ripe-berry detection behind a small Protocol.

A :class:`Detector` turns an RGB-D frame into :class:`Detection` s, each a pixel mask with a
score. :class:`ColourDetector` is the first implementation: HSI thresholds for ripe red,
morphological clean-up, connected components, a split of touching berries at the ridge
between their distance-transform peaks, and a minimum size. A learned detector plugs in
through the same Protocol.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from harvester.hardware import RGBDFrame
from harvester.perception.hsi import HSILimits, in_limits, rgb_to_packed_hsi


@dataclass(frozen=True, eq=False)
class Detection:
    """One detected berry: its mask cropped to ``bbox = (u0, v0, u1, v1)`` (half-open pixel
    ranges) and a score in ``[0, 1]``."""

    bbox: tuple[int, int, int, int]
    mask: np.ndarray
    score: float

    @property
    def area(self) -> int:
        return int(np.count_nonzero(self.mask))

    def full_mask(self, height: int, width: int) -> np.ndarray:
        """The mask as a whole ``(height, width)`` image."""
        out = np.zeros((height, width), dtype=bool)
        u0, v0, u1, v1 = self.bbox
        out[v0:v1, u0:u1] = self.mask
        return out

    def pixels(self, width: int) -> np.ndarray:
        """Flat pixel indices ``v * width + u`` of the mask."""
        return mask_pixels(self.mask, self.bbox, width)


def mask_pixels(mask: np.ndarray, bbox: tuple[int, int, int, int], width: int) -> np.ndarray:
    """Flat pixel indices ``v * width + u`` of a mask cropped to ``bbox``."""
    vs, us = np.nonzero(mask)
    return (vs + bbox[1]) * width + (us + bbox[0])


@runtime_checkable
class Detector(Protocol):
    """Finds ripe berries in a frame."""

    def detect(self, frame: RGBDFrame) -> list[Detection]:
        """Detections, best first."""


@dataclass(frozen=True)
class ColourDetectorParams:
    """Thresholds of the colour detector (ripe strawberry red in PCL packed HSI)."""

    ripe: HSILimits = field(
        default_factory=lambda: HSILimits(h_min=-18, h_max=10, s_min=90, i_min=22)
    )
    min_area_px: int = 350
    open_px: int = 3
    close_px: int = 9
    split_touching: bool = True
    #: Neighbouring pixels whose depths differ by more than this belong to different
    #: objects (touching berries at different distances are cut apart there).
    depth_jump: float = 0.015
    #: A second distance-transform peak must be at least this fraction of the highest one.
    peak_ratio: float = 0.55
    #: Peaks closer than this fraction of the larger radius belong to one berry.
    peak_separation: float = 1.0
    #: Two notches in a blob's outline deeper than this fraction of its equivalent radius
    #: mark two overlapping berries: the blob is cut along the line between them.
    notch_depth: float = 0.2


def depth_edges(depth: np.ndarray, jump: float) -> np.ndarray:
    """Pixels next to a depth step larger than ``jump`` metres (or to missing depth)."""
    d = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    edge = np.zeros(d.shape, dtype=bool)
    for axis in (0, 1):
        step = np.abs(np.diff(d, axis=axis)) > jump
        if axis == 0:
            edge[1:] |= step
            edge[:-1] |= step
        else:
            edge[:, 1:] |= step
            edge[:, :-1] |= step
    return edge & (d > 0)


def _disk(size: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def _peaks(dist: np.ndarray, params: ColourDetectorParams) -> list[tuple[float, float, float]]:
    """Distance-transform peaks ``(row, col, radius)`` of one blob, largest first, merged
    when closer than ``peak_separation`` times the larger radius."""
    top = float(dist.max())
    if top <= 0:
        return []
    local_max = (dist >= cv2.dilate(dist, _disk(5))) & (dist >= params.peak_ratio * top)
    n, labels, _, _ = cv2.connectedComponentsWithStats(local_max.astype(np.uint8), connectivity=8)
    found = []
    for k in range(1, n):
        rows, cols = np.nonzero(labels == k)
        r = float(dist[rows, cols].max())
        found.append((float(rows.mean()), float(cols.mean()), r))
    found.sort(key=lambda p: -p[2])
    kept: list[tuple[float, float, float]] = []
    for p in found:
        if all(np.hypot(p[0] - q[0], p[1] - q[1]) >= params.peak_separation * q[2] for q in kept):
            kept.append(p)
    return kept


def _notch_cut(blob: np.ndarray, notch_depth: float) -> list[np.ndarray] | None:
    """Two parts of a blob cut between its two deepest outline notches (convexity defects),
    or ``None`` when it has fewer than two notches deeper than ``notch_depth`` times its
    equivalent radius (one round berry)."""
    if notch_depth <= 0:
        return None
    img = np.pad(blob, 1).astype(np.uint8)
    contours, _ = cv2.findContours(img, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    contour = max(contours, key=cv2.contourArea)
    if len(contour) < 8:
        return None
    hull = cv2.convexHull(contour, returnPoints=False)
    try:
        defects = cv2.convexityDefects(contour, hull)
    except cv2.error:  # a self-intersecting outline
        return None
    if defects is None or len(defects) < 2:
        return None
    defects = np.asarray(defects).reshape(-1, 4)  # OpenCV 4 and 5 differ in the shape
    points = np.asarray(contour).reshape(-1, 2)
    radius = np.sqrt(np.count_nonzero(blob) / np.pi)
    depth = defects[:, 3] / 256.0
    deep = np.argsort(-depth)[:2]
    if depth[deep[1]] < notch_depth * radius:
        return None
    (x0, y0), (x1, y1) = (points[defects[i, 2]] - 1 for i in deep)
    rows, cols = np.nonzero(blob)
    side = (x1 - x0) * (rows - y0) - (y1 - y0) * (cols - x0)  # which side of the cut line
    parts = []
    for keep in (side >= 0, side < 0):
        part = np.zeros_like(blob)
        part[rows[keep], cols[keep]] = True
        parts.append(part)
    return parts


class ColourDetector:
    """Ripe berries by colour (see the module docstring)."""

    def __init__(self, params: ColourDetectorParams | None = None) -> None:
        self.params = params or ColourDetectorParams()

    def candidate_mask(
        self, rgb: np.ndarray, hsi: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    ) -> np.ndarray:
        """The cleaned-up boolean mask of ripe-coloured pixels (``hsi``: the frame's packed
        HSI channels, if already computed)."""
        p = self.params
        channels = hsi if hsi is not None else rgb_to_packed_hsi(rgb)
        mask = in_limits(channels, p.ripe).astype(np.uint8)
        if p.open_px > 1:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(p.open_px))
        if p.close_px > 1:
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(p.close_px))
        # Fill enclosed holes (specular highlights, seeds): outer contours drawn filled.
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        filled = np.zeros_like(mask)
        cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
        return filled.astype(bool)

    def detect(
        self, frame: RGBDFrame, hsi: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    ) -> list[Detection]:
        """Detections, best first; ``hsi`` are the frame's packed HSI channels if the caller
        has them already (the pipeline computes them once for the background filter too)."""
        rgb = np.asarray(frame.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"RGB image must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        mask = self.candidate_mask(rgb, hsi)
        if self.params.split_touching and self.params.depth_jump > 0 and mask.any():
            # Only the rows and columns that hold candidates need the depth steps.
            rows = np.flatnonzero(mask.any(axis=1))
            cols = np.flatnonzero(mask.any(axis=0))
            r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
            depth = np.asarray(frame.depth)[r0:r1, c0:c1].astype(np.float32)
            depth = cv2.medianBlur(np.nan_to_num(depth, nan=0.0, posinf=0.0), 5)
            # Steps inside a blob, away from its rim (where a round surface turns away steeply).
            sub = mask[r0:r1, c0:c1]
            interior = cv2.erode(sub.astype(np.uint8), _disk(5)).astype(bool)
            sub &= ~(depth_edges(depth, self.params.depth_jump) & interior)
        return self.detect_mask(mask)

    def detect_mask(self, mask: np.ndarray) -> list[Detection]:
        """Detections from a boolean candidate mask (components, split, size filter)."""
        p = self.params
        n, labels, stats, _ = cv2.connectedComponentsWithStats(
            mask.astype(np.uint8), connectivity=8
        )
        out: list[Detection] = []
        for k in range(1, n):
            x, y, w, h, area = (int(v) for v in stats[k])
            if area < p.min_area_px:
                continue
            blob = labels[y : y + h, x : x + w] == k
            for part in self._split(blob):
                if np.count_nonzero(part) < p.min_area_px:
                    continue
                out.append(self._detection(part, x, y))
        out.sort(key=lambda d: (-d.score, -d.area))
        return out

    def _split(self, blob: np.ndarray) -> list[np.ndarray]:
        if not self.params.split_touching:
            return [blob]
        padded = np.pad(blob, 1).astype(np.uint8)
        dist = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
        peaks = _peaks(dist, self.params)
        if len(peaks) < 2:
            cut = _notch_cut(blob, self.params.notch_depth)
            if cut is None:
                return [blob]
            return [part for part in cut if np.any(part)]
        rows, cols = np.nonzero(blob)
        centres = np.array([(r, c) for r, c, _ in peaks])
        radii = np.array([rad for _, _, rad in peaks])
        # Each pixel goes to the peak it is relatively closest to (a power diagram).
        d2 = (rows[:, None] - centres[:, 0]) ** 2 + (cols[:, None] - centres[:, 1]) ** 2
        owner = np.argmin(d2 - radii**2, axis=1)
        parts = []
        for i in range(len(peaks)):
            part = np.zeros_like(blob)
            part[rows[owner == i], cols[owner == i]] = True
            parts.append(part)
        return parts

    @staticmethod
    def _detection(part: np.ndarray, x: int, y: int) -> Detection:
        rows, cols = np.nonzero(part)
        r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        mask = part[r0:r1, c0:c1]
        # Score: how round the blob is (area over its bounding ellipse), in [0, 1].
        ellipse = np.pi / 4 * (r1 - r0) * (c1 - c0)
        score = float(min(1.0, np.count_nonzero(mask) / ellipse))
        return Detection((int(x + c0), int(y + r0), int(x + c1), int(y + r1)), mask, score)
