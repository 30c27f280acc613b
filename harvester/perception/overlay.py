"""The target box and its occupied RoI blocks drawn over the camera image (paper Fig. 9(d)).

Pure functions of an RGB image: nothing is read or written. Boxes are given in the arm frame
and taken into the camera frame with the inverse of the camera-to-arm transform; every
edge is clipped to the part in front of the camera (``z >= NEAR``) before the pinhole
projection of :func:`harvester.perception.deproject.project`. An occupied block is filled
translucently and outlined in its layer's colour; free blocks are not drawn; the target's
box is outlined on top. A pixel ``(u, v)`` has its centre at integer coordinates (as in
:mod:`harvester.perception.deproject`); projected points are rounded to the nearest pixel.
"""

from __future__ import annotations

import cv2
import numpy as np

from harvester.geometry import Transform
from harvester.hardware import CameraIntrinsics
from harvester.perception.deproject import project
from harvester.perception.roi import block_bounds

#: RGB colour of the occupied blocks of layers 1 to 4 (those of ``harvester plot``).
LAYER_COLOURS: tuple[tuple[int, int, int], ...] = (
    (217, 95, 2), (117, 112, 179), (27, 158, 119), (102, 166, 30),
)
#: RGB colour of the target box's outline.
TARGET_COLOUR: tuple[int, int, int] = (227, 26, 28)
#: Camera-frame depth [m] in front of which segments are kept.
NEAR = 1e-3
#: Width [px] of the full view stored with an attempt (``AttemptImage.jpeg``).
PICTURE_WIDTH = 960

# The 8 corners of a box as bits (x, y, z) of their index, and its 12 edges.
_BITS = np.array([[(i >> a) & 1 for a in range(3)] for i in range(8)], dtype=float)
_BOX_EDGES = np.array([(i, i | 1 << a) for i in range(8) for a in range(3) if not i >> a & 1])
# Far beyond any image: keeps rounded coordinates inside int32 (cv2 clips the rest).
_FAR_PX = 1e7


def scaled_intrinsics(intrinsics: CameraIntrinsics, width: int, height: int) -> CameraIntrinsics:
    """The intrinsics of the same image resized to ``width`` x ``height`` pixels."""
    sx, sy = width / intrinsics.width, height / intrinsics.height
    return CameraIntrinsics(
        width=width, height=height, fx=intrinsics.fx * sx, fy=intrinsics.fy * sy,
        cx=(intrinsics.cx + 0.5) * sx - 0.5, cy=(intrinsics.cy + 0.5) * sy - 0.5,
    )


def downscale(
    rgb: np.ndarray, intrinsics: CameraIntrinsics, max_width: int
) -> tuple[np.ndarray, CameraIntrinsics]:
    """The image no wider than ``max_width`` (area-averaged) with its intrinsics; the same
    image and intrinsics when it is not wider."""
    h, w = rgb.shape[:2]
    if w <= max_width:
        return rgb, intrinsics
    size = (max_width, max(1, round(h * max_width / w)))
    small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    return small, scaled_intrinsics(intrinsics, *size)


def _corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    lo = np.asarray(lo, dtype=float)
    return lo + _BITS * (np.asarray(hi, dtype=float) - lo)


def _visible_segments(a: np.ndarray, b: np.ndarray, near: float) -> tuple[np.ndarray, ...]:
    """Segments ``a[i] -> b[i]`` (camera frame) cut to ``z >= near``: the kept ends."""
    keep = (a[:, 2] >= near) | (b[:, 2] >= near)
    a, b = a[keep].copy(), b[keep].copy()
    for p, q in ((a, b), (b, a)):
        behind = p[:, 2] < near
        t = (near - p[behind, 2]) / (q[behind, 2] - p[behind, 2])
        p[behind] += t[:, None] * (q[behind] - p[behind])
    return a, b


