"""One arm against two on the same rows (``harvester evaluate --arms 2``).

A scene is a row of the two-arm bench (:mod:`sim_drivers.row`: 7 plants, two arm bases
0.60 m apart along it). Each seed's row is harvested twice, from the same start:

* **one arm**: the arm harvests from the first base, then the platform moves it to the
  second base and it harvests again (what one arm has to do to cover the row); the move
  itself is counted as 0 s, which favours the one arm;
* **two arms**: both arms at once, one at each base, with the coordinator
  (:mod:`harvester.app.coordinator`) choosing their targets, keeping their working
  intervals ``clearance`` apart along the row and handing aborted targets over.

The arm at the first base delivers to a punnet on its left and homes to its left (the
configuration is mirrored: both arms' idle places are at the row's ends), in both runs.

**Picks per minute** = berries picked (successful attempts) / the section's simulated
time in minutes; the section's time is, for one arm, the sum of its two harvests' times,
for two arms the time until the later arm has finished. Clearance violations are counted
per control cycle (every ``1 / control_rate_hz``) over the two arms' tool points, along the
row (:func:`sim_drivers.row.clearance_report`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harvester.config import Config

#: m along the row: the least distance between the two arms' working intervals.
CLEARANCE = 0.25

#: Arm 0's punnet (arm frame, m) and home (joints: rad, rad, m): on its left, away from
#: arm 1 (the default punnet and home are on an arm's right).
LEFT_PUNNET = (-0.35, 0.05, 0.10)
LEFT_HOME = (2.0, 1.2, 0.05)


def arm_configs(config: Config, arms: int) -> list[Config]:
    """Each arm's configuration: ``config``, with arm 0's punnet and home on its left."""
    if arms == 1:
        return [config]
    left = dataclasses.replace(
        config,
        harvest=dataclasses.replace(config.harvest, punnet=LEFT_PUNNET),
        arm=dataclasses.replace(config.arm, home=LEFT_HOME),
    )
    return [left] + [config] * (arms - 1)


@dataclass(frozen=True)
class RowJob:
    cultivar: str
    seed: int
    policy: str
    arms: int  # 1: one arm at each base in turn; 2: two arms together
    config: Config
    clearance: float = CLEARANCE
    arm_spacing: float | None = None  # m (None: sim_drivers.row.ARM_SPACING)
    #: "in_process", or "zenoh": the coordinator and every arm each on their own Zenoh
    #: session, on loopback (``zenoh_port`` on 127.0.0.1), scouting off
    transport: str = "in_process"
    zenoh_port: int = 17447


@dataclass(frozen=True)
class RowRun:
    """One harvest of a row: picks, attempts, the section's time and each arm's (for
    one arm: each base's), the berries cut (ground truth), the clearance check (two arms),
    the coordinator's hand-overs and the arms' waiting."""

    seed: int
    arms: int
    picks: int
    attempts: int
    section_time_s: float
    arm_times_s: list[float]
    arm_picks: list[int]
    arm_attempts: list[int]
    cut: int
    clearance: dict[str, Any] | None
    hand_overs: int
    waited_s: float

    @property
    def picks_per_minute(self) -> float:
        return 60.0 * self.picks / self.section_time_s if self.section_time_s > 0 else 0.0

    def saved(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "picks_per_minute": self.picks_per_minute}


def run_row(job: RowJob) -> RowRun:
    """Harvest one row (in this process)."""
    from harvester.app.compose import run_harvest
    from harvester.app.coordinator.client import ArmClient
    from harvester.app.coordinator.core import Rules
    from harvester.app.coordinator.service import Coordinator
    from sim_drivers.row import SimRow

    layout = _layout(job.arm_spacing)
    configs = arm_configs(job.config, layout.arms)
    row = SimRow(job.seed, job.cultivar, layout, configs)
    with tempfile.TemporaryDirectory(prefix="harvester-arms-") as tmp:

        def harvest(k: int, **hooks: Any) -> dict[str, Any]:
            return run_harvest(configs[k], policy=job.policy, db=Path(tmp) / f"arm{k}.db",
                               devices=row.devices(k), **hooks)

        coordinator = Coordinator(Rules(clearance=job.clearance),
                                  expect=range(layout.arms) if job.arms > 1 else ())
        with _transports(job, coordinator, layout.arms) as transports:
            clients = [ArmClient(k, layout.base_x(k), transports[k])
                       for k in range(layout.arms)]
            summaries, times, section, clearance = _harvest_row(
                job, row, layout, clients, harvest)
    return RowRun(
        seed=job.seed, arms=job.arms,
        picks=sum(s["successes"] for s in summaries),
        attempts=sum(s["attempts"] for s in summaries),
        section_time_s=float(section), arm_times_s=[float(t) for t in times],
        arm_picks=[int(s["successes"]) for s in summaries],
        arm_attempts=[int(s["attempts"]) for s in summaries],
        cut=len({b for r in row.robots for b in r.truth.cut()}),
        clearance=clearance,
        hand_overs=sum(c.hand_overs for c in clients),
        waited_s=float(sum(c.waited_s for c in clients)),
    )


@contextlib.contextmanager
def _transports(job: RowJob, coordinator: Any, arms: int) -> Iterator[list[Any]]:
    """One transport per arm to ``coordinator``: in this process, or over Zenoh sessions
    on loopback (the coordinator's listening, each arm's connecting to it)."""
    from harvester.app.coordinator.transport import (
        InProcess,
        ZenohCoordinator,
        ZenohTransport,
        zenoh_config,
    )

    if job.transport == "in_process":
        yield [InProcess(coordinator) for _ in range(arms)]
        return
    if job.transport != "zenoh":
        raise ValueError(f"unknown transport {job.transport!r}")
    import zenoh

    endpoint = f"tcp/127.0.0.1:{job.zenoh_port}"
    with contextlib.ExitStack() as stack:
        server = zenoh.open(zenoh_config(listen=endpoint))
        stack.callback(server.close)
        serving = ZenohCoordinator(server, coordinator)
        stack.callback(serving.close)
        sessions = []
        for _ in range(arms):
            session = zenoh.open(zenoh_config(connect=endpoint))
            stack.callback(session.close)
            sessions.append(session)
        transports = [ZenohTransport(s) for s in sessions]
        for t in transports:
            t.connect()
        yield transports


def _harvest_row(job: RowJob, row: Any, layout: Any, clients: list[Any],
                 harvest: Callable[..., dict[str, Any]]
                 ) -> tuple[list[dict[str, Any]], list[float], float, dict[str, Any] | None]:
    """The row's harvest (one arm at each base in turn, or all at once): the arms'
    summaries, their times, the section's time and the clearance check."""
    from sim_drivers.row import clearance_report

    def arm_job(k: int) -> Callable[[], dict[str, Any]]:
        client = clients[k]

        def on_start(ctx: Any) -> None:
            ctx.chooser = client

        def on_finish(ctx: Any, final: str) -> None:
            # out of the way (it may have stopped under a berry: an abort, its last
            # attempt); one arm then moves on to the next base: it leaves this one
            client.leave(ctx, move=final == "done", away=job.arms == 1)

        return lambda: harvest(k, on_start=on_start, on_finish=on_finish,
                               on_enter=client.on_enter)

    jobs = [arm_job(k) for k in range(layout.arms)]
    if job.arms == 1:  # one arm, at each base in turn
        summaries = [run() for run in jobs]
        times = [r.time for r in row.robots]
        return summaries, times, sum(times), None
    summaries = row.run_together(jobs)
    times = [r.time for r in row.robots]
    section = max(times)
    period = 1.0 / job.config.motion.control_rate_hz
    clearance = dataclasses.asdict(
        clearance_report(row.tracks, job.clearance, period, until=section))
    return summaries, times, section, clearance


def _run_quiet(job: RowJob) -> RowRun:
    """:func:`run_row` with only its errors logged, on stderr (stdout is the report)."""
    from harvester.logs import configure_logging, kept_logging

    with kept_logging():
        configure_logging(job.config.logging.format, "error", sys.stderr)
        return run_row(job)


def run_arms_evaluation(
    cultivar: str, seeds: Sequence[int], policy: str, config: Config, workers: int = 1,
    progress: Callable[[RowJob, RowRun], None] | None = None,
    clearance: float = CLEARANCE, arm_spacing: float | None = None,
) -> dict[int, list[RowRun]]:
    """Every seed's row with one arm and with two (bases ``arm_spacing`` apart; ``None``:
    :data:`sim_drivers.row.ARM_SPACING`); the runs per number of arms (seed order)."""
    jobs = [RowJob(cultivar, int(s), policy, arms, config, clearance, arm_spacing)
            for s in seeds for arms in (1, 2)]
    results: dict[int, RowRun] = {}

    def done(i: int, run: RowRun) -> None:
        results[i] = run
        if progress is not None:
            progress(jobs[i], run)

    if workers <= 1:
        for i, job in enumerate(jobs):
            done(i, _run_quiet(job))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(_run_quiet, job): i for i, job in enumerate(jobs)}
            try:
                for future in as_completed(futures):
                    done(futures[future], future.result())
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
    out: dict[int, list[RowRun]] = {1: [], 2: []}
    for i, job in enumerate(jobs):
        out[job.arms].append(results[i])
    return out


