"""The simulator against the paper's field figures (``harvester evaluate --validate``).

Pure functions of the scored attempts, ``{(cultivar, policy): [AttemptResult, ...]}``.
The paper used only targets with obstacles (sec. 3.3.2), so here the whole-process rate
and the Table 1 means count only the attempts with at least one obstacle in total; a
stage's rate counts the attempts with obstacles in that stage that reached it
(:func:`~harvester.app.evaluation.harvest.stage_attempts`, as
:func:`~harvester.app.evaluation.harvest.aggregate` does), and a stage's Table 1 means
the same attempts, split by that stage's outcome. Every figure is in the paper's unit:
rates in percent, obstacles as counts, times in seconds.

``murano``/``none`` is the calibration setting (its tolerances:
:data:`~harvester.app.evaluation.field.CALIBRATION_TOLERANCES`); the ``paper`` policy's
rows are predictions, checked by whether the field rate lies inside the simulated rate's
95 % Wilson interval.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from harvester.app.evaluation.field import (
    CALIBRATION_SETTING,
    CALIBRATION_TOLERANCES,
    CASES,
    FIELD_ATTEMPTS,
    field_figures,
    is_rate,
    tolerance,
)
from harvester.app.evaluation.grading import GRADING_TEXT, GRADING_VERSION
from harvester.app.evaluation.harvest import STAGES, AttemptResult, stage_attempts
from harvester.app.stats import wilson
from harvester.config import Config

#: Seeds below this one are the calibration's; a validation uses fresh ones.
CALIBRATION_SEEDS_BELOW = 10_000

#: The first seed of ``--validate`` (the first one the calibration never used).
VALIDATION_FIRST_SEED = 10_001

#: What ``--validate`` runs: cultivar -> policies.
VALIDATION_RUNS: dict[str, tuple[str, ...]] = {
    "murano": ("none", "paper"),
    "malling_centenary": ("none", "paper"),
}

def field_controller(config: Config) -> Config:
    """``config`` with the controller settings the simulator was calibrated with (the
    controller of simulator version 4's calibration, the closest to the paper's field
    robot): the berry must be seen by the IR sensors wherever the controller checks it,
    the fingers close 20 mm above the target, they are 30 % open during a drag, the
    travel to a target stops below its entry point and rises straight, and the arm goes
    straight down after the cut (no release of the fingers there first).
    ``--validate`` checks the simulator, not the controller, so it runs this controller
    whatever the defaults are; a better controller is measured by ``evaluate`` without
    ``--validate``."""
    return replace(
        config,
        harvest=replace(config.harvest, presence_check="always", rise_on_the_way=False,
                        release_before_descent="never"),
        separation=replace(config.separation, swallow_rise=FIELD_SWALLOW_RISE,
                           drag_opening=FIELD_DRAG_OPENING),
    )


#: The swallow rise [m] and the finger opening during a drag of :func:`field_controller`.
FIELD_SWALLOW_RISE, FIELD_DRAG_OPENING = 0.020, 0.3

#: Policies whose rows are predictions (not calibrated).
PREDICTION_POLICIES: tuple[str, ...] = ("paper",)

#: Slack for a simulated value exactly on a tolerance's edge (float rounding).
_EPS = 1e-9

Attempts = Mapping[tuple[str, str], Sequence[AttemptResult]]


@dataclass(frozen=True)
class Measured:
    """A simulated figure: its value (``None`` without attempts), the attempts it stands
    on and, for a rate, its successes."""

    value: float | None
    n: int
    k: int | None = None


@dataclass(frozen=True)
class ValidationRow:
    """One field figure beside its simulated value."""

    cultivar: str
    policy: str
    figure: str
    field: float
    sim: float | None
    k: int | None  # successes (rates only)
    n: int  # attempts the simulated value stands on
    interval: tuple[float, float] | None  # 95 % Wilson interval in percent (rates only)
    tolerance: float | None  # calibration targets only
    holds: bool | None  # |sim - field| <= tolerance (calibration targets only)
    field_in_interval: bool | None  # prediction rates only


@dataclass(frozen=True)
class SettingCount:
    """How many attempts a setting had, and how many with at least one obstacle."""

    cultivar: str
    policy: str
    attempts: int
    with_obstacles: int


@dataclass(frozen=True)
class ValidationReport:
    rows: tuple[ValidationRow, ...]
    calibration_holds: bool
    failing: tuple[str, ...]  # the calibration targets that do not hold
    simulator: dict[str, Any]  # sim_drivers.version.describe()
    seeds: tuple[int, ...]
    counts: tuple[SettingCount, ...]


def with_obstacles(attempts: Sequence[AttemptResult]) -> list[AttemptResult]:
    """The attempts with at least one obstacle in total (the paper's test targets)."""
    return [a for a in attempts if sum(a.obstacles.values()) > 0]


def _rate(k: int, n: int) -> Measured:
    return Measured(100 * k / n if n else None, n, k)


def _mean(values: list[float]) -> Measured:
    return Measured(float(np.mean(values)) if values else None, len(values))


def _split(prefix: str, cases: Sequence[tuple[bool, float]]) -> dict[str, Measured]:
    """``{prefix_failure: mean, prefix_success: mean}`` of ``(succeeded, value)`` pairs."""
    return {f"{prefix}_{case}": _mean([v for ok, v in cases if ok == (case == "success")])
            for case in CASES}


def sim_figures(attempts: Sequence[AttemptResult]) -> dict[str, Measured]:
    """Every figure of :func:`~harvester.app.evaluation.field.field_figures`, simulated,
    for one setting."""
    out: dict[str, Measured] = {}
    for s in STAGES:
        there = [(a.stage_success[s], float(a.obstacles[s]))
                 for a in stage_attempts(attempts, s)]
        out[f"success_{s}"] = _rate(sum(ok for ok, _ in there), len(there))
        out.update(_split(f"obstacles_{s}", there))
    tested = with_obstacles(attempts)
    out["success_whole"] = _rate(sum(a.success for a in tested), len(tested))
    out.update(_split("obstacles_whole",
                      [(a.success, float(sum(a.obstacles.values()))) for a in tested]))
    out.update(_split("manipulation_time_s",
                      [(a.success, a.manipulation_time_s) for a in tested]))
    return out


def _interval(m: Measured) -> tuple[float, float] | None:
    ci = None if m.k is None else wilson(m.k, m.n)
    return None if ci is None else (100 * ci[0], 100 * ci[1])


def compare(cultivar: str, policy: str, figure: str, field_value: float,
            m: Measured) -> ValidationRow:
    """One figure's row: the tolerance check for a calibration target, the interval
    check for a prediction rate."""
    tol = tolerance(cultivar, policy, figure)
    holds = None if tol is None else (m.value is not None
                                      and abs(m.value - field_value) <= tol + _EPS)
    ci = _interval(m)
    inside = None
    if policy in PREDICTION_POLICIES and ci is not None:
        inside = ci[0] <= field_value <= ci[1]
    return ValidationRow(cultivar, policy, figure, field_value, m.value, m.k, m.n, ci,
                         tol, holds, inside)


def _failing(rows: Sequence[ValidationRow]) -> tuple[str, ...]:
    """The calibration targets without a row that holds."""
    cultivar, policy = CALIBRATION_SETTING
    held = {r.figure for r in rows if (r.cultivar, r.policy) == CALIBRATION_SETTING
            and r.holds}
    return tuple(f"{cultivar}/{policy} {f}" for f in CALIBRATION_TOLERANCES
                 if f not in held)


def validate(attempts: Attempts, seeds: Sequence[int],
             simulator: dict[str, Any] | None = None) -> ValidationReport:
    """Every field figure of every setting in ``attempts`` beside its simulated value.
    ``simulator`` defaults to :func:`sim_drivers.version.describe`."""
    if simulator is None:
        from sim_drivers.version import describe

        simulator = describe()
    rows: list[ValidationRow] = []
    counts: list[SettingCount] = []
    for (cultivar, policy), got in attempts.items():
        counts.append(SettingCount(cultivar, policy, len(got), len(with_obstacles(got))))
        sim = sim_figures(got)
        for figure, value in field_figures(cultivar, policy).items():
            rows.append(compare(cultivar, policy, figure, value, sim[figure]))
    failing = _failing(rows)
    return ValidationReport(tuple(rows), not failing, failing, dict(simulator),
                            tuple(int(s) for s in seeds), tuple(counts))


# --------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------


def _unit(figure: str) -> str:
    if is_rate(figure):
        return " %"
    return " s" if figure.startswith("manipulation_time_s") else ""


def _value(x: float | None, figure: str) -> str:
    return "-" if x is None else f"{x:.1f}{_unit(figure)}"


def _yes(x: bool | None) -> str:
    return "-" if x is None else ("yes" if x else "no")


def _cells(r: ValidationRow) -> list[str]:
    counts = f"{r.k}/{r.n}" if r.k is not None else f"n={r.n}"
    ci = "-" if r.interval is None else f"{r.interval[0]:.1f}-{r.interval[1]:.1f} %"
    tol = "-" if r.tolerance is None else f"±{r.tolerance:g}"
    return [r.cultivar, r.policy, r.figure, _value(r.field, r.figure), _value(r.sim, r.figure),
            counts, ci, tol, _yes(r.holds), _yes(r.field_in_interval)]


def _seeds_text(seeds: Sequence[int]) -> str:
    if not seeds:
        return "no seeds"
    text = f"seeds {seeds[0]}..{seeds[-1]}"
    if min(seeds) < CALIBRATION_SEEDS_BELOW:
        text += f" (not fresh: seeds below {CALIBRATION_SEEDS_BELOW} are the calibration's)"
    return text


def verdict(report: ValidationReport) -> str:
    """``"calibration tolerances hold"`` or ``"calibration tolerances do not hold: ..."``."""
    if report.calibration_holds:
        return "calibration tolerances hold"
    return "calibration tolerances do not hold: " + ", ".join(report.failing)


def format_validation(report: ValidationReport) -> str:
    """The rows as a markdown table, with what they count, and the one-line verdict."""
    sim = report.simulator
    counted = "; ".join(f"{c.cultivar}/{c.policy} n={c.with_obstacles} of {c.attempts}"
                        for c in report.counts)
    head = ["cultivar", "policy", "figure", "field", "sim", "sim k/n", "sim 95 % interval",
            "tolerance", "holds", "field in interval"]
    lines = [
        f"Validation of the simulator (version {sim['version']}, parameters "
        f"{sim['digest']}) against the paper's field figures (Xiong, Ge, From 2020, "
        f"Fig. 12 and Table 1; {FIELD_ATTEMPTS} field attempts per setting), on "
        f"{len(report.seeds)} scenes per setting, {_seeds_text(report.seeds)}; "
        f"{GRADING_TEXT}. Simulation results; the paper's are field results.",
        "The paper used only targets with obstacles: the whole-process rate and the "
        "Table 1 means count only the attempts with at least one obstacle "
        f"({counted}); a stage's rate and means count the attempts with obstacles in "
        "that stage that reached it. Tolerances are calibration targets "
        f"({'/'.join(CALIBRATION_SETTING)}); 'field in interval' checks the "
        "predictions (policy paper).",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
        *("| " + " | ".join(_cells(r)) + " |" for r in report.rows),
        "",
        f"Verdict: {verdict(report)}.",
    ]
    return "\n".join(lines)


def to_json(report: ValidationReport) -> dict[str, Any]:
    """The report as plain data (``validation.json``)."""
    return {
        "schema": 1,
        "note": "simulation results against the paper's field results",
        "simulator": report.simulator,
        "grading": GRADING_VERSION,
        "seeds": list(report.seeds),
        "field_attempts": FIELD_ATTEMPTS,
        "counts": [asdict(c) for c in report.counts],
        "calibration_setting": list(CALIBRATION_SETTING),
        "calibration_holds": report.calibration_holds,
        "failing": list(report.failing),
        "verdict": verdict(report),
        "rows": [asdict(r) for r in report.rows],
    }
