"""A tiny ray-cast scene for perception and state-machine tests: spheres in front of a
silver table, seen by a D435-like camera at the arm base."""

from __future__ import annotations

import numpy as np

from harvester.geometry import Transform
from harvester.hardware import CameraIntrinsics, RGBDFrame

K = CameraIntrinsics(1280, 720, 915.0, 915.0, 640.0, 360.0)
# Camera optical frame (x right, y down, z forward) to the arm frame (x right, y to the
# table, z up), camera at the arm base 0.30 m up, looking at the plants.
CAM_TO_ARM = Transform.from_rotation_translation(
    np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]), np.array([0.0, 0.0, 0.30])
)
RED, GREEN, SILVER, BLACK = (200, 30, 40), (60, 140, 50), (180, 180, 185), (20, 20, 22)


def render(spheres, table_y: float = 0.55, timestamp: float = 0.0) -> RGBDFrame:
    """Ray-cast spheres ``(centre_arm, radius, colour)`` in front of a silver table with a
    black irrigation tube."""
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    d_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    o = CAM_TO_ARM.translation
    d = CAM_TO_ARM.apply_vectors(d_cam)  # ray directions in the arm frame, unit depth
    t_best = (table_y - o[1]) / d[:, 1]
    colour = np.tile(np.array(SILVER, np.uint8), (len(d), 1))
    colour[np.abs(o[2] + t_best * d[:, 2] - 0.12) < 0.01] = BLACK  # irrigation tube
    a = np.einsum("ij,ij->i", d, d)
    for c, r, col in spheres:
        oc = o - np.asarray(c)
        b = d @ oc
        disc = b * b - a * (oc @ oc - r * r)
        hit = disc > 0
        t = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0.0))) / a, np.inf)
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        colour[closer] = col
    depth = t_best.reshape(K.height, K.width).astype(np.float32)  # unit-z rays: t is depth
    return RGBDFrame(colour.reshape(K.height, K.width, 3), depth, K, timestamp)
