"""Simulator benchmark: camera frame time, physics real-time factor, memory.

Run: ``.venv/bin/python benchmarks/bench_sim.py [repeats]`` (goals: frame < 100 ms at
1280x720, physics >= 5x real time for a 30-object scene). Every figure is printed beside a
baseline measured in the same run, so a loaded machine shows in both:

* camera: ``SimCamera.render()`` after the physics moved on by one frame latency (so no
  pose is unchanged), against the straightforward algorithm it must equal
  (``_render_reference``: every block cast against the whole scene) and a bare
  full-resolution Open3D ``cast_rays`` over the same meshes;
* physics: ``SimRobot.advance`` (servos, fingers, gripper placement, contact logging) of
  an idle robot and of a harvest-like motion with gripper contacts (rise under a berry,
  close, cut, open, withdraw), against the time the same run spent inside ``mj_step``
  (the raw physics, nothing else).

Medians over ``repeats`` runs (default 3); the spread is printed as min-max. ``rows()``
gives the medians beside their baselines to ``run_all.py`` (``make bench``).
"""

from __future__ import annotations

import gc
import math
import resource
import statistics
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from table import Row

from sim_drivers.robot import SimRobot
from sim_drivers.scene import generate_scene


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _spread(xs: list[float], scale: float = 1.0, unit: str = "") -> str:
    return (f"median {scale * float(np.median(xs)):.1f}{unit} "
            f"[{scale * min(xs):.1f}-{scale * max(xs):.1f}]")


def bench_camera(robot: SimRobot, n: int = 10) -> dict:
    """Seconds per frame: ``fast`` (render), ``ref`` (reference algorithm), ``bare``
    (full-resolution cast_rays); and the scene's triangle count."""
    cam = robot.camera
    cam.capture()
    fast, ref = [], []
    for _ in range(n):
        robot.advance(robot.params.camera_latency)
        t = time.perf_counter()
        cam.render()
        fast.append(time.perf_counter() - t)
        t = time.perf_counter()
        cam._render_reference()
        ref.append(time.perf_counter() - t)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(cam._static_verts), o3d.core.Tensor(cam._static_tris))
    scene.add_triangles(o3d.core.Tensor(cam._dynamic_vertices().astype(np.float32)),
                        o3d.core.Tensor(cam._dyn_tris))
    rays = o3d.core.Tensor(cam._rays_np)
    scene.cast_rays(rays)
    bare = []
    for _ in range(3):
        t = time.perf_counter()
        scene.cast_rays(rays)
        bare.append(time.perf_counter() - t)
    return {"fast": fast, "ref": ref, "bare": bare,
            "triangles": len(cam._dyn_tris) + len(cam._static_tris)}


def print_camera(c: dict) -> None:
    print(f"camera 1280x720 frame: {_spread(c['fast'], 1e3, ' ms')} (goal < 100 ms); "
          f"baselines: reference algorithm {_spread(c['ref'], 1e3, ' ms')}, bare "
          f"full-resolution cast_rays {_spread(c['bare'], 1e3, ' ms')}; "
          f"{c['triangles']} triangles")


def _thirty_object_scene():
    """The first seed whose 3-plant murano scene has 28-32 objects (berries, flowers and
    leaves)."""
    for seed in range(50):
        scene = generate_scene(seed, "murano", plants=3)
        if 28 <= scene.object_count <= 32:
            return scene
    raise RuntimeError("no 30-object scene")


