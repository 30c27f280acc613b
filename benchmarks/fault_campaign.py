"""Fault campaign: whole harvests over the serial drivers with a faulty wire.

Run: ``.venv/bin/python benchmarks/fault_campaign.py [--runs 3] [--attempts 2]
[--seed 1] [--cultivar malling_centenary]``

Each run harvests one simulated plant section on the ``hil`` backend (the real serial
drivers against the emulated firmware, in lockstep simulated time) with the wire faults of
:class:`sim_drivers.firmware.WireFaults`: bit errors at 1e-4 per bit and 1 % dropped
frames in both directions, 200 ms stalls (Poisson, ``--stall-rate`` per second of wall
time) and one unplug of 0.3 s per run, pulled shortly after the controller enters a stage
chosen at random for the run, the first or a later time (so it lands during the work of
the cycle, and some runs finish whole attempts on the faulty wire before it).

It prints one Markdown table row per run. The claims it checks (``ok`` column):

* no setpoint outside the limits reached the firmware (the emulator records every one it
  refuses as a violation, and the simulated drives trip on any jump);
* every fault ended in a safe state with a recorded reason: the simulated arm is at rest
  at the end (once the host has gone, the firmware's watchdog stops an arm the host could
  not stop, as on the robot: "after host left"), each firmware fault has a reason, and an
  attempt cut short by a fault is in the attempt database with the reason
  ``driver_fault``;
* the run completed (``done``, or the terminal ``fault`` state) and no attempt is missing
  from the database or left unfinished there.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harvester.app.compose import run_harvest
from harvester.app.progress import Progress, log_stream
from harvester.config import Config
from harvester.logs import configure_logging
from harvester.records import AttemptStore, Outcome

#: Stages in which a run's unplug may be pulled.
UNPLUG_STATES = (
    "detect",
    "align",
    "separate.bottom_push",
    "separate.upward_zigzag",
    "cut",
    "retreat",
)

#: Largest joint speed [rad/s or m/s] still counted as at rest.
REST_SPEED = 1e-4


def wire_faults(run: int, stall_rate: float) -> dict[str, Any]:
    """The campaign's wire faults for run ``run`` (a ``WireFaults`` mapping)."""
    return {
        "bit_error_rate": 1e-4,
        "drop_rate": 0.01,
        "stall_rate": stall_rate,
        "stall_duration": 0.2,
        "disconnect_duration": 0.3,
        "seed": 1000 + run,
    }


def campaign_run(
    run: int,
    db: Path,
    *,
    seed: int = 1,
    cultivar: str = "malling_centenary",
    attempts: int = 2,
    stall_rate: float = 0.3,
    unplug_state: str | None = None,
    unplug_occurrence: int | None = None,
    unplug_delay: float | None = None,
    stall_at: tuple[float, ...] = (),
) -> dict[str, Any]:
    """One harvest with a faulty wire; its figures (and, under ``"_"``, the objects the
    figures came from: summary, emulator, link, robot, attempt records). The unplug is
    pulled ``unplug_delay`` seconds after the controller enters ``unplug_state`` for the
    ``unplug_occurrence``-th time, or the abort of that attempt if it ends before (random
    for the run where not given); ``db`` must be a new database."""
    rng = np.random.default_rng(run)
    state = unplug_state or str(rng.choice(UNPLUG_STATES))
    occurrence = unplug_occurrence or int(rng.integers(1, attempts + 1))
    delay = float(rng.uniform(0.0, 0.5)) if unplug_delay is None else unplug_delay
    faults = wire_faults(run, stall_rate) | {"stall_at": list(stall_at)}
    cfg = Config()
    cfg = dataclasses.replace(cfg, harvest=dataclasses.replace(cfg.harvest, max_attempts=attempts))
    seen: dict[str, Any] = {}
    timers: list[threading.Timer] = []

    def on_enter(name: str, ctx: Any) -> None:
        seen.setdefault("ctx", ctx)
        seen[name] = seen.get(name, 0) + 1
        attempt = None if ctx.attempt is None else ctx.attempt.record_id  # one run per db
        hit = name == state and seen[name] == occurrence
        # an attempt that aborts before the chosen stage gets its unplug in the abort
        late = name == "abort" and attempt == occurrence and state not in ("detect", "align")
        if (hit or late) and "unplugged_in" not in seen:
            seen["unplugged_in"] = f"{name} #{occurrence}"
            emulator = ctx.devices.extra["emulator"]
            timer = threading.Timer(delay, emulator.unplug, (faults["disconnect_duration"],))
            timer.start()
            timers.append(timer)

    t0 = time.perf_counter()
    summary = run_harvest(
        cfg,
        backend="hil",
        db=db,
        options={"seed": seed, "cultivar": cultivar, "faults": faults},
        on_enter=on_enter,
    )
    wall = time.perf_counter() - t0
    for timer in timers:
        timer.cancel()
    devices = seen["ctx"].devices
    emu, link, robot = devices.extra["emulator"], devices.extra["link"], devices.simulator
    with AttemptStore(db) as store:
        records = store.attempts(summary["run_id"])
    unfinished = [r.id for r in records if r.outcome not in (Outcome.SUCCESS, Outcome.FAILURE)]
    fault_ended = [r for r in records if r.failure_reason == "driver_fault"]
    at_rest = bool(np.all(np.abs(robot.arm.qd) < REST_SPEED))
    closed_at = float(devices.extra.get("closed_at", np.inf))
    raised = [r for r in emu.fault_log if r.active]
    during = sorted({r.reason for r in raised if r.time < closed_at})
    after = sorted({r.reason for r in raised if r.time >= closed_at})
    ok = (
        not emu.violations
        and robot.arm.fault is None
        and at_rest
        and all(r.reason for r in raised)
        and summary["final_state"] in ("done", "fault")
        and len(records) == summary["attempts"]
        and not unfinished
        and (summary["final_state"] == "done" or "fault" in summary)
    )
    return {
        "run": run,
        "wall_s": wall,
        "sim_s": robot.time,
        "attempts": summary["attempts"],
        "in_db": len(records),
        "unfinished": len(unfinished),
        "fault_ended": len(fault_ended),
        "final_state": summary["final_state"],
        "fault": summary.get("fault", ""),
        "unplug_state": seen.get("unplugged_in", f"({state} #{occurrence}: not reached)"),
        "bits_flipped": emu.wire_in.bits_flipped + emu.wire_out.bits_flipped,
        "frames_dropped": emu.wire_in.frames_dropped + emu.wire_out.frames_dropped,
        "rejected_device": emu.decoder.rejected_total,
        "rejected_host": link.decoder.rejected_total,
        "retransmissions": link.stats.retransmissions,
        "stalls": emu.stalls,
        "unplugs": emu.unplugs,
        "reconnects": link.stats.reconnects,
        "setpoints": emu.setpoints_applied,
        "setpoints_filled": emu.setpoints_filled,
        "violations": len(emu.violations),
        "firmware_faults": during,
        "firmware_faults_after_close": after,
        "at_rest": at_rest,
        "ok": ok,
        "_": {"summary": summary, "emulator": emu, "link": link, "robot": robot,
              "records": records},
    }