def figures(runs: dict[int, list[RowRun]]) -> dict[str, Any]:
    """Picks, time and picks per minute (all rows together: total picks over total
    time) for one arm and for two, their ratio, and the clearance violations."""
    out: dict[str, Any] = {}
    for arms, rs in runs.items():
        picks = sum(r.picks for r in rs)
        time = sum(r.section_time_s for r in rs)
        out[f"arms{arms}"] = {
            "rows": len(rs), "picks": picks, "attempts": sum(r.attempts for r in rs),
            "section_time_s": time,
            "picks_per_minute": 60.0 * picks / time if time > 0 else 0.0,
            "hand_overs": sum(r.hand_overs for r in rs),
            "waited_s": sum(r.waited_s for r in rs),
        }
    two = runs.get(2, [])
    out["clearance_violations"] = sum(r.clearance["violations"] for r in two if r.clearance)
    checked = [r.clearance for r in two if r.clearance]
    out["control_cycles_checked"] = sum(c["cycles"] for c in checked)
    mins = [c["min_row_distance"] for c in checked if c["min_row_distance"] is not None]
    out["min_row_distance"] = min(mins) if mins else None
    one, both = out.get("arms1"), out.get("arms2")
    out["ratio"] = (both["picks_per_minute"] / one["picks_per_minute"]
                    if one and both and one["picks_per_minute"] > 0 else None)
    # how much less time the same rows take with two arms (one arm's time / two arms')
    out["time_ratio"] = (one["section_time_s"] / both["section_time_s"]
                         if one and both and both["section_time_s"] > 0 else None)
    out["ratio_ci95"] = ratio_interval(runs)
    out["time_ratio_cap"] = time_ratio_cap(runs.get(1, []))
    return out


