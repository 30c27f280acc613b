"""The ``harvester`` command line.

Every error a user can act on (a bad configuration file, a malformed argument) is printed
as one line on stderr with exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from harvester.config import Config, ConfigError, config_to_toml, load_config
from harvester.perception.roi import block_index
from harvester.planning.render import render_plan
from harvester.planning.separation import plan_separation

EXIT_USAGE = 2


class UsageError(ValueError):
    """A bad command-line value; printed as one line, exit status 2."""


# --------------------------------------------------------------------------------------
# harvester plan
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# harvester config
# --------------------------------------------------------------------------------------


def _config_show(args: argparse.Namespace, config: Config) -> int:
    source = args.config or "built-in defaults"
    print(f"# effective configuration ({source})")
    print(config_to_toml(config), end="")
    return 0


def _run(args: argparse.Namespace, config: Config) -> int:
    import json

    from harvester.app.compose import format_summary, run_harvest
    from harvester.logs import configure_logging

    configure_logging(config.logging.format, config.logging.level, sys.stderr)
    options = {"seed": args.seed, "cultivar": args.cultivar}
    if args.port:  # the serial backend's port (overrides serial.arm_port)
        options["port"] = args.port
    if args.scenario:
        from sim_drivers.scenarios import SCENARIOS

        if args.scenario not in SCENARIOS:
            raise UsageError(
                f"--scenario: unknown scenario {args.scenario!r} "
                f"(known: {', '.join(sorted(SCENARIOS))})"
            )
        options["scenario"] = args.scenario

    def progress(state: str, ctx) -> None:
        attempt = None if ctx.attempt is None else ctx.attempt.record_id
        print(
            f"[{ctx.devices.clock():7.2f} s] {state}"
            + (f" (attempt {attempt})" if attempt else ""),
            file=sys.stderr,
            flush=True,
        )

    summary = run_harvest(
        config,
        backend=args.backend,
        policy=args.policy,
        db=args.db,
        options=options,
        on_enter=progress,
    )
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print(format_summary(summary))
    return 0 if summary["final_state"] == "done" else 1


def _sim_show(args: argparse.Namespace, config: Config) -> int:
    from pathlib import Path

    from sim_drivers.show import show

    for path in show(args.seed, args.cultivar, Path(args.out)):
        print(path)
    return 0


def _sim_accuracy(args: argparse.Namespace, config: Config) -> int:
    from harvester.app.evaluation.perception import PERCEPTION_SEEDS, evaluate, format_reports

    seeds = PERCEPTION_SEEDS[: args.frames]
    reports = [evaluate(c, seeds, config) for c in args.cultivar]
    print(f"perception accuracy on simulated frames, seeds {seeds[0]}..{seeds[-1]}")
    print(format_reports(reports))
    return 0 if all(all(r.passes().values()) for r in reports) else 1


def _sim_firmware(args: argparse.Namespace, config: Config) -> int:
    from sim_drivers import firmware

    argv = ["--seed", str(args.seed), "--cultivar", args.cultivar] + (
        ["--ideal"] if args.ideal else []
    )
    return int(firmware.main(argv) or 0)


def _evaluate(args: argparse.Namespace, config: Config) -> int:
    import json
    from pathlib import Path

    from harvester.app.evaluation.harvest import (
        aggregate,
        default_workers,
        draw_comparison,
        format_comparison,
        run_evaluation,
        to_json,
    )

    if args.scenes < 1:
        raise UsageError(f"--scenes: expected at least 1, got {args.scenes}")
    policies = args.policy or ["paper", "none"]
    seeds = list(range(args.first_seed, args.first_seed + args.scenes))
    workers = args.workers or default_workers()
    print(
        f"evaluating {', '.join(policies)} on {len(seeds)} {args.cultivar} scenes "
        f"with {workers} workers ...",
        file=sys.stderr, flush=True,
    )
    def progress(job, attempts) -> None:
        picked = sum(a.success for a in attempts)
        print(f"  {job.policy} seed {job.seed}: {picked}/{len(attempts)} picked",
              file=sys.stderr, flush=True)

    attempts = run_evaluation(args.cultivar, seeds, policies, config, workers, progress)
    figures = {p: aggregate(a) for p, a in attempts.items()}
    print(format_comparison(args.cultivar, seeds, figures))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        path = out / "results.json"
        path.write_text(json.dumps(to_json(args.cultivar, seeds, config, attempts), indent=1))
        chart = draw_comparison(args.cultivar, figures, out / "comparison.png")
        print(f"results: {path}, chart: {chart}", file=sys.stderr)
    return 0


def _diagram(args: argparse.Namespace, config: Config) -> int:
    from states.machine import mermaid  # the application layer may use the states package

    print(mermaid())
    return 0


def _operations(sub: argparse._SubParsersAction) -> None:
    """``daemon``, ``control``, ``debug``, ``report`` and ``plot``: each module adds its own
    subcommands (harvester/daemon.py, debug.py, report.py, plot.py)."""
    from harvester.app import debug, plot, report
    from harvester.app.cli import calibrate, detector
    from harvester.app.daemon import service

    for module in (service, debug, report, plot, calibrate, detector):
        module.add_subcommands(sub)


# --------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="harvester", description="Strawberry-harvesting robot controller."
    )
    parser.add_argument("--config", metavar="FILE", help="TOML file merged over the defaults")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p_config = sub.add_parser("config", help="inspect the configuration")
    config_sub = p_config.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    p_show = config_sub.add_parser("show", help="print the effective configuration as TOML")
    p_show.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS)
    p_show.set_defaults(func=_config_show)

    p_plan = sub.add_parser(
        "plan",
        help="explore the separation planner without a robot",
        description="Plan the separation for a given block occupancy and print, per layer, "
        "the block grid (rear at the top), the chosen kind and direction, and the path.",
    )
    p_plan.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS)
    p_plan.add_argument(
        "--layer",
        action="append",
        metavar="N=BLOCKS",
        help="occupied blocks of layer N (1 top .. 4 bottom), e.g. 4=L_C,C_C,R_F; repeatable",
    )
    p_plan.add_argument(
        "--paper-examples", action="store_true", help="plan the paper's Fig. 4 and Fig. 11 cases"
    )
    p_plan.add_argument(
        "--target", default="0.0,0.40,0.30", metavar="X,Y,Z", help="target centre, m (arm frame)"
    )
    p_plan.add_argument(
        "--size", default="0.030,0.030,0.035", metavar="W,D,H", help="target box size, m"
    )
    p_plan.add_argument(
        "--gripper", metavar="X,Y,Z", help="current gripper tool point, m (default: in front)"
    )
    p_plan.set_defaults(func=_plan_command)

    p_run = sub.add_parser("run", help="harvest one plant section and print a summary")
    p_run.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS)
    p_run.add_argument("--backend", help="hardware backend (default: backend.name, 'sim')")
    p_run.add_argument("--cultivar", default="murano", help="simulated cultivar profile")
    p_run.add_argument("--seed", type=int, default=1, help="simulated scene seed")
    p_run.add_argument(
        "--scenario", help="a hand-built simulated scene instead (see sim_drivers/scenarios.py)"
    )
    p_run.add_argument("--policy", default="paper", choices=("paper", "none"))
    p_run.add_argument("--db", default="harvest.db", help="attempt database (SQLite)")
    p_run.add_argument(
        "--port",
        metavar="PATH",
        help="serial backend: the arm's (and gripper's) device path or pyserial URL "
        "(overrides serial.arm_port)",
    )
    p_run.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p_run.set_defaults(func=_run)

    p_sim = sub.add_parser("sim", help="the simulated robot")
    sim_sub = p_sim.add_subparsers(dest="sim_command", required=True, metavar="ACTION")
    p_show = sim_sub.add_parser("show", help="write RGB, depth and overview pictures of a scene")
    p_show.add_argument("--seed", type=int, default=1)
    p_show.add_argument("--cultivar", default="murano")
    p_show.add_argument("--out", default="out/scene", help="output folder")
    p_show.set_defaults(func=_sim_show)
    p_acc = sim_sub.add_parser(
        "accuracy", help="perception accuracy against the simulator's ground truth"
    )
    p_acc.add_argument(
        "--cultivar", action="append", default=None, help="cultivar(s) (default: both)"
    )
    p_acc.add_argument("--frames", type=int, default=50, help="frames per cultivar (max 50)")
    p_acc.set_defaults(func=_sim_accuracy)
    from harvester.app.cli.detector import add_sim_subcommands

    add_sim_subcommands(sim_sub)
    p_fw = sim_sub.add_parser(
        "firmware", help="serve the emulated arm and gripper firmware on a pseudo-terminal"
    )
    p_fw.add_argument("--ideal", action="store_true", help="ideal devices instead of the simulator")
    p_fw.add_argument("--seed", type=int, default=1)
    p_fw.add_argument("--cultivar", default="murano")
    p_fw.set_defaults(func=_sim_firmware)

    p_eval = sub.add_parser(
        "evaluate",
        help="the paper's comparison in simulation: policies side by side on seeded scenes",
    )
    p_eval.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS)
    p_eval.add_argument("--cultivar", default="murano", help="simulated cultivar profile")
    p_eval.add_argument("--scenes", type=int, default=20, help="number of scenes (seeds)")
    p_eval.add_argument("--first-seed", type=int, default=1, help="first scene seed")
    p_eval.add_argument(
        "--policy", action="append", choices=("paper", "none"),
        help="policy to run (repeatable; default: paper and none)",
    )
    p_eval.add_argument("--workers", type=int, default=None, help="parallel processes")
    p_eval.add_argument(
        "--out", metavar="DIR", help="write results.json and comparison.png (like Fig. 12) there"
    )
    p_eval.set_defaults(func=_evaluate)

    p_diagram = sub.add_parser(
        "diagram", help="print the harvest state machine as a Mermaid diagram (from the code)"
    )
    p_diagram.set_defaults(func=_diagram)
    _operations(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is _sim_accuracy and not args.cultivar:
        args.cultivar = ["murano", "malling_centenary"]
    try:
        config = load_config(args.config)
        return int(args.func(args, config))
    except (ConfigError, UsageError, ValueError) as exc:
        print(f"harvester: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
