"""The paper's field comparison, reproduced in simulation: policies side by side on the
same seeded scenes (``harvester evaluate``).

Each (scene, policy) pair is one harvest of the whole plant section (``run_harvest`` on the
``sim`` backend, as ``harvester run`` does), in its own worker process. What is scored comes
from the attempt records, plus the simulator's ground truth for damage: per attempt, the
non-target berries the gripper hit harder than :data:`sim_drivers.truth.DAMAGE_FORCE`.

Rates follow the paper (sec. 3.3.2): a stage's success rate counts only the attempts with
obstacles in that stage; the whole-process rate counts every attempt. These are simulation
results; the paper's (:data:`PAPER_FIGURES`) are field results.
"""

from __future__ import annotations

import tempfile
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harvester.config import Config
from harvester.stages import SEPARATION_STAGES

STAGES = SEPARATION_STAGES

#: Published field figures (Xiong, Ge, From 2020, sec. 3.3.2): success rates in percent;
#: ``None`` where the paper gives the figure only as a bar in Fig. 12.
PAPER_FIGURES: dict[str, dict[str, dict[str, float | None]]] = {
    "murano": {
        "paper": {"bottom": None, "central": 70.0, "top": 75.5, "whole": 45.6},
        "none": {"bottom": None, "central": 52.8, "top": 42.3, "whole": 22.2},
    },
    "malling_centenary": {
        "paper": {"bottom": None, "central": None, "top": None, "whole": 65.1},
        "none": {"bottom": None, "central": None, "top": None, "whole": None},
    },
}


@dataclass(frozen=True)
class AttemptResult:
    """One attempt, as scored."""

    seed: int
    policy: str
    success: bool
    failure_reason: str | None
    failure_stage: str | None
    obstacles: dict[str, int]  # per stage
    stage_success: dict[str, bool]  # per stage, where it has an outcome
    manipulation_time_s: float
    damaged: int  # non-target berries hit harder than the damage threshold


@dataclass(frozen=True)
class SceneJob:
    cultivar: str
    seed: int
    policy: str
    config: Config


def _run_scene(job: SceneJob) -> list[AttemptResult]:
    """One harvest (in a worker process); its attempts, scored."""
    import sys

    from harvester.app.compose import run_harvest
    from harvester.logs import configure_logging
    from harvester.records import AttemptStore, Outcome

    config = job.config
    configure_logging(config.logging.format, "warning", sys.stderr)  # stdout is the report
    damage: dict[int, int] = {}
    current: dict[str, Any] = {}

    def close_attempt(robot: Any) -> None:
        if "record" in current:
            damage[current.pop("record")] = len(robot.truth.damaged(current.pop("target")))

    def on_enter(state: str, ctx: Any) -> None:
        robot = ctx.devices.simulator
        if state == "align" and ctx.attempt is not None:
            close_attempt(robot)
            pos = robot.truth.berry_positions()
            centre = ctx.attempt.target.centre
            current["target"] = min(pos, key=lambda i: float(np.linalg.norm(pos[i] - centre)))
            current["record"] = ctx.attempt.record_id
            robot.truth.reset_hits()
        elif state in ("detect", "fault"):
            close_attempt(robot)

    with tempfile.TemporaryDirectory(prefix="harvester-eval-") as tmp:
        db = Path(tmp) / "attempts.db"
        summary = run_harvest(
            config, backend="sim", policy=job.policy, db=db,
            options={"seed": job.seed, "cultivar": job.cultivar}, on_enter=on_enter,
        )
        with AttemptStore(db, readonly=True) as store:
            records = store.attempts(summary["run_id"])
    out = []
    for rec in records:
        out.append(AttemptResult(
            seed=job.seed,
            policy=job.policy,
            success=rec.outcome is Outcome.SUCCESS,
            failure_reason=rec.failure_reason,
            failure_stage=rec.failure_stage,
            obstacles={s: rec.stages[s].obstacles if s in rec.stages else 0 for s in STAGES},
            stage_success={s: rec.stages[s].outcome is Outcome.SUCCESS
                           for s in STAGES if s in rec.stages},
            manipulation_time_s=float(rec.manipulation_time_s or 0.0),
            damaged=damage.get(rec.id, 0),
        ))
    return out


