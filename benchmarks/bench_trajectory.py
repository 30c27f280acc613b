"""Benchmark: straight-line Cartesian trajectories vs a naive joint-space baseline.

Run as ``python benchmarks/bench_trajectory.py`` from the repository root. It builds a full
pick path (approach from below, 7-point bottom zig-zag push, upward zig-zag through two
layers, drag and push-back, retreat; about 40 waypoints) around a target at
(0.05, 0.40, 0.30) m in the arm frame, and prints a Markdown table with, for every planner:
the median planning time, the trajectory duration, the worst deviation from the straight
waypoint polyline, the worst waypoint miss and the peak limit usage (sampled at 1 kHz).

Baseline: joint-space ruckig, rest-to-rest at every waypoint, with the same joint limits
(the Cartesian limits cannot be imposed in joint space; its Cartesian usage is reported).
``rows()`` gives the planning time, duration and path deviation of each planner beside the
baseline's to ``run_all.py`` (``make bench``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import ruckig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from table import Row
from timing import median_ms

from harvester.config import ArmConfig, MotionConfig
from harvester.motion.scara import ScaraKinematics
from harvester.motion.trajectory import (
    MotionLimits,
    TrajectoryPlanner,
    point_segment_distance,
)

TARGET = np.array([0.05, 0.40, 0.30])
REPEATS = 30


def pick_path(target: np.ndarray = TARGET) -> np.ndarray:
    """A realistic ~40-waypoint pick path around ``target`` (arm frame, m)."""
    c = np.asarray(target, dtype=float)
    pts: list[np.ndarray] = []
    z4 = c[2] - 0.05  # bottom-push plane (layer 4)
    d = np.array([0.05, -0.02])
    d = 0.05 * d / np.linalg.norm(d)  # push direction D (free side -> axis), |D| = r
    perp = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    entry = c[:2] - d
    # approach from below: from a park point at the retreat level 100 mm to the left, move
    # under the entry point, then rise straight; long moves come densified into collinear
    # pieces (as an alignment planner may emit them)
    low = z4 - 0.15
    park = entry - np.array([0.10, 0.0])
    for f in (0.0, 0.25, 0.5, 0.75):
        xy = park + f * (entry - park)
        pts.append(np.array([xy[0], xy[1], low]))
    for dz in (0.15, 0.12, 0.09, 0.06, 0.03, 0.0):
        pts.append(np.array([entry[0], entry[1], z4 - dz]))
    # 7-point horizontal zig-zag from c - D to c, amplitude 30 mm
    n_hp = 7
    for i in range(1, n_hp + 1):
        f = i / (n_hp + 1)
        sign = 1.0 if i % 2 else -1.0
        xy = entry + d * f + sign * 0.030 * perp
        pts.append(np.array([xy[0], xy[1], z4]))
    pts.append(np.array([c[0], c[1], z4]))
    # upward zig-zag, two layers of 15 mm, 5 vertices each, amplitude 5 mm
    du = np.array([0.005, 0.0])
    z = z4 + 0.02  # bottom of layer 3
    pts.append(np.array([c[0], c[1], z]))
    for _layer in range(2):
        for i in range(1, 6):
            sign = 1.0 if i % 2 else -1.0
            xy = c[:2] + sign * du
            pts.append(np.array([xy[0], xy[1], z + 0.015 * i / 6]))
        z += 0.015
        pts.append(np.array([c[0], c[1], z]))
    # drag 50 mm to the front-right while rising 10 mm, push back rising 10 mm
    drag = 0.05 * np.array([1.0, -1.0]) / np.sqrt(2.0)
    pts.append(np.array([c[0] + drag[0], c[1] + drag[1], z + 0.010]))
    pts.append(np.array([c[0], c[1], z + 0.020]))
    # retreat straight down 150 mm (densified)
    top = z + 0.020
    for dz in (0.03, 0.06, 0.09, 0.12, 0.15):
        pts.append(np.array([c[0], c[1], top - dz]))
    # and back to the park point to deliver the berry
    bottom = pts[-1]
    for f in (0.5, 1.0):
        xy = c[:2] + f * (park - c[:2])
        pts.append(np.array([xy[0], xy[1], bottom[2]]))
    return np.array(pts)


# --------------------------------------------------------------------------------------
# Naive baseline: joint-space ruckig, rest-to-rest at every waypoint
# --------------------------------------------------------------------------------------


def plan_baseline(
    waypoints: np.ndarray, kin: ScaraKinematics, limits: MotionLimits
) -> list[tuple[float, ruckig.Trajectory]]:
    """One 3-DOF rest-to-rest ruckig trajectory per segment, each with its start time."""
    q = kin.ik_many(waypoints)
    otg = ruckig.Ruckig(3)
    out: list[tuple[float, ruckig.Trajectory]] = []
    t0 = 0.0
    for k in range(len(q) - 1):
        inp = ruckig.InputParameter(3)
        inp.current_position = q[k].tolist()
        inp.target_position = q[k + 1].tolist()
        inp.max_velocity = limits.joint_velocity.tolist()
        inp.max_acceleration = limits.joint_acceleration.tolist()
        inp.max_jerk = limits.joint_jerk.tolist()
        traj = ruckig.Trajectory(3)
        result = otg.calculate(inp, traj)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise RuntimeError(f"baseline segment {k}: {result}")
        out.append((t0, traj))
        t0 += traj.duration
    return out


def evaluate_baseline(
    segments: list[tuple[float, ruckig.Trajectory]],
    waypoints: np.ndarray,
    kin: ScaraKinematics,
    limits: MotionLimits,
    rate_hz: float = 1000.0,
) -> dict[str, float]:
    dt = 1.0 / rate_hz
    dev = 0.0
    qs, qds, qdds, seg_ids = [], [], [], []
    for k, (_t0, traj) in enumerate(segments):
        for t in np.arange(0.0, traj.duration, dt):
            p, v, a = traj.at_time(float(t))
            qs.append(p)
            qds.append(v)
            qdds.append(a)
            seg_ids.append(k)
    q = np.array(qs)
    qd = np.array(qds)
    qdd = np.array(qdds)
    seg = np.array(seg_ids)
    pts = kin.fk_many(q)
    dev = float(np.max(point_segment_distance(pts, waypoints[seg], waypoints[seg + 1])))
    jerk = np.diff(qdd, axis=0) / dt
    same = seg[1:] == seg[:-1]
    cart_v = np.diff(pts, axis=0) / dt
    return {
        "duration": sum(tr.duration for _, tr in segments),
        "deviation": dev,
        "waypoint": 0.0,
        "joint": float(
            max(
                np.max(np.abs(qd) / limits.joint_velocity),
                np.max(np.abs(qdd) / limits.joint_acceleration),
                np.max(np.abs(jerk[same]) / limits.joint_jerk),
            )
        ),
        "cart_v": float(np.max(np.linalg.norm(cart_v[same], axis=1)) / limits.cartesian_velocity),
    }


# --------------------------------------------------------------------------------------


def corners_only(path: np.ndarray) -> np.ndarray:
    """``path`` without the waypoints that lie on a straight line between their neighbours."""
    keep = [0]
    for i in range(1, len(path) - 1):
        a = path[i] - path[keep[-1]]
        b = path[i + 1] - path[i]
        if np.linalg.norm(np.cross(a, b)) > 1e-12 * np.linalg.norm(a) * np.linalg.norm(b):
            keep.append(i)
    keep.append(len(path) - 1)
    return path[keep]


def bench_ours(path: np.ndarray, kin: ScaraKinematics, motion: MotionConfig, tol: float,
               repeats: int = REPEATS):
    planner = TrajectoryPlanner(kin, MotionLimits.from_config(motion), blend_tolerance=tol,
                                limit_margin=motion.limit_margin)
    ms = median_ms(lambda: planner.plan(path), repeats)
    traj = planner.plan(path)
    chk = traj.check(1000.0)
    joint = max(
        chk.joint_velocity_usage.max(),
        chk.joint_acceleration_usage.max(),
        chk.joint_jerk_usage.max(),
    )
    return (ms, traj.duration, chk.max_path_deviation, chk.max_waypoint_error, joint,
            chk.cartesian_velocity_usage)


OURS = (("ours, stop at corners", 0.0), ("ours, blend 1 mm (default)", 0.001))
BASELINE = "baseline: joint-space ruckig, rest-to-rest"


def measure(repeats: int = REPEATS) -> list[tuple]:
    """Per path and planner: (path label, planner, planning time [ms], duration [s], worst
    path deviation [m], worst waypoint miss [m], peak joint limit usage, peak tool speed /
    limit)."""
    kin = ScaraKinematics.from_config(ArmConfig())
    motion = MotionConfig()
    limits = MotionLimits.from_config(motion)
    full = pick_path()
    paths = (("full pick path", full), ("same, collinear waypoints removed", corners_only(full)))
    rows = []
    for name, path in paths:
        label = f"{name} ({len(path)} wp)"
        for planner, tol in OURS:
            rows.append((label, planner, *bench_ours(path, kin, motion, tol, repeats)))
        ms = median_ms(lambda path=path: plan_baseline(path, kin, limits), repeats)
        base = evaluate_baseline(plan_baseline(path, kin, limits), path, kin, limits)
        rows.append((label, BASELINE, ms, base["duration"],
                     base["deviation"], base["waypoint"], base["joint"], base["cart_v"]))
    return rows


def rows(quick: bool = False) -> list[Row]:
    measured = measure(10 if quick else REPEATS)
    base = {label: r for label, planner, *r in measured if planner == BASELINE}
    out = []
    for label, planner, ms, dur, dev, *_ in measured:
        if planner == BASELINE:
            continue
        b_ms, b_dur, b_dev, *_ = base[label]
        name = f"trajectory, {label}"
        how = planner.removeprefix("ours, ")
        base_label = BASELINE.removeprefix("baseline: ")
        out += [
            Row(name, f"planning time ({how})", ms, "ms", b_ms, base_label),
            Row(name, f"trajectory duration ({how})", dur, "s", b_dur, base_label),
            # in micrometres, as printed by main(): below that it is rounding noise
            Row(name, f"worst path deviation ({how})", round(1e3 * dev, 3), "mm",
                round(1e3 * b_dev, 3), base_label),
        ]
    return out


def main() -> None:
    rows = measure()
    print(f"Target {TARGET.tolist()} m (arm frame), default ArmConfig/MotionConfig limits, "
          f"median of {REPEATS} plans, checks sampled at 1 kHz.\n")
    print("| path | planner | planning time [ms] | duration [s] | worst path deviation [mm] "
          "| worst waypoint miss [mm] | peak joint limit usage | peak tool speed / limit |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for label, planner, ms, dur, dev, wp, joint, cv in rows:
        print(f"| {label} | {planner} | {ms:.2f} | {dur:.3f} | {1e3 * dev:.3f} | {1e3 * wp:.3f} "
              f"| {100 * joint:.1f} % | {100 * cv:.1f} % |")


if __name__ == "__main__":
    main()
