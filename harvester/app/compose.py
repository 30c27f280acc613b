"""The composition root: picks the backend by name, builds the machine, runs a harvest.

Backends are entry points of the group ``harvester.backends`` (``sim`` and ``serial`` come
with the project); a new robot's drivers register their own without editing the core.
A backend is a callable ``create(config, **options) -> harvester.hardware.Devices``.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import threading
from collections import Counter
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np

from harvester.config import Config, ConfigError
from harvester.hardware import Backend, Devices
from harvester.logs import get_logger
from harvester.records import AttemptStore, Outcome
from harvester.stages import SEPARATION_STAGES
from states.context import AttemptSummary, Context
from states.machine import HarvestMachine
from states.policies import get_policy

#: Version of the ``harvester run --json`` summary (bump on any incompatible change).
SUMMARY_SCHEMA = 1


def backend_names() -> list[str]:
    return sorted(ep.name for ep in importlib.metadata.entry_points(group="harvester.backends"))


def load_backend(name: str) -> Backend:
    """The backend registered under ``name`` (a plain ``create`` function registered by
    a third party is wrapped as a :class:`Backend` of real hardware)."""
    for ep in importlib.metadata.entry_points(group="harvester.backends"):
        if ep.name == name:
            obj = ep.load()
            if isinstance(obj, Backend):
                return obj
            if callable(obj):
                return Backend(name, obj, simulated=False)
            raise ConfigError("backend.name", None, f"entry point {name!r} is not a backend")
    raise ConfigError(
        "backend.name", None, f"unknown backend {name!r} (installed: {', '.join(backend_names())})"
    )


def summarise(results: list[AttemptSummary]) -> dict[str, Any]:
    """The run summary (the ``--json`` schema, see the README)."""
    n = len(results)
    ok = sum(r.success for r in results)
    stages = {}
    for stage in SEPARATION_STAGES:
        with_obstacles = [r for r in results if r.obstacles.get(stage, 0) > 0 and stage in r.stages]
        stages[stage] = {
            "attempts": len(with_obstacles),
            "successes": sum(r.stages.get(stage) is Outcome.SUCCESS for r in with_obstacles),
        }
    reasons = Counter(r.failure_reason.value for r in results if r.failure_reason is not None)
    times = [r.manipulation_time_s for r in results]
    return {
        "schema": SUMMARY_SCHEMA,
        "attempts": n,
        "successes": ok,
        "success_rate": ok / n if n else 0.0,
        "stages": stages,
        "failure_reasons": dict(sorted(reasons.items())),
        "mean_manipulation_time_s": float(np.mean(times)) if times else None,
    }


def format_summary(summary: dict[str, Any]) -> str:
    """The summary for a person."""
    lines = [
        f"harvest on {summary.get('backend', '?')} with policy {summary.get('policy', '?')}: "
        f"{summary['successes']}/{summary['attempts']} picked "
        f"({100 * summary['success_rate']:.0f} %), final state {summary.get('final_state')}",
    ]
    for stage, s in summary["stages"].items():
        rate = f"{100 * s['successes'] / s['attempts']:.0f} %" if s["attempts"] else "-"
        lines.append(
            f"  {stage:<8s} {s['successes']}/{s['attempts']} with obstacles succeeded ({rate})"
        )
    if summary["failure_reasons"]:
        reasons = ", ".join(f"{k} x{v}" for k, v in summary["failure_reasons"].items())
        lines.append(f"  failures: {reasons}")
    t = summary["mean_manipulation_time_s"]
    lines.append(f"  mean manipulation time: {'-' if t is None else f'{t:.1f} s'}")
    return "\n".join(lines)


def with_calibration(config: Config, devices: Devices) -> Devices:
    """``devices`` with the camera-to-arm transform of ``camera.calibration_file`` (when
    set; a bad file raises ``calibration.files.CalibrationError``, a ``ConfigError``)."""
    path = config.camera.calibration_file
    if not path:
        return devices
    from calibration.files import check_intrinsics, load_calibration

    cal = load_calibration(path)
    check_intrinsics(cal, devices.camera.intrinsics, path)
    return dataclasses.replace(devices, camera_to_arm=cal.camera_to_arm)


def run_harvest(
    config: Config,
    *,
    backend: str | None = None,
    policy: str = "paper",
    db: str | Path = "harvest.db",
    options: dict[str, Any] | None = None,
    on_enter: Callable[[str, Context], None] | None = None,
    store: AttemptStore | None = None,
    stop: threading.Event | None = None,
    before_motion: Callable[[Context, np.ndarray], None] | None = None,
    on_start: Callable[[Context], None] | None = None,
    on_finish: Callable[[Context, str], None] | None = None,
    on_cycle: Callable[[Context, Any], None] | None = None,
    devices: Devices | None = None,
) -> dict[str, Any]:
    """Harvest one plant section; the summary.

    The daemon and the debug mode hook in here: ``store`` is an open attempt database to
    use (and leave open) instead of opening ``db``; ``stop`` becomes the context's stop
    request; ``before_motion`` its motion hook; ``on_start(ctx)`` runs before the machine
    and ``on_finish(ctx, final_state)`` after it, both with the devices still open;
    ``on_cycle(ctx, cycle_info)`` runs every control cycle of every motion (the context's
    ``on_cycle``: quick, and never raising). ``devices`` are devices built already (one
    arm of a simulated row of several, :mod:`sim_drivers.row`): no backend is loaded and
    ``backend`` is not used."""
    log = get_logger("harvester.run")
    if devices is None:
        devices = load_backend(backend or config.backend.name)(config, **(options or {}))
    pol = get_policy(policy)
    try:
        devices = with_calibration(config, devices)
        with nullcontext(store) if store is not None else AttemptStore(db) as store:
            interrupted = store.mark_interrupted()
            if interrupted:
                log.warning("interrupted_attempts_marked", attempts=interrupted)
            run_id = store.start_run(devices.name, pol.name, dict(options or {}))
            ctx = Context.create(config, devices, pol, store, run_id, log)
            if stop is not None:
                ctx.stop_requested = stop
            ctx.before_motion = before_motion
            ctx.on_cycle = on_cycle
            if on_start is not None:
                on_start(ctx)
            machine = HarvestMachine(ctx, on_enter)
            final = machine.run()
            if on_finish is not None:
                on_finish(ctx, final)
    finally:
        devices.close()
    summary = summarise(ctx.results)
    summary.update(backend=devices.name, policy=pol.name, final_state=final, run_id=run_id)
    if "interrupted" in ctx.history:
        summary["interrupted"] = True
    if ctx.fault:
        summary["fault"] = ctx.fault
    return summary