def ratio_interval(runs: dict[int, list[RowRun]], draws: int = 4000,
                   seed: int = 0) -> tuple[float, float] | None:
    """A 95 % interval of the picks-per-minute ratio (two arms / one arm): the rows
    resampled with replacement, each row's one-arm and two-arm runs together (paired), the
    ratio of the resampled totals each time; the 2.5 and 97.5 percentiles. It carries the
    picks' chance (about 200 attempts at about 20 % give +-6 picks) and the rows' spread.
    ``None`` with fewer than two rows, or when no resample has a pick with one arm."""
    one, two = runs.get(1, []), runs.get(2, [])
    if len(one) < 2 or len(one) != len(two):
        return None
    p1, t1, p2, t2 = (np.array([getattr(r, k) for r in rs], dtype=float)
                      for rs, k in ((one, "picks"), (one, "section_time_s"),
                                    (two, "picks"), (two, "section_time_s")))
    idx = np.random.default_rng(seed).integers(0, len(one), (draws, len(one)))
    a, b, c, d = (x[idx].sum(axis=1) for x in (p1, t1, p2, t2))
    ok = (a > 0) & (d > 0)
    if not ok.any():
        return None
    ratio = (c[ok] / d[ok]) / (a[ok] / b[ok])
    lo, hi = np.percentile(ratio, [2.5, 97.5])
    return float(lo), float(hi)


def time_ratio_cap(one_arm: Sequence[RowRun]) -> float | None:
    """The most two arms could gain in time if each took one of the one-arm harvests of
    every row (its two bases' halves) and never waited: the one-arm time over the sum of
    each row's longer half. The halves are uneven, so this is below 2 (``None`` without
    rows)."""
    longer = sum(max(r.arm_times_s) for r in one_arm if r.arm_times_s)
    total = sum(r.section_time_s for r in one_arm)
    return total / longer if longer > 0 else None


