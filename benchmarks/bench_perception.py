"""Benchmark: the perception pipeline on a simulated 1280x720 frame, per step.

    python benchmarks/bench_perception.py [--repeat N] [--seed S] [--cultivar C]

Steps: de-projection to the arm frame, HSI background filter, detection (HSI, clean-up,
components, splitting), then per target: localisation and the 36-block grid. Goal (issue
"Perception pipeline"): under 80 ms median for the whole pipeline. Baselines in the same
run: PCL's HSI formulas evaluated directly (instead of the exact lookup tables) on the same
frame, and the whole pipeline with the detector given that slow HSI.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from timing import median_ms

from harvester.config import Config
from harvester.perception.hsi import rgb_to_packed_hsi, rgb_to_packed_hsi_reference
from harvester.perception.pipeline import perceive
from sim_drivers.robot import SimRobot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--seed", type=int, default=7001)
    parser.add_argument("--cultivar", default="murano")
    args = parser.parse_args()
    config = Config()
    robot = SimRobot.from_seed(args.seed, args.cultivar, config)
    frame = robot.camera.capture()
    tf = robot.camera_to_arm
    targets = perceive(frame, tf, config)

    steps: list[dict[str, float]] = []
    totals = []
    for _ in range(args.repeat):
        t: dict[str, float] = {}
        start = time.perf_counter()
        perceive(frame, tf, config, timings=t)
        totals.append(time.perf_counter() - start)
        steps.append(t)
    print(
        f"frame: {args.cultivar} seed {args.seed}, {len(targets)} targets, "
        f"{int(np.count_nonzero(frame.depth))} valid depth pixels"
    )
    print()
    print("| step | median (ms) |")
    print("|---|---|")
    for name in ("deproject", "hsi", "detect", "targets"):
        print(f"| {name} | {statistics.median(s.get(name, 0.0) for s in steps) * 1e3:.1f} |")
    print(f"| **whole pipeline** | **{statistics.median(totals) * 1e3:.1f}** (goal < 80) |")
    print()
    fast = median_ms(lambda: rgb_to_packed_hsi(frame.rgb), args.repeat)
    slow = median_ms(lambda: rgb_to_packed_hsi_reference(frame.rgb), args.repeat)
    print("| HSI of the full frame | median (ms) |")
    print("|---|---|")
    print(f"| lookup tables (ours) | {fast:.1f} |")
    print(f"| PCL formulas evaluated directly (baseline) | {slow:.1f} |")


if __name__ == "__main__":
    main()
