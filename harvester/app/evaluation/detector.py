"""Instance-segmentation quality of a detector on labelled frames, per category of berry.

Each ripe berry of a frame (an instance of its mask image) is matched one-to-one, greedily
by mask IoU, to the detections; a match needs IoU >= :data:`MATCH_IOU`. Per category:

* ``recall``: matched berries over the category's berries;
* ``mask_iou``: the mean over the category's berries of the best IoU any detection has with
  the berry's visible mask (0 when none overlaps), so a merged pair or a half mask costs;

and over the whole frame, ``precision``: detections matched to a ripe berry (of any
visibility) over all detections. The categories (visible fraction ``v``: visible pixels
over the pixels the berry would cover unoccluded; only simulated frames know it, others
count as fully visible):

* ``all``: ``v >= 0.6`` (the perception issue's recall set);
* ``partly occluded``: ``0.3 <= v < 0.85``;
* ``touching``: ``v >= 0.3`` and its visible mask within :data:`TOUCH_PX` pixels of another
  ripe berry's.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np

from harvester.hardware import CameraIntrinsics, RGBDFrame
from harvester.perception.dataset import Sample
from harvester.perception.detector import Detection, Detector

MATCH_IOU = 0.5
TOUCH_PX = 2
CATEGORIES = ("all", "partly occluded", "touching")


@dataclass
class CategoryTally:
    berries: int = 0
    matched: int = 0
    iou_sum: float = 0.0

    def add(self, other: CategoryTally) -> None:
        self.berries += other.berries
        self.matched += other.matched
        self.iou_sum += other.iou_sum

    @property
    def recall(self) -> float:
        return self.matched / self.berries if self.berries else float("nan")

    @property
    def mask_iou(self) -> float:
        return self.iou_sum / self.berries if self.berries else float("nan")


@dataclass
class DetectorTally:
    frames: int = 0
    detections: int = 0
    true_detections: int = 0
    categories: dict[str, CategoryTally] = field(
        default_factory=lambda: {c: CategoryTally() for c in CATEGORIES}
    )

    def add(self, other: DetectorTally) -> None:
        self.frames += other.frames
        self.detections += other.detections
        self.true_detections += other.true_detections
        for c in CATEGORIES:
            self.categories[c].add(other.categories[c])

    @property
    def precision(self) -> float:
        return self.true_detections / self.detections if self.detections else float("nan")

    def figures(self) -> dict[str, float]:
        out = {"precision": self.precision}
        for c, t in self.categories.items():
            out[f"recall {c}"] = t.recall
            out[f"mask_iou {c}"] = t.mask_iou
        return out


def touching(instances: np.ndarray, px: int = TOUCH_PX) -> set[int]:
    """Instance ids whose mask lies within ``px`` pixels of another instance's. Pure."""
    out: set[int] = set()
    kernel = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    ids = [int(i) for i in np.unique(instances) if i > 0]
    for k in ids:
        own = (instances == k).astype(np.uint8)
        ring = cv2.dilate(own, kernel).astype(bool)
        others = instances[ring]
        if np.any((others > 0) & (others != k)):
            out.add(k)
    return out


def iou_matrix(detections: list[Detection], instances: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """``(D, K)`` mask IoUs of detections against the frame's instances, and the ids."""
    ids = [int(i) for i in np.unique(instances) if i > 0]
    index = {k: j for j, k in enumerate(ids)}
    areas = np.bincount(instances.reshape(-1), minlength=max(ids, default=0) + 1)
    iou = np.zeros((len(detections), len(ids)))
    for d, det in enumerate(detections):
        u0, v0, u1, v1 = det.bbox
        under = instances[v0:v1, u0:u1][det.mask]
        values, inter = np.unique(under[under > 0], return_counts=True)
        for k, n in zip(values, inter, strict=True):
            j = index[int(k)]
            iou[d, j] = n / (det.area + areas[k] - n)
    return iou, ids


def score_detections(detections: list[Detection], sample: Sample) -> DetectorTally:
    """Score one frame's detections against its labels (see the module docstring)."""
    iou, ids = iou_matrix(detections, sample.instances)
    tally = DetectorTally(frames=1, detections=len(detections))
    matched: dict[int, float] = {}
    used: set[int] = set()
    if iou.size:
        for flat in np.argsort(-iou, axis=None):
            d, j = np.unravel_index(flat, iou.shape)
            if iou[d, j] < MATCH_IOU:
                break
            if d in used or ids[j] in matched:
                continue
            used.add(int(d))
            matched[ids[j]] = float(iou[d, j])
    tally.true_detections = len(used)
    touch = touching(sample.instances)
    best = iou.max(axis=0) if len(detections) else np.zeros(len(ids))
    for j, k in enumerate(ids):
        v = sample.visible.get(k, 1.0)
        cats = []
        if v >= 0.6:
            cats.append("all")
        if 0.3 <= v < 0.85:
            cats.append("partly occluded")
        if v >= 0.3 and k in touch:
            cats.append("touching")
        for c in cats:
            t = tally.categories[c]
            t.berries += 1
            t.matched += int(k in matched)
            t.iou_sum += float(best[j])
    return tally


def frame_of(sample: Sample) -> RGBDFrame:
    """An RGB-D frame around a sample's image and depth (zero where unknown). Detectors
    only look at the images, so the intrinsics are nominal."""
    h, w = sample.instances.shape
    k = CameraIntrinsics(width=w, height=h, fx=w, fy=w, cx=w / 2, cy=h / 2)
    depth = sample.depth if sample.depth is not None else np.zeros((h, w), np.float32)
    return RGBDFrame(rgb=sample.rgb, depth=depth, intrinsics=k, timestamp=0.0)


def evaluate_detector(
    detect: Callable[[Sample], list[Detection]] | Detector, samples: Iterable[Sample]
) -> DetectorTally:
    """Score a detector (or a function of a sample) over ``samples``."""
    total = DetectorTally()
    for sample in samples:
        if isinstance(detect, Detector):
            dets = detect.detect(frame_of(sample))
        else:
            dets = detect(sample)
        total.add(score_detections(dets, sample))
    return total


def format_comparison(tallies: dict[str, DetectorTally]) -> str:
    """A Markdown table: one row per figure, one column per detector."""
    names = list(tallies)
    lines = ["| figure | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    first = next(iter(tallies.values()))
    lines.append("| precision | " + " | ".join(f"{t.precision:.3f}" for t in tallies.values())
                 + " |")
    for c in CATEGORIES:
        n = first.categories[c].berries
        for fig in ("recall", "mask_iou"):
            cells = [f"{getattr(t.categories[c], fig):.3f}" for t in tallies.values()]
            lines.append(f"| {fig} {c} ({n} berries) | " + " | ".join(cells) + " |")
    lines.append("| frames | " + " | ".join(str(t.frames) for t in tallies.values()) + " |")
    return "\n".join(lines)
