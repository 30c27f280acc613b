"""``harvester run``: harvest one plant section and print a summary."""

from __future__ import annotations

import argparse

from harvester.app.cli.options import add_config, add_cultivar, add_db, add_policy, add_seed
from harvester.config import Config
from harvester.errors import UsageError


def _run(args: argparse.Namespace, config: Config) -> int:
    import json

    from harvester.app.compose import format_summary, run_harvest
    from harvester.app.progress import Progress
    from harvester.records import AttemptStore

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

    verbose = args.verbose or config.logging.level == "debug"

    def progress(state: str, ctx) -> None:
        attempt = None if ctx.attempt is None else ctx.attempt.record_id
        if verbose:
            bar.write(f"[{ctx.devices.clock():7.2f} s] {state}"
                      + (f" (attempt {attempt})" if attempt else ""))
        done = len(ctx.results)
        if state == "align" and attempt:
            bar.total = min(config.harvest.max_attempts, done + len(ctx.candidates))
        elif state in ("done", "fault"):
            bar.total = done
        if done > bar.n or state in ("done", "fault"):
            bar.update(done - bar.n, picked=sum(r.success for r in ctx.results))

    # the bar's total: unknown until the first detection, then the attempts done and the
    # candidates left (at most harvest.max_attempts)
    with (
        AttemptStore(args.db) as store,  # a database that is not ours: before any device
        Progress(None, "harvest", "attempts") as bar,
    ):
        from harvester.app.ros.session import RunControl, build_tap, token_path

        control = RunControl() if args.ros else None
        tap = build_tap(args, config, handler=control and control.command,
                        token=token_path(config) if args.ros else None,
                        paused=control and control.paused)
        try:
            summary = run_harvest(
                config,
                backend=args.backend,
                policy=args.policy,
                store=store,
                options=options,
                stop=None if control is None else control.stop,
                **run_hooks(progress, tap, control),
            )
        finally:
            if tap is not None:
                tap.close()
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print(format_summary(summary))
    return 0 if summary["final_state"] == "done" else 1


def run_hooks(progress, tap, control) -> dict:
    """``run_harvest``'s hooks: the tap's first (it sees each state as it is entered), then
    the progress bar, then the control's hold (a pause waits there)."""
    from harvester.app.ros.session import chain

    t = tap.hooks() if tap is not None else {}
    return {
        "on_enter": chain(t.get("on_enter"), progress,
                          None if control is None else control.on_enter),
        "before_motion": chain(t.get("before_motion"),
                               None if control is None else control.before_motion),
        "on_start": t.get("on_start"),
        "on_finish": t.get("on_finish"),
        "on_cycle": t.get("on_cycle"),
    }


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="harvest one plant section and print a summary")
    add_config(p)
    p.add_argument("--backend", help="hardware backend (default: backend.name, 'sim')")
    add_cultivar(p)
    add_seed(p)
    p.add_argument(
        "--scenario", help="a hand-built simulated scene instead (see sim_drivers/scenarios.py)"
    )
    add_policy(p)
    add_db(p)
    p.add_argument(
        "--port",
        metavar="PATH",
        help="serial backend: the arm's (and gripper's) device path or pyserial URL "
        "(overrides serial.arm_port)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    from harvester.app.ros.session import add_options

    add_options(p)
    p.add_argument("--verbose", action="store_true",
                   help="a line per state entry on stderr (also at log level debug)")
    p.set_defaults(func=_run)