def run_evaluation(
    cultivar: str,
    seeds: Sequence[int],
    policies: Sequence[str],
    config: Config,
    workers: int = 1,
    progress: Callable[[SceneJob, list[AttemptResult]], None] | None = None,
) -> dict[str, list[AttemptResult]]:
    """Every policy on every seed; the scored attempts per policy (in seed order).
    ``progress`` is called as each scene finishes."""
    jobs = [SceneJob(cultivar, int(s), p, config) for p in policies for s in seeds]
    results: list[list[AttemptResult]] = []

    def done(job: SceneJob, attempts: list[AttemptResult]) -> None:
        results.append(attempts)
        if progress is not None:
            progress(job, attempts)

    if workers <= 1:
        for job in jobs:
            done(job, _run_scene(job))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for job, attempts in zip(jobs, pool.map(_run_scene, jobs), strict=True):
                done(job, attempts)
    out: dict[str, list[AttemptResult]] = {p: [] for p in policies}
    for job, attempts in zip(jobs, results, strict=True):
        out[job.policy].extend(attempts)
    return out


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def aggregate(attempts: list[AttemptResult]) -> dict[str, Any]:
    """The paper's figures for one policy: Fig. 12 (success per stage and whole), Table 1
    (obstacles and manipulation time for success and failure cases), Table 2 (failure
    reasons by stage), and the damage per attempt."""
    n = len(attempts)
    ok = [a for a in attempts if a.success]
    bad = [a for a in attempts if not a.success]
    stages = {}
    for s in STAGES:
        with_obs = [a for a in attempts if a.obstacles[s] > 0]
        wins = sum(a.stage_success.get(s, False) for a in with_obs)
        stages[s] = {"attempts": len(with_obs), "successes": wins,
                     "success_rate": wins / len(with_obs) if with_obs else None}
    reasons: dict[str, dict[str, int]] = {}
    for a in bad:
        stage = a.failure_stage or "whole"
        reasons.setdefault(stage, Counter())[a.failure_reason or "unknown"] += 1  # type: ignore[index]
    obstacles = {
        case: {s: _mean([float(a.obstacles[s]) for a in group]) for s in STAGES}
        for case, group in (("success", ok), ("failure", bad))
    }
    for case, group in (("success", ok), ("failure", bad)):
        obstacles[case]["whole"] = _mean([float(sum(a.obstacles.values())) for a in group])
    return {
        "attempts": n,
        "successes": len(ok),
        "success_rate": len(ok) / n if n else 0.0,
        "stages": stages,
        "mean_obstacles": obstacles,
        "mean_manipulation_time_s": {"success": _mean([a.manipulation_time_s for a in ok]),
                                     "failure": _mean([a.manipulation_time_s for a in bad])},
        "failure_reasons": {k: dict(sorted(v.items())) for k, v in sorted(reasons.items())},
        "damaged_per_attempt": (sum(a.damaged for a in attempts) / n) if n else 0.0,
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def format_comparison(cultivar: str, seeds: Sequence[int],
                      figures: dict[str, dict[str, Any]]) -> str:
    """The policies side by side, with the paper's field figures."""
    policies = list(figures)
    paper = PAPER_FIGURES.get(cultivar, {})
    head = "| figure | " + " | ".join(
        f"{p} (sim)" + (f" | {p} (paper, field)" if p in paper else "") for p in policies) + " |"
    cols = head.count("|") - 1
    lines = [
        f"Simulated harvest of {len(seeds)} seeded {cultivar} scenes "
        f"(seeds {seeds[0]}..{seeds[-1]}). These are simulation results; the paper's "
        "figures are field results (Xiong, Ge, From 2020, sec. 3.3).",
        "",
        head,
        "|" + "---|" * cols,
    ]

    def row(name: str, sim: list[str], field: list[str | None]) -> None:
        cells = []
        for p, v, f in zip(policies, sim, field, strict=True):
            cells.append(v)
            if p in paper:
                cells.append("-" if f is None else f)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")

    for s in STAGES:
        row(
            f"{s} success (attempts with obstacles there)",
            [f"{_pct(figures[p]['stages'][s]['success_rate'])} "
             f"({figures[p]['stages'][s]['successes']}/{figures[p]['stages'][s]['attempts']})"
             for p in policies],
            [None if paper.get(p, {}).get(s) is None else f"{paper[p][s]:.1f} %"
             for p in policies],
        )
    row("whole-process success",
        [f"{_pct(figures[p]['success_rate'])} ({figures[p]['successes']}/"
         f"{figures[p]['attempts']})" for p in policies],
        [None if paper.get(p, {}).get("whole") is None else f"{paper[p]['whole']:.1f} %"
         for p in policies])
    for case in ("success", "failure"):
        row(f"mean obstacles, {case} cases",
            [_num(figures[p]["mean_obstacles"][case]["whole"]) for p in policies],
            [None] * len(policies))
        row(f"mean manipulation time, {case} cases",
            [_num(figures[p]["mean_manipulation_time_s"][case], " s") for p in policies],
            [None] * len(policies))
    row("damaged non-target berries per attempt",
        [f"{figures[p]['damaged_per_attempt']:.2f}" for p in policies], [None] * len(policies))
    lines.append("")
    lines.append("Failure reasons by stage:")
    for p in policies:
        parts = [f"{stage}: " + ", ".join(f"{k} x{v}" for k, v in r.items())
                 for stage, r in figures[p]["failure_reasons"].items()]
        lines.append(f"  {p}: " + ("; ".join(parts) if parts else "none"))
    return "\n".join(lines)


def _num(x: float | None, unit: str = "") -> str:
    return "-" if x is None else f"{x:.1f}{unit}"


def to_json(cultivar: str, seeds: Sequence[int], config: Config,
            attempts: dict[str, list[AttemptResult]]) -> dict[str, Any]:
    """Everything needed to repeat and re-score the run."""
    from harvester.config import config_to_toml

    return {
        "schema": 1,
        "note": "simulation results; the paper's figures are field results",
        "cultivar": cultivar,
        "seeds": [int(s) for s in seeds],
        "config": config_to_toml(config),
        "figures": {p: aggregate(a) for p, a in attempts.items()},
        "paper_figures": PAPER_FIGURES.get(cultivar),
        "attempts": {p: [asdict(x) for x in a] for p, a in attempts.items()},
    }


def draw_comparison(cultivar: str, figures: dict[str, dict[str, Any]], path: str | Path) -> Path:
    """Success rates per stage and whole process, policy by policy, beside the paper's
    field figures where it gives them (hatched), like its Fig. 12 (PNG)."""
    from harvester.app.charts import png_figure

    groups = (*STAGES, "whole")
    labels = ["bottom layer", "central layers", "top layer", "whole process"]
    paper = PAPER_FIGURES.get(cultivar, {})
    series: list[tuple[str, list[float | None], bool]] = []
    for p, f in figures.items():
        sim = [f["stages"][s]["success_rate"] for s in STAGES] + [f["success_rate"]]
        series.append((f"{p} (simulation)", sim, False))
        if p in paper:
            field = [None if paper[p].get(s) is None else paper[p][s] / 100 for s in groups]
            series.append((f"{p} (paper, field)", field, True))
    width = 0.8 / max(1, len(series))
    colours = ["#c0504d", "#4f7fb0", "#6a9f58", "#7f6084"]
    with png_figure(path, (7.5, 4.2)) as fig:
        ax = fig.subplots()
        for k, (name, values, hatched) in enumerate(series):
            xs = [i + (k - (len(series) - 1) / 2) * width for i in range(len(groups))]
            hs = [0.0 if v is None else 100 * v for v in values]
            colour = colours[(k // 2 if paper else k) % len(colours)]
            bars = ax.bar(xs, hs, width, label=name, color=colour if not hatched else "white",
                          edgecolor=colour, hatch="//" if hatched else None)
            for bar, v in zip(bars, values, strict=True):
                ax.annotate("n/a" if v is None else f"{100 * v:.0f}",
                            (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                            ha="center", va="bottom", fontsize=7)
        ax.set_xticks(range(len(groups)), labels)
        ax.set_ylim(0, 110)
        ax.set_ylabel("success rate (%)")
        ax.set_title(f"{cultivar}: simulation vs the paper's field tests")
        ax.legend(fontsize=8, frameon=False)
        ax.spines[["top", "right"]].set_visible(False)
    return Path(path)
