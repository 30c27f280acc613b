"""``harvester plan``: explore the separation planner without a robot."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from harvester.app.cli.options import add_config
from harvester.config import Config
from harvester.errors import UsageError
from harvester.perception.roi import block_index
from harvester.planning.render import render_plan
from harvester.planning.separation import plan_separation


@dataclass(frozen=True)
class PlanExample:
    """A named occupancy, layers 1 to 4, for ``harvester plan --paper-examples``."""

    title: str
    layers: tuple[frozenset[str], frozenset[str], frozenset[str], frozenset[str]]


def _layers(**by_layer: str) -> tuple[frozenset[str], ...]:
    return tuple(frozenset(filter(None, by_layer.get(f"l{i}", "").split(","))) for i in range(1, 5))


PAPER_EXAMPLES: tuple[PlanExample, ...] = (
    PlanExample(
        "Fig. 4(a): five free blocks in layer 4 -> single push towards the occupied group",
        _layers(l4="L_R,C_R,R_R"),  # type: ignore[arg-type]
    ),
    PlanExample(
        "Fig. 11(a): obstacles above the target -> drag to the front-right (+x, -y)",
        _layers(l1="C_C,L_C,L_F,C_F"),  # type: ignore[arg-type]
    ),
    PlanExample(
        "Fig. 11(b): only L_R and C_R free in layer 4 -> zig-zag from the left rear "
        "to the right front",
        _layers(l4="C_C,C_F,R_F,R_C,R_R,L_C,L_F"),  # type: ignore[arg-type]
    ),
)


def _parse_vector(text: str, n: int, what: str) -> np.ndarray:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n or not all(np.isfinite(values)):
        raise UsageError(f"{what}: expected {n} finite comma-separated numbers, got {text!r}")
    return np.array(values)


def parse_layer_option(text: str) -> tuple[int, frozenset[str]]:
    """``"4=L_C,C_C,R_F"`` -> ``(4, {"L_C", "C_C", "R_F"})``; ``"4="`` is an empty layer."""
    layer, sep, blocks = text.partition("=")
    if not sep or layer.strip() not in {"1", "2", "3", "4"}:
        raise UsageError(f"--layer: expected N=BLOCKS with N in 1..4, got {text!r}")
    names = frozenset(b.strip() for b in blocks.split(",") if b.strip())
    for name in names:
        try:
            block_index(name)
        except ValueError as exc:
            raise UsageError(f"--layer {text}: {exc}") from None
    return int(layer), names


def _plan_command(args: argparse.Namespace, config: Config) -> int:
    centre = _parse_vector(args.target, 3, "--target")
    size = _parse_vector(args.size, 3, "--size")
    if np.any(size <= 0):
        raise UsageError(f"--size: every dimension must be positive, got {args.size!r}")
    gripper = _parse_vector(args.gripper, 3, "--gripper") if args.gripper else None
    lo, hi = centre - size / 2.0, centre + size / 2.0

    if args.paper_examples:
        examples = list(PAPER_EXAMPLES)
    else:
        layers: list[frozenset[str]] = [frozenset()] * 4
        for text in args.layer or []:
            n, names = parse_layer_option(text)
            layers[n - 1] = names
        examples = [PlanExample("plan", tuple(layers))]  # type: ignore[arg-type]

    for k, example in enumerate(examples):
        plan = plan_separation(list(example.layers), lo, hi, config.separation, gripper)
        if k:
            print()
        print(render_plan(plan, list(example.layers), title=example.title))
    return 0


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plan",
        help="explore the separation planner without a robot",
        description="Plan the separation for a given block occupancy and print, per layer, "
        "the block grid (rear at the top), the chosen kind and direction, and the path.",
    )
    add_config(p)
    p.add_argument(
        "--layer",
        action="append",
        metavar="N=BLOCKS",
        help="occupied blocks of layer N (1 top .. 4 bottom), e.g. 4=L_C,C_C,R_F; repeatable",
    )
    p.add_argument(
        "--paper-examples", action="store_true", help="plan the paper's Fig. 4 and Fig. 11 cases"
    )
    p.add_argument(
        "--target", default="0.0,0.40,0.30", metavar="X,Y,Z", help="target centre, m (arm frame)"
    )
    p.add_argument(
        "--size", default="0.030,0.030,0.035", metavar="W,D,H", help="target box size, m"
    )
    p.add_argument(
        "--gripper", metavar="X,Y,Z", help="current gripper tool point, m (default: in front)"
    )
    p.set_defaults(func=_plan_command)
