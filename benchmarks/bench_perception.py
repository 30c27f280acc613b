"""Benchmark: the perception pipeline on a simulated 1280x720 frame, per step.

    python benchmarks/bench_perception.py [--repeat N] [--seed S] [--cultivar C]

Steps: de-projection to the arm frame, HSI background filter, detection (HSI, clean-up,
components, splitting), then per target: localisation and the 36-block grid. Goal (issue
"Perception pipeline"): under 80 ms median for the whole pipeline. Baselines in the same
run: PCL's HSI formulas evaluated directly (instead of the exact lookup tables) on the same
frame, and the whole pipeline with the detector given that slow HSI. ``rows()`` gives the
same figures to ``run_all.py`` (``make bench``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from table import Row
from timing import median_ms

import harvester.perception.pipeline as pipeline
from harvester.config import Config
from harvester.perception.hsi import rgb_to_packed_hsi, rgb_to_packed_hsi_reference
from harvester.perception.pipeline import perceive
from sim_drivers.robot import SimRobot

STEPS = ("deproject", "hsi", "detect", "targets")


@contextmanager
def _reference_hsi() -> Iterator[None]:
    """The pipeline computing its HSI channels with the direct formulas (the baseline)."""
    orig = pipeline.rgb_to_packed_hsi
    pipeline.rgb_to_packed_hsi = rgb_to_packed_hsi_reference
    try:
        yield
    finally:
        pipeline.rgb_to_packed_hsi = orig


def measure(repeat: int = 15, seed: int = 7001, cultivar: str = "murano") -> dict:
    """Median times (ms): per step, the whole pipeline (ours and with the reference HSI), and
    the HSI of the full frame (lookup tables and direct formulas)."""
    config = Config()
    robot = SimRobot.from_seed(seed, cultivar, config)
    frame = robot.camera.capture()
    tf = robot.camera_to_arm
    targets = perceive(frame, tf, config)

    steps: list[dict[str, float]] = []
    totals = []
    for _ in range(repeat):
        t: dict[str, float] = {}
        start = time.perf_counter()
        perceive(frame, tf, config, timings=t)
        totals.append(time.perf_counter() - start)
        steps.append(t)
    with _reference_hsi():
        slow_pipeline = median_ms(lambda: perceive(frame, tf, config), repeat)
    return {
        "targets": len(targets),
        "valid": int(np.count_nonzero(frame.depth)),
        "steps": {n: statistics.median(s.get(n, 0.0) for s in steps) * 1e3 for n in STEPS},
        "pipeline": statistics.median(totals) * 1e3,
        "pipeline_reference_hsi": slow_pipeline,
        "hsi": median_ms(lambda: rgb_to_packed_hsi(frame.rgb), repeat),
        "hsi_reference": median_ms(lambda: rgb_to_packed_hsi_reference(frame.rgb), repeat),
    }


def rows(quick: bool = False) -> list[Row]:
    m = measure(5 if quick else 15)
    name = "perception"
    return [
        Row(name, f"whole pipeline, 1280x720 frame ({m['targets']} targets)", m["pipeline"],
            "ms", m["pipeline_reference_hsi"], "same pipeline, HSI by PCL formulas",
            "< 80 ms"),
        Row(name, "HSI of the full frame (lookup tables)", m["hsi"], "ms", m["hsi_reference"],
            "PCL formulas evaluated directly"),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--seed", type=int, default=7001)
    parser.add_argument("--cultivar", default="murano")
    args = parser.parse_args()
    m = measure(args.repeat, args.seed, args.cultivar)
    print(
        f"frame: {args.cultivar} seed {args.seed}, {m['targets']} targets, "
        f"{m['valid']} valid depth pixels"
    )
    print()
    print("| step | median (ms) |")
    print("|---|---|")
    for name in STEPS:
        print(f"| {name} | {m['steps'][name]:.1f} |")
    print(f"| **whole pipeline** | **{m['pipeline']:.1f}** (goal < 80) |")
    print(f"| whole pipeline, HSI by the PCL formulas (baseline) "
          f"| {m['pipeline_reference_hsi']:.1f} |")
    print()
    print("| HSI of the full frame | median (ms) |")
    print("|---|---|")
    print(f"| lookup tables (ours) | {m['hsi']:.1f} |")
    print(f"| PCL formulas evaluated directly (baseline) | {m['hsi_reference']:.1f} |")


if __name__ == "__main__":
    main()
