"""``harvester sim show``: pictures of a generated scene for a person to look at."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import open3d as o3d

from harvester.config import CameraConfig, Config
from harvester.perception.overlay import attempt_picture
from harvester.perception.pipeline import perceive
from sim_drivers.camera import SimCamera
from sim_drivers.params import CameraMount, SimParams
from sim_drivers.robot import SimRobot

# a few anchor colours of a perceptual "turbo"-like map, near (blue) to far (red)
_ANCHORS = np.array([
    [48, 18, 59], [70, 107, 227], [40, 187, 236], [49, 242, 153],
    [162, 252, 60], [237, 208, 58], [251, 128, 34], [210, 49, 5], [122, 4, 3],
], dtype=float)


def colour_map_depth(depth: np.ndarray, near: float | None = None,
                     far: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 image of ``depth`` [m]: near blue to far red, black = no depth."""
    valid = depth > 0
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    lo = near if near is not None else float(np.percentile(depth[valid], 1))
    hi = far if far is not None else float(np.percentile(depth[valid], 99))
    s = np.clip((depth - lo) / max(hi - lo, 1e-6), 0.0, 1.0) * (len(_ANCHORS) - 1)
    i = np.minimum(s.astype(int), len(_ANCHORS) - 2)
    f = (s - i)[..., None]
    out = _ANCHORS[i] * (1 - f) + _ANCHORS[i + 1] * f
    out[~valid] = 0
    return out.astype(np.uint8)


def write_png(path: Path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 image as PNG."""
    if not o3d.io.write_image(str(path), o3d.geometry.Image(np.ascontiguousarray(image))):
        raise OSError(f"could not write {path}")
    return path


def target_overlay(robot: SimRobot, frame, config: Config | None = None) -> np.ndarray:
    """The camera image with the first target (the lowest ripe berry found: the one the
    controller tries first) and its occupied RoI blocks drawn over it, like the paper's
    Fig. 9(d); the image alone when no berry is found."""
    targets = perceive(frame, robot.camera_to_arm, config or Config())
    first = min(targets, key=lambda t: float(t.box.lo[2]), default=None)
    box = None if first is None else (first.box.lo, first.box.hi)
    return attempt_picture(frame.rgb, frame.intrinsics, robot.camera_to_arm, box,
                           None if first is None else first.occupancy,
                           max_width=frame.intrinsics.width)


def show(seed: int, cultivar: str, out: Path) -> list[Path]:
    """Write ``rgb.png``, ``depth.png`` (colour-mapped), ``overview.png`` (a wide view
    from further back and above) and ``overlay.png`` (:func:`target_overlay`) of the scene
    ``seed``/``cultivar`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    robot = SimRobot.from_seed(seed, cultivar)
    frame = robot.camera.capture()
    paths = [write_png(out / "rgb.png", frame.rgb),
             write_png(out / "depth.png", colour_map_depth(frame.depth))]
    wide = dataclasses.replace(robot.params, camera=CameraMount(position=(0.0, -0.55, 0.30),
                                                                pitch=math.radians(8.0)))
    cfg = CameraConfig(fx=640.0, fy=640.0)
    overview = SimCamera(robot.world, cfg, wide, seed=seed).render()
    paths.append(write_png(out / "overview.png", overview["rgb"]))
    paths.append(write_png(out / "overlay.png", target_overlay(robot, frame)))
    return paths


def show_row(seed: int, cultivar: str, out: Path, arms: int = 2) -> list[Path]:
    """The row of ``arms`` arms (:mod:`sim_drivers.row`) of scene ``seed``/``cultivar``:
    each arm's camera picture with its first target (``arm<k>-overlay.png``) and its
    depth (``arm<k>-depth.png``), and ``overview.png``, a wide view of the whole row
    from behind arm 0's base."""
    from sim_drivers.row import RowLayout, SimRow

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    layout = RowLayout(arms=arms)
    row = SimRow(seed, cultivar, layout, [Config()] * arms)
    paths = []
    for k, robot in enumerate(row.robots):
        frame = robot.camera.capture()
        paths.append(write_png(out / f"arm{k}-overlay.png", target_overlay(robot, frame)))
        paths.append(write_png(out / f"arm{k}-depth.png", colour_map_depth(frame.depth)))
    centre = (arms - 1) * layout.arm_spacing / 2
    wide = dataclasses.replace(row.params, camera=CameraMount(position=(centre, -0.75, 0.30),
                                                              pitch=math.radians(8.0)))
    cfg = CameraConfig(fx=480.0, fy=480.0)
    overview = SimCamera(row.robots[0].world, cfg, wide, seed=seed).render()
    paths.append(write_png(out / "overview.png", overview["rgb"]))
    return paths


__all__ = ["SimParams", "colour_map_depth", "show", "show_row", "target_overlay", "write_png"]