COLUMNS = (
    ("run", "run", "{}"),
    ("wall s", "wall_s", "{:.1f}"),
    ("sim s", "sim_s", "{:.1f}"),
    ("attempts / in DB / unfinished", None, None),
    ("end", "final_state", "{}"),
    ("unplugged in", "unplug_state", "{}"),
    ("bits flipped", "bits_flipped", "{}"),
    ("frames dropped", "frames_dropped", "{}"),
    ("rejected dev / host", None, None),
    ("retransmits", "retransmissions", "{}"),
    ("stalls", "stalls", "{}"),
    ("unplugs", "unplugs", "{}"),
    ("setpoints (filled)", None, None),
    ("violations", "violations", "{}"),
    ("firmware faults", None, None),
    ("after host left", None, None),
    ("arm at rest", "at_rest", "{}"),
    ("controller fault", None, None),
    ("ok", "ok", "{}"),
)


def _cell(row: dict[str, Any], title: str, key: str | None, fmt: str | None) -> str:
    if key is not None and fmt is not None:
        return fmt.format(row[key])
    if title.startswith("attempts"):
        return f"{row['attempts']} / {row['in_db']} / {row['unfinished']}"
    if title.startswith("rejected"):
        return f"{row['rejected_device']} / {row['rejected_host']}"
    if title.startswith("setpoints"):
        return f"{row['setpoints']} ({row['setpoints_filled']})"
    if title == "firmware faults":
        return ", ".join(row["firmware_faults"]) or "-"
    if title == "after host left":
        return ", ".join(row["firmware_faults_after_close"]) or "-"
    fault = row["fault"]
    if not fault:
        return "-"
    recorded = "driver_fault recorded" if row["fault_ended"] else "between attempts"
    device = re.search(r"'([a-z_0-9]+)'", fault)  # a device's fault name, if it sent one
    what = ": ".join(fault.split(": ")[:1 if device else 2])
    return f"{what}: {device.group(1)} ({recorded})" if device else f"{what} ({recorded})"


def table(rows: list[dict[str, Any]]) -> str:
    """The runs as a Markdown table."""
    lines = ["| " + " | ".join(t for t, _, _ in COLUMNS) + " |",
             "|" + "|".join("---" for _ in COLUMNS) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row, *c) for c in COLUMNS) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--attempts", type=int, default=2, help="harvest.max_attempts per run")
    parser.add_argument("--seed", type=int, default=1, help="scene seed")
    parser.add_argument("--cultivar", default="malling_centenary")
    parser.add_argument("--stall-rate", type=float, default=0.3, help="200 ms stalls per s")
    args = parser.parse_args(argv)
    configure_logging("auto", "error", log_stream())
    rows = []
    with tempfile.TemporaryDirectory() as tmp, Progress(args.runs, "fault campaign", "runs") as bar:
        for run in range(args.runs):
            rows.append(campaign_run(run, Path(tmp) / f"run{run}.db", seed=args.seed,
                                     cultivar=args.cultivar, attempts=args.attempts,
                                     stall_rate=args.stall_rate))
            bar.update(ok=f"{sum(r['ok'] for r in rows)}/{len(rows)}")
    print(f"fault campaign: scene {args.cultivar} seed {args.seed}, {args.attempts} attempts "
          f"at most per run; bit errors 1e-4, 1 % dropped frames, 200 ms stalls "
          f"({args.stall_rate}/s), one 0.3 s unplug per run")
    print()
    print(table(rows))
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