class _StepClock:
    """Wall time spent inside ``mujoco.mj_step`` (patched for the measurement)."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self._orig = mujoco.mj_step

    def __enter__(self) -> _StepClock:
        orig = self._orig

        def timed(m, d, nstep=1):
            t = time.perf_counter()
            orig(m, d, nstep)
            self.seconds += time.perf_counter() - t

        mujoco.mj_step = timed
        return self

    def __exit__(self, *exc) -> None:
        mujoco.mj_step = self._orig


def _harvest_motion(robot: SimRobot) -> None:
    """Rise under the ripe berry with the most room, swallow it, close, cut, open and
    withdraw (streamed at the control rate), like one harvest attempt."""
    w = robot.world
    pos = w.berry_positions()
    target = max(w.scene.ripe_berries, key=lambda b: min(
        np.linalg.norm(pos[b.id] - p) for i, p in pos.items() if i != b.id)).id
    top = w.berry_position(target) + np.array([0.0, 0.0, 0.038])
    below = top - np.array([0.0, 0.0, 0.12])
    _move_joints(robot, _ik(robot, below), 1.5)
    _move_line(robot, below, top, 0.08)
    robot.advance(0.3)
    robot.gripper.close()
    robot.advance(0.6)
    robot.gripper.cut()
    robot.advance(0.6)
    robot.gripper.open()
    robot.advance(0.4)
    _move_line(robot, top, below, 0.08)


def _ik(robot: SimRobot, p: np.ndarray) -> np.ndarray:
    l1, l2 = robot.config.arm.l1, robot.config.arm.l2
    x, y, z = (float(v) for v in p)
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    q2 = math.acos(max(-1.0, min(1.0, c2)))
    q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return np.array([q1, q2, z])


def _move_joints(robot: SimRobot, target: np.ndarray, duration: float) -> None:
    start = robot.arm.q_cmd.copy()
    dt = robot.arm.period
    n = max(1, math.ceil(duration / dt))
    for k in range(1, n + 1):
        s = 0.5 - 0.5 * math.cos(math.pi * k / n)
        ds = 0.5 * math.pi / n * math.sin(math.pi * k / n) / dt
        robot.arm.send_setpoint(start + s * (target - start), ds * (target - start),
                                np.zeros(3))


def _move_line(robot: SimRobot, p0: np.ndarray, p1: np.ndarray, speed: float) -> None:
    dt = robot.arm.period
    n = max(1, math.ceil(float(np.linalg.norm(p1 - p0)) / speed / dt))
    prev = robot.arm.q_cmd.copy()
    for k in range(1, n + 1):
        s = 0.5 - 0.5 * math.cos(math.pi * k / n)
        q = _ik(robot, p0 + s * (p1 - p0))
        robot.arm.send_setpoint(q, (q - prev) / dt, np.zeros(3))
        prev = q


def bench_physics(repeats: int, seconds: float = 4.0) -> dict:
    """Real-time factors per repeat: ``idle`` and ``work`` (harvest motion) with everything,
    ``*_raw`` counting only the time in ``mj_step``; and the scene's description."""
    scene = _thirty_object_scene()
    idle, idle_raw, work, work_raw, hits = [], [], [], [], 0
    for _ in range(repeats):
        gc.collect()  # the previous robot (its callbacks form reference cycles)
        robot = SimRobot.from_scene(scene)
        robot.ready()
        with _StepClock() as clock:
            t = time.perf_counter()
            robot.advance(seconds)
            full = time.perf_counter() - t
        idle.append(seconds / full)
        idle_raw.append(seconds / clock.seconds)
        t0 = robot.time
        with _StepClock() as clock:
            t = time.perf_counter()
            _harvest_motion(robot)
            full = time.perf_counter() - t
        work.append((robot.time - t0) / full)
        work_raw.append((robot.time - t0) / clock.seconds)
        hits = len(robot.truth.hits())
    m = robot.world.model
    return {"idle": idle, "idle_raw": idle_raw, "work": work, "work_raw": work_raw,
            "hits": hits, "seconds": seconds, "motion_s": robot.time - t0,
            "objects": scene.object_count, "berries": len(scene.berries),
            "leaves": len(scene.leaves), "nv": m.nv}


def print_physics(p: dict) -> None:
    print(f"physics, {p['objects']} objects ({p['berries']} berries/flowers, "
          f"{p['leaves']} leaves), nv={p['nv']}, real-time factor (goal >= 5x) with "
          f"servos, gripper and contact logging:")
    print(f"  idle {p['seconds']:.0f} s: {_spread(p['idle'], unit='x')}; baseline time in "
          f"mj_step {_spread(p['idle_raw'], unit='x')}")
    print(f"  harvest motion ({p['motion_s']:.1f} s, gripper contacts on {p['hits']} berries): "
          f"{_spread(p['work'], unit='x')}; baseline time in mj_step "
          f"{_spread(p['work_raw'], unit='x')}")


def measure(repeats: int = 3, echo: bool = False) -> dict:
    """Build time, camera and physics figures, and peak RSS (MiB) after imports, after the
    camera benchmark and at the end (``echo``: print each part as it is measured)."""
    out: dict = {"rss_imports": _rss_mib()}
    t = time.perf_counter()
    robot = SimRobot.from_seed(0, "murano")
    out["build_s"] = time.perf_counter() - t
    out["build_objects"] = robot.world.scene.object_count
    if echo:
        print(f"build (scene, model, settle, camera meshes and bench frame): "
              f"{out['build_s']:.2f} s, {out['build_objects']} objects")
    out["camera"] = bench_camera(robot, n=10 * repeats)
    out["rss_camera"] = _rss_mib()
    if echo:
        print_camera(out["camera"])
        print(f"memory after the camera benchmark: peak RSS {out['rss_camera']:.0f} MiB")
    del robot
    out["physics"] = bench_physics(repeats)
    out["rss_end"] = _rss_mib()
    if echo:
        print_physics(out["physics"])
        print(f"memory: peak RSS {out['rss_end']:.0f} MiB (after imports "
              f"{out['rss_imports']:.0f} MiB)")
    return out


def rows(quick: bool = False) -> list[Row]:
    m = measure(1 if quick else 3)
    c, p = m["camera"], m["physics"]
    med = statistics.median
    cam = "simulator, camera"
    phys = f"simulator, physics ({p['objects']} objects)"
    raw = "time inside mj_step only"
    return [
        Row(cam, "1280x720 RGB-D frame (render)", 1e3 * med(c["fast"]), "ms",
            1e3 * med(c["ref"]), "reference renderer", "< 100 ms"),
        Row(cam, "1280x720 RGB-D frame (render)", 1e3 * med(c["fast"]), "ms",
            1e3 * med(c["bare"]), "bare full-resolution cast_rays", "< 100 ms"),
        Row(phys, f"real-time factor, idle {p['seconds']:.0f} s", med(p["idle"]), "x",
            med(p["idle_raw"]), raw, ">= 5x", better="higher"),
        Row(phys, f"real-time factor, harvest motion {p['motion_s']:.1f} s", med(p["work"]),
            "x", med(p["work_raw"]), raw, ">= 5x", better="higher"),
        Row("simulator, memory", "peak RSS of the benchmark process", m["rss_end"], "MiB",
            m["rss_imports"], "after imports", better=""),
    ]


def main() -> None:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    measure(repeats, echo=True)


if __name__ == "__main__":
    main()