def _layout(arm_spacing: float | None) -> Any:
    """The two-arm row, its bases ``arm_spacing`` apart (``None``: the default)."""
    from sim_drivers.row import RowLayout

    return RowLayout() if arm_spacing is None else RowLayout(2, arm_spacing)


def format_arms(cultivar: str, seeds: Sequence[int], policy: str,
                runs: dict[int, list[RowRun]], clearance: float = CLEARANCE,
                arm_spacing: float | None = None) -> str:
    """The comparison for a person: one line per row, then the totals."""
    from sim_drivers.version import SIM_VERSION, parameter_digest

    f = figures(runs)
    layout = _layout(arm_spacing)
    digest = parameter_digest(layout.params())
    lines = [
        f"One arm vs two on {len(seeds)} seeded {cultivar} rows (seeds {seeds[0]}..{seeds[-1]}, "
        f"policy {policy}; simulator version {SIM_VERSION}, two-arm bench parameters "
        f"{digest}). Picks per minute = picks / the section's simulated time; one arm "
        "harvests from both bases in turn, two arms at once; bases "
        f"{layout.arm_spacing:.2f} m apart, clearance {clearance:.2f} m along the row.",
        "",
        "| seed | one arm: picks | time | picks/min | two arms: picks | time | picks/min "
        "| hand-overs | violations | closest along the row |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a, b in zip(runs[1], runs[2], strict=True):
        c = b.clearance or {}
        closest = c.get("min_row_distance")
        lines.append(
            f"| {a.seed} | {a.picks}/{a.attempts} | {a.section_time_s:.1f} s | "
            f"{a.picks_per_minute:.2f} | {b.picks}/{b.attempts} | {b.section_time_s:.1f} s | "
            f"{b.picks_per_minute:.2f} | {b.hand_overs} | {c.get('violations', 0)} | "
            f"{'-' if closest is None else f'{closest:.3f} m'} |")
    one, two = f["arms1"], f["arms2"]
    ratio = "-" if f["ratio"] is None else f"{f['ratio']:.2f}x"
    ratio += " picks per minute"
    if f["ratio"] is not None and f["ratio_ci95"] is not None:
        ratio += " (95 % interval, rows resampled: {:.2f}-{:.2f})".format(*f["ratio_ci95"])
    lines += [
        "",
        f"one arm:  {one['picks']} picks / {one['attempts']} attempts in "
        f"{one['section_time_s']:.1f} s: {one['picks_per_minute']:.2f} picks per minute",
        f"two arms: {two['picks']} picks / {two['attempts']} attempts in "
        f"{two['section_time_s']:.1f} s: {two['picks_per_minute']:.2f} picks per minute "
        f"({two['hand_overs']} hand-overs, {two['waited_s']:.0f} s waited)",
        f"two arms / one arm: {ratio}"
        + ("" if f["time_ratio"] is None
           else f" (one arm's time / two arms': {f['time_ratio']:.2f})")
        + f"; clearance violations: {f['clearance_violations']} in "
        f"{f['control_cycles_checked']} control cycles",
    ]
    if f["time_ratio_cap"] is not None:
        lines.append(
            f"balance: two arms each taking one of one arm's two harvests of every row, "
            f"never waiting, would gain at most {f['time_ratio_cap']:.2f}x in time "
            "(the busier half of each row decides)")
    return "\n".join(lines)


def arms_json(cultivar: str, seeds: Sequence[int], policy: str, config: Config,
              runs: dict[int, list[RowRun]], clearance: float = CLEARANCE,
              arm_spacing: float | None = None) -> dict[str, Any]:
    """Everything needed to repeat the comparison (``results.json``)."""
    from harvester.config import config_to_toml
    from sim_drivers.version import describe, parameter_digest

    layout = _layout(arm_spacing)
    return {
        "schema": 1,
        "kind": "arms",
        "note": "simulation results; picks per minute = picks / simulated section time",
        "simulator": {**describe(), "row_digest": parameter_digest(layout.params()),
                      "arm_spacing": layout.arm_spacing, "arms": layout.arms},
        "cultivar": cultivar,
        "seeds": [int(s) for s in seeds],
        "policy": policy,
        "clearance": clearance,
        "config": config_to_toml(config),
        "figures": figures(runs),
        "rows": {str(arms): [r.saved() for r in rs] for arms, rs in runs.items()},
    }
