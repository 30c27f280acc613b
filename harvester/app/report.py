"""``harvester report``: the paper's tables from the attempt records.

From the attempts in the database (DESIGN.md sec. 6), the figures of Xiong, Ge and From
(2020), sec. 3.3.2:

* Fig. 12, success rates per stage and for the whole process. A stage's rate counts only
  the attempts with obstacles in that stage that reached it (occupied blocks, as
  :func:`states.separate.obstacles` counts them: layer 4; the outer blocks of layers 3
  and 2; layer 1), and an attempt succeeded in the stage when the stage's record says so:
  the same rule as the ``harvester run`` summary (:func:`harvester.app.summarise`). The
  whole process counts every finished attempt; it succeeded when the berry was delivered.
* Table 1, the average number of obstacles in failure and success cases (per stage, over
  the attempts of that stage's rate; for the whole process, the three stages' obstacles
  added, over every finished attempt) and the average manipulation time of failure and
  success cases.
* Table 2, failure reasons by the stage they happened in (``before`` manipulation,
  ``bottom``, ``central``, ``top``, and ``whole`` for the controller and hardware), each
  with its share of that stage's failures and the paper's category where there is one.
* The time budget: the mean seconds per attempt in each phase
  (:data:`harvester.stages.PHASES`: detect, align, the three stages, cut, retreat and
  delivery, sensor waits) for failure and success cases, from the phases each attempt's
  ``whole`` record keeps (a phase an attempt did not go through counts 0 s; records made
  before the phases were kept are left out of it).

Attempts that did not finish (``interrupted`` by a stop, a crash or a power loss, or still
``in_progress``) are counted apart and left out of every rate and average.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from harvester.app.stats import interval_text, wilson
from harvester.errors import DataError
from harvester.perception.roi import stage_obstacles as roi_stage_obstacles
from harvester.records import AttemptRecord, AttemptStore, FailureReason, Outcome
from harvester.stages import FAILURE_STAGES, PHASES, SEPARATION_STAGES

#: Version of the ``harvester report --json`` object.
REPORT_SCHEMA = 1
STAGES = SEPARATION_STAGES
STAGE_TITLES = {
    "before": "before manipulation",
    "bottom": "bottom layer",
    "central": "central layers",
    "top": "top layer",
    "whole": "whole process",
}


class ReportError(DataError):
    """The report cannot be made; one line for the CLI. (A missing or unusable database is
    the store's :class:`~harvester.records.RecordsError`, a ``DataError`` too.)"""


def stage_obstacles(record: AttemptRecord) -> dict[str, int]:
    """Occupied blocks per stage of one attempt: from its stored occupancy, else from the
    counts stored with its stage records."""
    if record.occupancy is not None:
        occ = np.asarray(record.occupancy, dtype=bool)
        if occ.shape == (4, 3, 3):
            return roi_stage_obstacles(occ)
    return {s: (record.stages[s].obstacles if s in record.stages else 0) for s in STAGES}


def phase_times(record: AttemptRecord) -> dict[str, float] | None:
    """Seconds per phase of one attempt (its ``whole`` record's ``phases``); ``None`` for a
    record without them (made before they were kept, or not finished)."""
    whole = record.stages.get("whole")
    detail = None if whole is None else whole.detail
    raw = detail.get("phases") if isinstance(detail, dict) else None
    if not isinstance(raw, dict):
        return None
    out = {}
    for name, value in raw.items():
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if name in PHASES and number and math.isfinite(value) and value >= 0:
            out[name] = float(value)
    return out


def phase_means(
    attempts: Iterable[tuple[bool, dict[str, float] | None]],
) -> dict[str, Any]:
    """The time budget of ``(success, phases)`` pairs: for ``"success"`` and ``"failure"``,
    ``attempts`` (those with phases) and the mean seconds of each phase and their ``total``
    (a phase an attempt did not go through counts 0 s; ``None`` without attempts)."""
    groups: dict[str, list[dict[str, float]]] = {"success": [], "failure": []}
    for success, phases in attempts:
        if phases is not None:
            groups["success" if success else "failure"].append(phases)
    out: dict[str, Any] = {}
    for case, group in groups.items():
        means = {p: _mean([g.get(p, 0.0) for g in group]) for p in PHASES}
        means["total"] = _mean([sum(g.get(p, 0.0) for p in PHASES) for g in group])
        out[case] = {"attempts": len(group), "mean_s": means}
    return out


def format_phases(budget: dict[str, Any], indent: str = "  ") -> list[str]:
    """The time budget as text lines: one row per phase, failure and success columns."""
    f, s = budget["failure"], budget["success"]
    lines = [f"{indent}{'phase, s':<26s} {'failure cases':>14s} {'success cases':>14s}"]
    for name in (*PHASES, "total"):
        lines.append(f"{indent}{name:<26s} {_num(f['mean_s'][name], '.2f'):>14s} "
                     f"{_num(s['mean_s'][name], '.2f'):>14s}")
    lines.append(f"{indent}{'attempts':<26s} {f['attempts']:>14d} {s['attempts']:>14d}")
    return lines


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _rate(successes: int, attempts: int) -> dict[str, Any]:
    """A success rate with its 95 % Wilson interval (``lo``, ``hi``; ``None`` with the rate
    when there were no attempts)."""
    ci = wilson(successes, attempts)
    return {
        "attempts": attempts,
        "successes": successes,
        "rate": successes / attempts if attempts else None,
        "lo": None if ci is None else ci[0],
        "hi": None if ci is None else ci[1],
    }


def compute(records: Iterable[AttemptRecord]) -> dict[str, Any]:
    """The report as plain data (the ``--json`` object)."""
    records = list(records)
    finished = [r for r in records if r.outcome in (Outcome.SUCCESS, Outcome.FAILURE)]
    obstacles = {r.id: stage_obstacles(r) for r in finished}

    rates: dict[str, dict[str, Any]] = {}
    table1: dict[str, dict[str, float | None]] = {}
    for stage in STAGES:
        # attempts with obstacles in the stage that reached it (an attempt that failed
        # earlier has no result here: the paper's "independent stage", sec. 3.3.2)
        with_obstacles = [r for r in finished if obstacles[r.id][stage] > 0 and stage in r.stages]
        ok = [r for r in with_obstacles if r.stages[stage].outcome is Outcome.SUCCESS]
        ok_ids = {r.id for r in ok}
        rates[stage] = _rate(len(ok), len(with_obstacles))
        table1[stage] = {
            "failure": _mean(
                [obstacles[r.id][stage] for r in with_obstacles if r.id not in ok_ids]
            ),
            "success": _mean([obstacles[r.id][stage] for r in ok]),
        }
    picked = [r for r in finished if r.outcome is Outcome.SUCCESS]
    failed = [r for r in finished if r.outcome is Outcome.FAILURE]
    rates["whole"] = _rate(len(picked), len(finished))
    table1["whole"] = {
        "failure": _mean([sum(obstacles[r.id].values()) for r in failed]),
        "success": _mean([sum(obstacles[r.id].values()) for r in picked]),
    }

    def times(rs: list[AttemptRecord]) -> float | None:
        return _mean([r.manipulation_time_s for r in rs if r.manipulation_time_s is not None])

    reasons: dict[str, dict[str, Any]] = {}
    for stage in FAILURE_STAGES:
        in_stage = [r for r in failed if (r.failure_stage or "whole") == stage]
        counts = Counter(r.failure_reason or "unknown" for r in in_stage)
        reasons[stage] = {
            "failures": len(in_stage),
            "reasons": {
                name: {
                    "count": n,
                    "share": n / len(in_stage),
                    "paper_category": paper_category(name),
                }
                for name, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
            },
        }
    unfinished = Counter(
        r.outcome.value for r in records if r.outcome not in (Outcome.SUCCESS, Outcome.FAILURE)
    )
    return {
        "schema": REPORT_SCHEMA,
        "attempts": len(finished),
        "successes": len(picked),
        "interrupted": unfinished.get(Outcome.INTERRUPTED.value, 0),
        "in_progress": unfinished.get(Outcome.IN_PROGRESS.value, 0),
        "runs": len({r.run_id for r in records}),
        "success_rates": rates,
        "mean_obstacles": table1,
        "mean_manipulation_time_s": {"failure": times(failed), "success": times(picked)},
        "mean_phase_time_s": phase_means(
            (r.outcome is Outcome.SUCCESS, phase_times(r)) for r in finished),
        "failure_reasons": reasons,
    }


#: Finger openings (fraction of fully open) that split fingers that stopped on something:
#: at or above the first, a body about a berry's size between them; below the second, a
#: stem, a peduncle or a small flower; between, a body beside the target.
WIDE_OPENING, NARROW_OPENING = 0.5, 0.2


def _evidence(record: AttemptRecord) -> dict[str, Any]:
    whole = record.stages.get("whole")
    detail = None if whole is None else whole.detail
    raw = detail.get("evidence") if isinstance(detail, dict) else None
    return raw if isinstance(raw, dict) else {}


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def failure_mechanism(record: AttemptRecord) -> str:
    """How a failed attempt went wrong, from what its record keeps: the reason, what the
    gripper read when it was aborted (``evidence``, :attr:`states.context.Attempt.evidence`)
    and the plan (which stages pushed or dragged) with the target's occupied blocks.

    Fingers that stopped are split by how far open they stopped (:data:`WIDE_OPENING`,
    :data:`NARROW_OPENING`) and by the top layer: obstacles in layer 1 with no drag
    planned (its central block free, so the paper drags nothing) point at the top;
    after a drag, at what the drag left. Other reasons keep their name, with what the
    record adds (a target the push moved, a body off-centre). Records made before the
    evidence was kept give the reason alone."""
    reason = record.failure_reason or "unknown"
    abort = _evidence(record).get("abort")
    abort = abort if isinstance(abort, dict) else {}
    plan = record.plan if isinstance(record.plan, dict) else {}
    dragged = isinstance(plan.get("top"), dict) and bool(plan["top"])
    occupancy = None
    if record.occupancy is not None:
        occ = np.asarray(record.occupancy, dtype=bool)
        occupancy = occ if occ.shape == (4, 3, 3) else None
    if reason == FailureReason.FINGERS_NOT_CLOSED.value:
        opening = _number(abort.get("opening"))
        if opening is None:
            size = "fingers stopped"
        elif opening >= WIDE_OPENING:
            size = "fingers stopped wide open (a berry-sized body between them)"
        elif opening >= NARROW_OPENING:
            size = "fingers stopped half closed (a body beside the target)"
        else:
            size = "fingers stopped nearly closed (a stem, peduncle or small flower)"
        if dragged:
            return f"{size}; after a drag"
        if occupancy is not None and occupancy[0].any():
            return f"{size}; layer 1 occupied, no drag planned"
        return f"{size}; layer 1 free"
    if reason == FailureReason.BERRY_NOT_ENTERED.value:
        bottom = record.stages.get("bottom")
        moved = bottom.detail.get("realigned_mm") if bottom and bottom.detail else None
        moved = _number(moved)
        if moved is not None and moved > 10.0:
            return "berry not in the cup; the push moved the target more than 10 mm"
        return "berry not in the cup at the central stage's end"
    if reason == FailureReason.OBSTACLE_CAPTURED.value:
        return "a body off-centre in the cup while rising"
    if reason == FailureReason.BERRY_LOST.value:
        where = "during the retreat" if record.failure_stage == "whole" else "before the cut"
        return f"berry lost {where}"
    return reason


def mechanisms(records: Iterable[AttemptRecord], examples: int = 5) -> list[dict[str, Any]]:
    """The failed finished attempts grouped by :func:`failure_mechanism`, most frequent
    first: each group's mechanism, count, share of the failures, stages and the first
    ``examples`` attempt ids."""
    failed = [r for r in records if r.outcome is Outcome.FAILURE]
    groups: dict[str, list[AttemptRecord]] = {}
    for r in failed:
        groups.setdefault(failure_mechanism(r), []).append(r)
    out = []
    for name, rs in sorted(groups.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        out.append({
            "mechanism": name,
            "count": len(rs),
            "share": len(rs) / len(failed),
            "stages": dict(sorted(Counter(r.failure_stage or "whole" for r in rs).items())),
            "attempts": [r.id for r in rs[:examples]],
        })
    return out


def format_mechanisms(groups: list[dict[str, Any]]) -> str:
    """The ``--failures`` table for a person."""
    out = ["Failures by mechanism (from the gripper's readings when each attempt was "
           "aborted, the plan and the occupied blocks)"]
    if not groups:
        out.append("  (no failures)")
    for g in groups:
        stages = ", ".join(f"{s} {n}" for s, n in g["stages"].items())
        ids = ", ".join(str(i) for i in g["attempts"])
        out.append(f"  {g['count']:>5d} {100 * g['share']:>6.1f} %  {g['mechanism']}")
        out.append(f"  {'':>14s}stages: {stages}; attempts {ids}")
    return "\n".join(out)


def paper_category(name: str) -> str | None:
    """The paper's Table 2 category (``"<stage>.<n>"``) of a failure reason name, if any."""
    try:
        return FailureReason(name).paper_category
    except ValueError:
        return None


def load(db: str | Path, runs: list[int] | None = None) -> list[AttemptRecord]:
    """The attempt records of ``db`` (of the given runs only, if any), read without
    writing to it; a missing or unusable database is a ``RecordsError`` naming it."""
    with AttemptStore(db, readonly=True) as store:
        records = store.attempts()
    if runs:
        records = [r for r in records if r.run_id in set(runs)]
    return records


def _pct(rate: float | None) -> str:
    return "-" if rate is None else f"{100 * rate:.1f} %"


def _num(value: float | None, fmt: str = ".1f") -> str:
    return "-" if value is None else format(value, fmt)


def format_report(rep: dict[str, Any], title: str = "harvest report") -> str:
    """The report for a person: the three tables, laid out like the paper's."""
    out = [title, "=" * len(title)]
    extra = []
    if rep["interrupted"]:
        extra.append(f"{rep['interrupted']} interrupted")
    if rep["in_progress"]:
        extra.append(f"{rep['in_progress']} in progress")
    out.append(
        f"{rep['attempts']} finished attempts in {rep['runs']} runs"
        + (f" ({', '.join(extra)}: not counted)" if extra else "")
    )
    out.append("")
    out.append("Success rates (Fig. 12; a stage counts the attempts with obstacles in it "
               "that reached it)")
    out.append(
        f"  {'stage':<16s} {'successes':>9s} {'attempts':>9s} {'rate':>9s} {'95 % interval':>15s}"
    )
    for stage in (*STAGES, "whole"):
        s = rep["success_rates"][stage]
        out.append(
            f"  {STAGE_TITLES[stage]:<16s} {s['successes']:>9d} {s['attempts']:>9d} "
            f"{_pct(s['rate']):>9s} {interval_text(s['successes'], s['attempts']):>15s}"
        )
    out.append("")
    out.append("Average number of obstacles and manipulation time (Table 1)")
    out.append(f"  {'':<26s} {'failure cases':>14s} {'success cases':>14s}")
    for stage in (*STAGES, "whole"):
        m = rep["mean_obstacles"][stage]
        out.append(
            f"  {'obstacles, ' + STAGE_TITLES[stage]:<26s} "
            f"{_num(m['failure']):>14s} {_num(m['success']):>14s}"
        )
    t = rep["mean_manipulation_time_s"]
    out.append(
        f"  {'manipulation time, s':<26s} {_num(t['failure']):>14s} {_num(t['success']):>14s}"
    )
    out.append("")
    out.append("Time per phase (mean seconds per attempt; detect counts from the attempt "
               "before)")
    out.extend(format_phases(rep["mean_phase_time_s"]))
    out.append("")
    out.append("Failure reasons by stage (Table 2)")
    any_failure = False
    for stage in FAILURE_STAGES:
        r = rep["failure_reasons"][stage]
        if not r["failures"]:
            continue
        any_failure = True
        plural = "failure" if r["failures"] == 1 else "failures"
        out.append(f"  {STAGE_TITLES[stage]} ({r['failures']} {plural})")
        for name, v in r["reasons"].items():
            cat = f"  [paper {v['paper_category']}]" if v["paper_category"] else ""
            out.append(f"    {name:<22s} {v['count']:>5d} {100 * v['share']:>7.1f} %{cat}")
    if not any_failure:
        out.append("  (no failures)")
    return "\n".join(out)


def draw_success_rates(rep: dict[str, Any], path: str | Path, title: str | None = None) -> Path:
    """The success rates as a bar chart (PNG), like the paper's Fig. 12: each bar with its
    95 % Wilson interval and the number of attempts it stands on."""
    from harvester.app.charts import png_figure, rate_bars

    stages = (*STAGES, "whole")
    labels = [STAGE_TITLES[s] for s in stages]
    counts = [
        (rep["success_rates"][s]["successes"], rep["success_rates"][s]["attempts"])
        for s in stages
    ]
    with png_figure(path, (6.4, 4.0)) as fig:
        ax = fig.subplots()
        rate_bars(ax, range(len(stages)), counts, 0.8,
                  colour=["#6a9f58", "#4f7fb0", "#c0504d", "#7f6084"], fontsize=9)
        ax.set_xticks(range(len(stages)), labels)
        ax.set_ylim(0, 115)
        ax.set_ylabel("success rate (%)")
        ax.set_title(title or f"Success rates ({rep['attempts']} attempts; 95 % intervals)")
        ax.spines[["top", "right"]].set_visible(False)
    return Path(path)


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


def add_subcommands(sub: Any) -> None:
    from harvester.app.cli.options import add_config, add_db, add_int

    p = sub.add_parser(
        "report",
        help="the paper's tables (Fig. 12, Tables 1 and 2) from the attempt records",
    )
    add_config(p)
    add_db(p)
    add_int(p, "--run", many=True, help="only this run (repeatable)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--failures", action="store_true",
                   help="also group the failures by mechanism (what the gripper read when "
                   "each was aborted, the plan, the occupied blocks)")
    p.add_argument("--png", metavar="FILE", help="also draw the success rates as a bar chart")
    p.add_argument(
        "--html",
        metavar="FILE",
        help="also write the report as one self-contained page (tables, chart, every attempt "
        "with its pictures)",
    )
    p.set_defaults(func=_report_command)


def _report_command(args: Any, config: Any) -> int:
    import json

    from harvester.app.cli.options import output_file

    records = load(args.db, args.run)
    png = output_file(args.png, "--png") if args.png else None
    page = output_file(args.html, "--html") if args.html else None
    rep = compute(records)
    groups = mechanisms(records) if args.failures else None
    if groups is not None:
        rep["failure_mechanisms"] = groups
    if args.json:
        print(json.dumps(rep, sort_keys=True))
    else:
        print(format_report(rep, f"harvest report: {args.db}"))
        if groups is not None:
            print("\n" + format_mechanisms(groups))
    if png is not None:
        path = draw_success_rates(rep, png)
        if not args.json:
            print(f"\nsuccess-rate chart: {path}")
    if page is not None:
        from harvester.app.html_report import write_report

        path = write_report(args.db, records, rep, page)
        if not args.json:
            print(f"\nreport page: {path}")
    return 0