def _pixels(points: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    uv = np.clip(np.rint(project(points, intrinsics)), -_FAR_PX, _FAR_PX)
    return uv.astype(np.int32)


def _outline(
    image: np.ndarray, corners: np.ndarray, intrinsics: CameraIntrinsics,
    colour: tuple[int, int, int], thickness: int, near: float,
) -> None:
    a, b = _visible_segments(corners[_BOX_EDGES[:, 0]], corners[_BOX_EDGES[:, 1]], near)
    if len(a) == 0:
        return
    for p, q in zip(_pixels(a, intrinsics), _pixels(b, intrinsics), strict=True):
        cv2.line(image, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), colour, thickness)


def _fill(
    image: np.ndarray, hulls: list[np.ndarray], colour: tuple[int, int, int], alpha: float
) -> None:
    """Blend ``alpha`` of ``colour`` into ``image`` inside the polygons (each pixel once),
    working only on their bounding rectangle."""
    if not hulls:
        return
    x, y, w, h = cv2.boundingRect(np.concatenate(hulls))
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + w, image.shape[1]), min(y + h, image.shape[0])
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    for hull in hulls:
        cv2.fillConvexPoly(mask, hull - np.array([x0, y0], dtype=np.int32), 1)
    roi = image[y0:y1, x0:x1]
    inside = mask.astype(bool)
    blended = roi[inside] * (1.0 - alpha) + np.array(colour, dtype=float) * alpha
    roi[inside] = np.rint(blended).astype(np.uint8)


def draw_overlay(
    rgb: np.ndarray,
    intrinsics: CameraIntrinsics,
    camera_to_arm: Transform,
    lo: np.ndarray,
    hi: np.ndarray,
    occupancy: np.ndarray | None = None,
    *,
    thickness: int = 1,
    alpha: float = 0.3,
    near: float = NEAR,
) -> np.ndarray:
    """A new RGB image: ``rgb`` with the target box ``lo``/``hi`` (arm frame) outlined and
    its occupied blocks (``occupancy``, boolean ``(4, 3, 3)``, as in
    :func:`harvester.perception.roi.occupancy`) filled with ``alpha`` of their layer's
    colour and outlined. ``rgb`` is ``(H, W, 3)`` ``uint8`` of the size the intrinsics
    give; it is not changed."""
    image = np.asarray(rgb)
    if image.shape != (intrinsics.height, intrinsics.width, 3) or image.dtype != np.uint8:
        raise ValueError(
            f"image is {image.shape} {image.dtype}, expected "
            f"({intrinsics.height}, {intrinsics.width}, 3) uint8"
        )
    out = image.copy()
    to_camera = camera_to_arm.inverse().apply
    if occupancy is not None:
        occ = np.asarray(occupancy, dtype=bool).reshape(4, 3, 3)
        bounds = block_bounds(lo, hi)
        cells = np.argwhere(occ)
        corners = {tuple(i): to_camera(_corners(*b))
                   for i, b in zip(cells, bounds[occ], strict=True)}
        for layer in range(3, -1, -1):  # the bottom layer first, layer 1 over it
            hulls = [cv2.convexHull(_pixels(c, intrinsics)) for (lay, _, _), c in corners.items()
                     if lay == layer and np.all(c[:, 2] >= near)]  # wholly in front: its hull
            _fill(out, hulls, LAYER_COLOURS[layer], alpha)
        for (lay, _, _), c in corners.items():
            _outline(out, c, intrinsics, LAYER_COLOURS[lay], thickness, near)
    _outline(out, to_camera(_corners(lo, hi)), intrinsics, TARGET_COLOUR, thickness, near)
    return out


def attempt_picture(
    rgb: np.ndarray,
    intrinsics: CameraIntrinsics,
    camera_to_arm: Transform,
    box: tuple[np.ndarray, np.ndarray] | None,
    occupancy: np.ndarray | None,
    max_width: int = PICTURE_WIDTH,
) -> np.ndarray:
    """The picture of an attempt: the camera image no wider than ``max_width``, with the
    target ``box`` (``(lo, hi)``, or none: the image alone) and its occupied blocks drawn
    over it, lines about 2 px wide at 960 px."""
    small, k = downscale(np.asarray(rgb), intrinsics, max_width)
    if box is None:
        return small.copy() if small is rgb else small
    thickness = max(1, round(k.width / 480))
    return draw_overlay(small, k, camera_to_arm, box[0], box[1], occupancy, thickness=thickness)
