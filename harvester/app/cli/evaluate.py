"""``harvester evaluate``: the paper's comparison in simulation, policies side by side."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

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
    attempts = _run_with_progress(args.cultivar, seeds, policies, config, workers, out)
    figures = {p: aggregate(a) for p, a in attempts.items()}
    print(format_comparison(args.cultivar, seeds, figures))
    if out is not None:
        path = write_text(out / "results.json",
                          json.dumps(to_json(args.cultivar, seeds, config, attempts), indent=1))
        chart = draw_comparison(args.cultivar, figures, out / "comparison.png")
        from harvester.app.html_report import write_evaluation

        page = write_evaluation(out, args.cultivar, seeds, figures, attempts, workers)
        print(f"results: {path}, chart: {chart}, page: {page}", file=sys.stderr)
    return 0


def _run_with_progress(cultivar: str, seeds: list[int], policies: list[str], config: Config,
                       workers: int, out: Path | None) -> dict:
    """``run_evaluation`` with one progress bar over the scenes (the running success rate
    of each policy after it). The workers' logs go to ``OUT/worker-logs`` (without
    ``--out``, a temporary folder, kept and named at the end only if there were errors);
    their errors are shown as they come, as console lines."""
    import shutil
    import tempfile

    from harvester.app.evaluation.harvest import run_evaluation, worker_log
    from harvester.app.progress import Progress
    from harvester.logs import console_line, errors_in

    if out is not None:
        log_dir = out / "worker-logs"
        log_dir.mkdir(exist_ok=True)
    else:
        log_dir = Path(tempfile.mkdtemp(prefix="harvester-evaluate-"))
    picked = {p: [0, 0] for p in policies}  # successes, attempts
    errors = 0
    bar = Progress(len(seeds) * len(policies), "evaluate", "scenes")

    def progress(job, attempts) -> None:
        nonlocal errors
        for rec in errors_in(worker_log(log_dir, job)):
            errors += 1
            bar.write(f"{job.policy} seed {job.seed}: {console_line(rec)}")
        picked[job.policy][0] += sum(a.success for a in attempts)
        picked[job.policy][1] += len(attempts)
        bar.update(**{f"{p} picked": f"{100 * k / n:.1f} %" if n else "-"
                      for p, (k, n) in picked.items()})

    finished = False
    try:
        with bar:
            attempts = run_evaluation(cultivar, seeds, policies, config, workers, progress,
                                      log_dir=log_dir)
        finished = True
    finally:
        if out is not None or errors or not finished:
            what = f" ({errors} error{'s' * (errors != 1)})" if errors else ""
            print(f"worker logs{what}: {log_dir}", file=sys.stderr)
        else:
            shutil.rmtree(log_dir, ignore_errors=True)
    return attempts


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
        "--out", metavar="DIR",
        help="write results.json, comparison.png (like Fig. 12) and index.html (one page, "
        "its larger pictures in DIR/attempts) there",
    )
    p.set_defaults(func=_evaluate)
