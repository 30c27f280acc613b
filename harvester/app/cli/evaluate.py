"""``harvester evaluate``: the paper's comparison in simulation, policies side by side;
``harvester evaluate --validate``: the simulator against the paper's field figures."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from harvester.app.cli.options import (
    add_config,
    add_cultivar,
    add_int,
    add_metres,
    add_policy,
    add_seed,
    add_workers,
    default_workers,
    output_dir,
    write_text,
)
from harvester.config import Config
from harvester.errors import UsageError

#: The most scenes one evaluation takes (100 murano scenes x 2 policies take about 8 min on
#: 2 cores).
MAX_SCENES = 100_000

#: ``--scenes`` and ``--first-seed`` when not given: an evaluation, a validation.
EVALUATE_SCENES, EVALUATE_FIRST_SEED = 20, 1
VALIDATE_SCENES = 100


def _evaluate(args: argparse.Namespace, config: Config) -> int:
    import json

    from harvester.app.evaluation.harvest import (
        aggregate,
        draw_comparison,
        format_comparison,
        to_json,
    )

    if args.arms == 1 and (args.arm_spacing is not None or args.clearance is not None):
        raise UsageError("--arm-spacing and --clearance go with --arms 2")
    if args.no_page and (not args.out or args.validate or args.arms != 1):
        raise UsageError("--no-page goes with --out, without --validate or --arms")
    if args.validate:
        if args.arms != 1:
            raise UsageError("--validate compares one arm with the field: it takes no --arms")
        return _validate(args, config)
    if args.arms != 1:
        return _evaluate_arms(args, config)
    cultivar = args.cultivar or "murano"
    out = output_dir(args.out) if args.out else None  # before hours of work, not after
    policies = args.policy or ["paper", "none"]
    seeds = _seeds(args, EVALUATE_FIRST_SEED, EVALUATE_SCENES)
    workers = min(args.workers or default_workers(), len(seeds) * len(policies))
    print(
        f"evaluating {', '.join(policies)} on {len(seeds)} {cultivar} scenes "
        f"with {workers} workers ...",
        file=sys.stderr, flush=True,
    )
    attempts = _run_with_progress(cultivar, seeds, policies, config, workers, out)
    figures = {p: aggregate(a) for p, a in attempts.items()}
    print(format_comparison(cultivar, seeds, figures))
    if out is not None:
        path = write_text(out / "results.json",
                          json.dumps(to_json(cultivar, seeds, config, attempts), indent=1))
        chart = draw_comparison(cultivar, figures, out / "comparison.png")
        if args.no_page:
            print(f"results: {path}, chart: {chart}", file=sys.stderr)
            return 0
        from harvester.app.html_report import write_evaluation

        page = write_evaluation(out, cultivar, seeds, figures, attempts, workers)
        print(f"results: {path}, chart: {chart}, page: {page}", file=sys.stderr)
    return 0


def _evaluate_arms(args: argparse.Namespace, config: Config) -> int:
    """``--arms 2``: every scene's row with one arm and with two (same seeds); the
    comparison on stdout, ``results.json`` in ``--out``."""
    import json

    from harvester.app.evaluation.arms import (
        CLEARANCE,
        arms_json,
        format_arms,
        run_arms_evaluation,
    )
    from harvester.app.progress import Progress
    from sim_drivers.row import ARM_SPACING

    if args.policy and len(args.policy) > 1:
        raise UsageError("--arms 2 runs one policy: give --policy once")
    cultivar = args.cultivar or "murano"
    policy = args.policy[0] if args.policy else "paper"
    out = output_dir(args.out) if args.out else None
    seeds = _seeds(args, EVALUATE_FIRST_SEED, EVALUATE_SCENES)
    workers = min(args.workers or default_workers(), 2 * len(seeds))
    print(f"evaluating one arm vs {args.arms} on {len(seeds)} {cultivar} rows (policy "
          f"{policy}) with {workers} workers ...", file=sys.stderr, flush=True)
    row = {"clearance": CLEARANCE if args.clearance is None else args.clearance,
           "arm_spacing": ARM_SPACING if args.arm_spacing is None else args.arm_spacing}
    with Progress(2 * len(seeds), "evaluate", "rows") as bar:
        runs = run_arms_evaluation(cultivar, seeds, policy, config, workers,
                                   progress=lambda job, run: bar.update(), **row)
    print(format_arms(cultivar, seeds, policy, runs, **row))
    if out is not None:
        path = write_text(out / "results.json",
                          json.dumps(arms_json(cultivar, seeds, policy, config, runs, **row),
                                     indent=1))
        print(f"results: {path}", file=sys.stderr)
    return 0


def _seeds(args: argparse.Namespace, first: int, scenes: int) -> list[int]:
    """The scene seeds: ``--scenes`` from ``--first-seed`` (these defaults when not given)."""
    first = first if args.first_seed is None else args.first_seed
    return list(range(first, first + (scenes if args.scenes is None else args.scenes)))


def _validate(args: argparse.Namespace, config: Config) -> int:
    """Every setting of ``VALIDATION_RUNS`` on fresh seeds; the validation table on
    stdout; exit status 0 when the calibration tolerances hold, else 1."""
    import json

    from harvester.app.evaluation import validation
    from harvester.app.evaluation.harvest import draw_comparison, to_json

    if args.cultivar is not None or args.policy:
        raise UsageError("--validate runs every cultivar and policy: it takes no "
                         "--cultivar or --policy")
    out = output_dir(args.out) if args.out else None
    config = validation.field_controller(config)
    dirs = {c: None if out is None else output_dir(out / c) for c in validation.VALIDATION_RUNS}
    seeds = _seeds(args, validation.VALIDATION_FIRST_SEED, VALIDATE_SCENES)
    attempts: dict[tuple[str, str], list] = {}
    for cultivar, policies in validation.VALIDATION_RUNS.items():
        workers = min(args.workers or default_workers(), len(seeds) * len(policies))
        print(f"validating: {', '.join(policies)} on {len(seeds)} {cultivar} scenes "
              f"with {workers} workers ...", file=sys.stderr, flush=True)
        got = _run_with_progress(cultivar, seeds, list(policies), config, workers,
                                 dirs[cultivar])
        attempts.update({(cultivar, p): a for p, a in got.items()})
        if dirs[cultivar] is not None:
            data = to_json(cultivar, seeds, config, got)
            write_text(dirs[cultivar] / "results.json", json.dumps(data, indent=1))
            draw_comparison(cultivar, data["figures"], dirs[cultivar] / "comparison.png")
    report = validation.validate(attempts, seeds)
    text = validation.format_validation(report)
    print(text)
    if out is not None:
        write_text(out / "validation.json",
                   json.dumps(validation.to_json(report), indent=1))
        write_text(out / "validation.md", text + "\n")
        print(f"validation: {out / 'validation.md'}, {out / 'validation.json'}; results: "
              f"{out}/<cultivar>/results.json", file=sys.stderr)
    return 0 if report.calibration_holds else 1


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
    add_cultivar(p, default=None, help="simulated cultivar profile (default murano)")
    add_int(p, "--scenes", lo=1, hi=MAX_SCENES, default=None,
            help=f"number of scenes (seeds; default {EVALUATE_SCENES}, with --validate "
            f"{VALIDATE_SCENES})")
    add_seed(p, default=None, flag="--first-seed",
             help=f"first scene seed (default {EVALUATE_FIRST_SEED}, with --validate 10001)")
    add_policy(p, action="append", default=None,
               help="policy to run (repeatable; default: paper and none)")
    add_workers(p, help="parallel processes")
    p.add_argument(
        "--out", metavar="DIR",
        help="write results.json, comparison.png (like Fig. 12) and index.html (one page, "
        "its larger pictures in DIR/attempts) there; with --validate: validation.md, "
        "validation.json and, for each cultivar, DIR/<cultivar>/results.json and "
        "comparison.png",
    )
    p.add_argument(
        "--no-page", action="store_true",
        help="with --out: write results.json and comparison.png only, not index.html and "
        "its pictures (drawing every attempt takes about as long as the harvest)",
    )
    p.add_argument(
        "--validate", action="store_true",
        help="compare the simulator with the paper's field figures (Fig. 12, Table 1): "
        "murano and malling_centenary, policies none and paper, each on --scenes seeds "
        "from --first-seed (default 10001: fresh seeds, never used for calibration, which "
        "uses seeds below 10000); prints one table of field against simulated figures. "
        "Whole-process rates and Table 1 means count only the attempts with obstacles, as "
        "the paper did. Exit status 0 when murano/none is within its calibration "
        "tolerances, 1 when not. Takes no --cultivar or --policy",
    )
    add_int(p, "--arms", lo=1, hi=2, default=1,
            help="2: each scene's row (two arm bases 0.60 m apart on a longer bench, 7 "
            "plants) harvested by one arm (from each base in turn) and by two arms at once "
            "with the coordinator; reports picks per minute (picks / simulated section "
            "time) for both, their ratio and the clearance violations (checked every "
            "control cycle); one --policy (default paper). Default 1: the policies' "
            "comparison")
    add_metres(p, "--arm-spacing", lo=0.0, hi=2.0, strict=True, default=None,
               help="with --arms 2: the arm bases' distance along the row, m (default 0.60; "
               "the bench is longer by it, with the plants that fit)")
    add_metres(p, "--clearance", hi=2.0, default=None,
               help="with --arms 2: the coordinator's least distance along the row between "
               "the two arms' working intervals, m (default 0.25)")
    p.set_defaults(func=_evaluate)
