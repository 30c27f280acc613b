"""Benchmark: the learned detector against the colour detector on a 1280x720 frame.

    python benchmarks/bench_detector.py [--repeat N] [--seed S] [--cultivar C] [--threads T]

Both detectors see the same simulated frame (a held-out seed). The learned detector's
figure is the whole ``detect()``: downscaling the frame to the network's input scale
(recorded in the weights, 0.25: 320x180), the network on the CPU, decoding the instances
and upsampling their masks to the full frame. Goal (issue "Learned detector"): under 150 ms
on this machine's CPU. The baseline in the same run is the colour detector's ``detect()``
(HSI, clean-up, components, splitting). ``rows()`` gives the figures to ``run_all.py``.
"""

from __future__ import annotations

import argparse

import torch
from table import Row
from timing import median_ms

from harvester.config import Config
from harvester.perception.detector import ColourDetector
from harvester.perception.learned import LearnedDetector
from sim_drivers.robot import SimRobot


def measure(repeat: int = 15, seed: int = 9001, cultivar: str = "murano") -> dict:
    frame = SimRobot.from_seed(seed, cultivar, Config()).camera.capture()
    learned = LearnedDetector(device="cpu")
    colour = ColourDetector()
    h, w = frame.rgb.shape[:2]
    return {
        "learned": median_ms(lambda: learned.detect(frame), repeat),
        "colour": median_ms(lambda: colour.detect(frame), repeat),
        "n_learned": len(learned.detect(frame)),
        "n_colour": len(colour.detect(frame)),
        "frame": f"{w}x{h}",
        "input": f"{round(w * learned.meta.scale)}x{round(h * learned.meta.scale)}",
        "threads": torch.get_num_threads(),
    }


def rows(quick: bool = False) -> list[Row]:
    m = measure(5 if quick else 15)
    return [
        Row("detector", f"learned detect(), {m['frame']} frame at {m['input']} input, CPU "
            f"({m['threads']} threads)", m["learned"], "ms", m["colour"],
            "colour detector detect()", "< 150 ms"),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--seed", type=int, default=9001)
    parser.add_argument("--cultivar", default="murano")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    m = measure(args.repeat, args.seed, args.cultivar)
    print(f"frame: {args.cultivar} seed {args.seed}, {m['frame']}; network input {m['input']}; "
          f"{m['threads']} torch threads")
    print()
    print("| detector | median detect() (ms) | detections |")
    print("|---|---|---|")
    print(f"| learned (goal < 150 ms) | {m['learned']:.1f} | {m['n_learned']} |")
    print(f"| colour (baseline) | {m['colour']:.1f} | {m['n_colour']} |")


if __name__ == "__main__":
    main()
