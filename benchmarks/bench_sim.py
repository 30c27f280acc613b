"""Simulator benchmark: camera frame time, physics real-time factor, memory.

Run: ``.venv/bin/python benchmarks/bench_sim.py`` (goals: frame < 100 ms at 1280x720,
physics >= 5x real time for a 30-object scene). Baselines in the same run: the bare
Open3D ray cast of all pixels over the same meshes, and raw ``mj_step`` without logging.
"""

from __future__ import annotations

import resource
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_drivers.robot import SimRobot
from sim_drivers.scene import generate_scene


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_camera(robot: SimRobot, n: int = 10) -> None:
    cam = robot.camera
    cam.capture()
    times = []
    for _ in range(n):
        t = time.perf_counter()
        cam.render()
        times.append(time.perf_counter() - t)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(cam._static_verts), o3d.core.Tensor(cam._static_tris))
    scene.add_triangles(o3d.core.Tensor(cam._dynamic_vertices().astype(np.float32)),
                        o3d.core.Tensor(cam._dyn_tris))
    rays = o3d.core.Tensor(cam._rays_np)
    scene.cast_rays(rays)
    t = time.perf_counter()
    scene.cast_rays(rays)
    bare = time.perf_counter() - t
    print(f"camera 1280x720 frame: median {1e3 * np.median(times):.1f} ms, "
          f"min {1e3 * min(times):.1f} ms (goal < 100 ms); baseline bare full-resolution "
          f"cast_rays {1e3 * bare:.1f} ms; {len(cam._dyn_tris) + len(cam._static_tris)} "
          "triangles")


def bench_physics(seconds: float = 4.0) -> None:
    for plants in (2, 3, 4):
        scene = generate_scene(0, "murano", plants=plants)
        if scene.object_count >= 30 or plants == 4:
            break
    robot = SimRobot.from_scene(scene)
    robot.ready()
    t = time.perf_counter()
    robot.advance(seconds)
    full = time.perf_counter() - t
    m, d = robot.world.model, robot.world.data
    n = round(seconds / m.opt.timestep)
    t = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    raw = time.perf_counter() - t
    print(f"physics, {scene.object_count} objects ({len(scene.berries)} berries/flowers, "
          f"{len(scene.leaves)} leaves), nv={m.nv}: real-time factor {seconds / full:.1f}x "
          f"with servos, gripper and contact logging (goal >= 5x); baseline raw mj_step "
          f"{seconds / raw:.1f}x")


def main() -> None:
    base = _rss_mib()
    t = time.perf_counter()
    robot = SimRobot.from_seed(0, "murano")
    print(f"build (scene, model, settle, camera meshes): {time.perf_counter() - t:.2f} s, "
          f"{robot.world.scene.object_count} objects")
    bench_camera(robot)
    bench_physics()
    print(f"memory: peak RSS {_rss_mib():.0f} MiB (after imports {base:.0f} MiB)")


if __name__ == "__main__":
    main()
