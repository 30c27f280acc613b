"""Benchmark: travel below the plants between two targets, joint-interpolated (the default,
``states.align.approach``) against the straight-line path it replaced (down, across and up
in one blended plan), same run.

The travel crosses the bench from one berry (x = -0.30 m) to the next (x = +0.16 m) 20 mm
below the lower entry point and rises 20 mm to the next entry, as in murano seed 1: the
joint-interpolated way is a ruckig joint move to below the entry plus a straight rise (two
plans, a stop between); the straight way is one blended Cartesian plan through the same
corners. Figures: the time the arm takes (sum of the plans' durations) and the planning
time (median).

    python benchmarks/bench_travel.py
"""

from __future__ import annotations

import numpy as np
from table import Row
from timing import median_ms

from harvester.config import ArmConfig, MotionConfig
from harvester.motion.scara import ScaraKinematics
from harvester.motion.trajectory import TrajectoryPlanner

KIN = ScaraKinematics.from_config(ArmConfig())
PLANNER = TrajectoryPlanner.from_config(MotionConfig(), KIN)

#: Where the tool is after the descent from the last pick, below the next entry point at
#: the travel height, and the next entry point (arm frame, m).
START = np.array([-0.297, 0.409, 0.143])
BELOW = np.array([0.156, 0.409, 0.202])
ENTRY = np.array([0.156, 0.409, 0.222])

REPEATS = 50


def joint_way() -> float:
    move = PLANNER.plan_joint(KIN.ik(START), BELOW)
    rise = PLANNER.plan(np.array([BELOW, ENTRY]))
    return move.duration + rise.duration


def straight_way() -> float:
    return PLANNER.plan(np.array([START, START, BELOW, ENTRY])).duration


def rows(quick: bool = False) -> list[Row]:
    repeat = 10 if quick else REPEATS
    name = "travel across the bench (0.45 m)"
    base = "straight lines, blended (before)"
    return [
        Row(name, "arm time, joint-interpolated + rise", joint_way(), "s", straight_way(),
            base),
        Row(name, "planning time, joint-interpolated + rise", median_ms(joint_way, repeat),
            "ms", median_ms(straight_way, repeat), base),
    ]


def main() -> None:
    for r in rows():
        print(f"{r.measure}: {r.value:.3f} {r.unit} (baseline {r.baseline_value:.3f} {r.unit})")


if __name__ == "__main__":
    main()
