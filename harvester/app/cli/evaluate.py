"""``harvester evaluate``: the paper's comparison in simulation, policies side by side."""

from __future__ import annotations

import argparse
import sys

from harvester.app.cli.options import (
    add_config,
    add_cultivar,
    add_int,
    add_policy,
    add_seed,
    add_workers,
    default_workers,
    output_dir,
    write_text,
)
from harvester.config import Config

#: The most scenes one evaluation takes (100 scenes take about half an hour on 2 cores).
MAX_SCENES = 100_000


def _evaluate(args: argparse.Namespace, config: Config) -> int:
    import json

    from harvester.app.evaluation.harvest import (
        aggregate,
        draw_comparison,
        format_comparison,
        run_evaluation,
        to_json,
    )

    out = output_dir(args.out) if args.out else None  # before hours of work, not after
    policies = args.policy or ["paper", "none"]
    seeds = list(range(args.first_seed, args.first_seed + args.scenes))
    workers = min(args.workers or default_workers(), len(seeds) * len(policies))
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
    if out is not None:
        path = write_text(out / "results.json",
                          json.dumps(to_json(args.cultivar, seeds, config, attempts), indent=1))
        chart = draw_comparison(args.cultivar, figures, out / "comparison.png")
        print(f"results: {path}, chart: {chart}", file=sys.stderr)
    return 0


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="the paper's comparison in simulation: policies side by side on seeded scenes",
    )
    add_config(p)
    add_cultivar(p)
    add_int(p, "--scenes", lo=1, hi=MAX_SCENES, default=20, help="number of scenes (seeds)")
    add_seed(p, help="first scene seed", flag="--first-seed")
    add_policy(p, action="append", default=None,
               help="policy to run (repeatable; default: paper and none)")
    add_workers(p, help="parallel processes")
    p.add_argument(
        "--out", metavar="DIR", help="write results.json and comparison.png (like Fig. 12) there"
    )
    p.set_defaults(func=_evaluate)
